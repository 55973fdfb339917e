# mvpnav sweep configs/sweeps/search.yaml: an optuna study (TPE sampler) over three planner
# values, 24 trials asked 8 at a time (the slots of a batch of 8), each on the same episodes with
# the same seeds. Its first trial is the base config's values. Run it with, e.g.:
#   mvpnav sweep configs/sweeps/search.yaml --episodes 40 --out runs/search
# and continue it after a kill with --resume (the study lives in runs/search/study.db).
search:
  space:
    planner.sigma_theta_deg: {low: 10, high: 90}             # the directional layer's spread
    planner.explore_weight: {low: 0.05, high: 2.0, log: true}
    planner.replan_radius: {low: 1.5, high: 5.0}
  trials: 24
  objective: spl   # success, spl, soft_spl (maximised) or distance_to_goal (minimised)
  batch: 8         # trials asked at a time (default: --batch-size)
  seed: 0
