"""``mvpnav tune``: the value map's parameters tuned by gradient (optax) on recorded decisions
(``eval.agent.decision_records``), with a closed-loop check on held-out houses."""

# the defaults of ``mvpnav tune`` (here, light, for the command line's parser). k_obstacle also
# sets the front speed of the Eikonal solves the agent's path follows (hazard_speed in
# mvpnav_jax/_lowlevel.py), which the objective does not see: lowered, it scored well on goals
# and ran the agent into walls. sigma_theta: every run that tuned it widened it (46 to 82
# degrees) and lost more in closed loop than the same run without it (docs/tuning.md, "Where the
# objective goes wrong")
DEFAULT_OBJECTIVE = "sight"
DEFAULT_FIXED = ("k_obstacle", "sigma_theta")
