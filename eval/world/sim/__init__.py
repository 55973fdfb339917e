"""The simulator and first-person renderer, batched in JAX over episodes in stacked scenes."""

from .render import CameraConfig, Observation, camera_pose, render, render_batch
from .scene_arrays import SceneArrays, stack_scenes
from .scene_pool import PoolFullError, ScenePool
from .simulator import SimConfig, SimState, is_navigable, reset, step

__all__ = [
    "CameraConfig", "Observation", "PoolFullError", "SceneArrays", "ScenePool", "SimConfig", "SimState", "camera_pose",
    "is_navigable", "render", "render_batch", "reset", "stack_scenes", "step",
]  # fmt: skip
