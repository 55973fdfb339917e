# The MVP-Nav authors' public release protocol: 1.0 m success distance, 10 degree turns.
defaults: [default.yaml]
protocol:
  name: mvpnav_release
