"""mvpnav_jax: the MVP-Nav planner as pure JAX kernels.

Every kernel is written for one episode and composes under ``jit``, ``vmap``, ``grad`` and
``lax.scan``; :func:`batched` runs one over a batch with the strategy that is fastest on the backend.
Shapes use ``H, W`` for the map, ``N`` for entity slots and ``B`` for the batch.
"""
from ._batching import STRATEGIES, batched, configure_host_devices, replicate, resolve_strategy
from ._distance import distance_transform
from ._eikonal import METHODS as EIKONAL_METHODS
from ._eikonal import OPEN_SHARE as EIKONAL_OPEN_SHARE
from ._eikonal import EikonalResult, eikonal_distance, eikonal_solve
from ._grid import GridSpec
from ._lowlevel import (
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    CameraView,
    FloorCheck,
    StepPlan,
    crop_window,
    descent_path,
    projected_target,
    discrete_action,
    floor_check,
    hazard_speed,
    plan_step,
    short_term_goal,
    window_exit,
)
from ._stage import StagePlan, plan_stage
from ._tuning import (
    TUNED,
    TUNING_BOUNDS,
    DecisionCells,
    cell_values,
    constrain_params,
    decision_costs,
    hard_goal_cost,
    soft_goal_cost,
    tuning_loss,
    unconstrain_params,
)
from ._types import Entities, PlannerParams, ValueLayers
from ._value_map import (
    directional_gain,
    directional_layer,
    entity_attraction,
    entity_sigma,
    exploration_reward,
    frontier_mask,
    midterm_goal,
    semantic_attraction,
    soft_midterm_goal,
    traversability_layer,
    value_layers,
    value_layers_from_distances,
    wrap_angle,
)

__all__ = [
    "EIKONAL_METHODS",
    "EIKONAL_OPEN_SHARE",
    "MOVE_FORWARD",
    "STOP",
    "STRATEGIES",
    "TURN_LEFT",
    "TURN_RIGHT",
    "TUNED",
    "TUNING_BOUNDS",
    "CameraView",
    "DecisionCells",
    "EikonalResult",
    "Entities",
    "FloorCheck",
    "GridSpec",
    "PlannerParams",
    "StagePlan",
    "StepPlan",
    "ValueLayers",
    "batched",
    "cell_values",
    "configure_host_devices",
    "constrain_params",
    "crop_window",
    "decision_costs",
    "descent_path",
    "projected_target",
    "directional_gain",
    "directional_layer",
    "discrete_action",
    "distance_transform",
    "eikonal_distance",
    "eikonal_solve",
    "entity_attraction",
    "entity_sigma",
    "exploration_reward",
    "floor_check",
    "frontier_mask",
    "hard_goal_cost",
    "hazard_speed",
    "midterm_goal",
    "plan_stage",
    "plan_step",
    "replicate",
    "resolve_strategy",
    "semantic_attraction",
    "short_term_goal",
    "soft_goal_cost",
    "soft_midterm_goal",
    "traversability_layer",
    "tuning_loss",
    "unconstrain_params",
    "value_layers",
    "value_layers_from_distances",
    "window_exit",
]
