# mvpnav sweep configs/sweeps/sigma_theta.yaml: the directional layer's spread (degrees) at three
# values, on the same episodes. Every point differs only in a planner value, so the three share
# one agent and one batch. Run it with, e.g.:
#   mvpnav sweep configs/sweeps/sigma_theta.yaml --episodes 60 --out runs/sigma_theta
# A SPEC holds one of
#   grid:   {config key: [values, ...], ...}   the cartesian product, keys in file order
#   points: [{config key: value, ...}, ...]    one mapping per point ({} is the base config)
grid:
  planner.sigma_theta_deg: [15, 30, 60]
