"""The simulator and first-person renderer, batched in JAX over episodes in stacked scenes."""

from .scene_arrays import SceneArrays, stack_scenes
from .simulator import SimConfig, SimState, is_navigable, reset, step

__all__ = ["SceneArrays", "SimConfig", "SimState", "is_navigable", "reset", "stack_scenes", "step"]
