# The paper's ablation (Table "Ablation Results"), in its order: a name and its overrides each.
# `eval.run.config.load_ablations` reads this file and validates every override.
no_sem_reproj: [agent.semantic_reprojection=false]
no_explore_memory: [agent.exploration_memory=false]
no_llm_rating: [agent.llm_rating=false]
full: []
oracle_perception: [perception.oracle=true]
