"""mvpnav_jax: the MVP-Nav planner as pure JAX kernels.

Every kernel is written for one episode and composes under ``jit``, ``vmap``, ``grad`` and
``lax.scan``; :func:`batched` runs one over a batch with the strategy that is fastest on the backend.
Shapes use ``H, W`` for the map, ``N`` for entity slots and ``B`` for the batch.
"""
from ._batching import STRATEGIES, batched, configure_host_devices, replicate, resolve_strategy
from ._distance import distance_transform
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
from ._types import Entities, PlannerParams, ValueLayers
from ._value_map import (
    directional_layer,
    entity_sigma,
    exploration_reward,
    frontier_mask,
    midterm_goal,
    semantic_attraction,
    soft_midterm_goal,
    traversability_layer,
    value_layers,
    wrap_angle,
)

__all__ = [
    "MOVE_FORWARD",
    "STOP",
    "STRATEGIES",
    "TURN_LEFT",
    "TURN_RIGHT",
    "CameraView",
    "EikonalResult",
    "Entities",
    "FloorCheck",
    "GridSpec",
    "PlannerParams",
    "StagePlan",
    "StepPlan",
    "ValueLayers",
    "batched",
    "configure_host_devices",
    "crop_window",
    "descent_path",
    "projected_target",
    "directional_layer",
    "discrete_action",
    "distance_transform",
    "eikonal_distance",
    "eikonal_solve",
    "entity_sigma",
    "exploration_reward",
    "floor_check",
    "frontier_mask",
    "hazard_speed",
    "midterm_goal",
    "plan_stage",
    "plan_step",
    "replicate",
    "resolve_strategy",
    "semantic_attraction",
    "short_term_goal",
    "soft_midterm_goal",
    "traversability_layer",
    "value_layers",
    "window_exit",
]
