"""``mvpnav tune``: the value map's parameters tuned by gradient (optax) on recorded decisions
(``eval.agent.decision_records``), with a closed-loop check on held-out houses."""
