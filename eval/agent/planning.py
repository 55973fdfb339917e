"""The agent's JAX side: batched, jitted stage plans and steps on the episodes' maps.

Every episode's map is the grid of its scene's raster with its corner at the origin: the planner
works in map coordinates, ``local = world - corner``, so one static ``GridSpec`` serves every
house of a batch. Stage plans (a global Eikonal solve each) run only for the episodes whose stage
ended, padded to a bucket of 1, 2, 4, ... episodes (a few compiled sizes, no ``cond`` under
``vmap``); steps run for the whole batch. Both go through ``mvpnav_jax.batched``, which maps
episode by episode on CPU, so an episode's plan never depends on its batch neighbours.

Legend: ``B`` batch slots, ``E`` episodes planned together, ``H, W`` map, ``N`` entity rows,
``h, w`` image.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mvpnav_jax import (CameraView, Entities, GridSpec, PlannerParams, StagePlan, StepPlan, batched,
                        plan_stage, plan_step)

__all__ = ["Planner", "bucket_size"]


def bucket_size(n: int, limit: int) -> int:
    """The smallest power of two ``>= n``, at most ``max(limit, n)``."""
    size = 1
    while size < n:
        size *= 2
    return max(min(size, limit), n)


def _pad(tree, size: int):
    """Every leaf's leading axis padded to ``size`` by repeating its last row."""
    def pad(x):
        x = np.asarray(x)
        extra = size - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


class Planner:
    """Batched planning for ``batch_size`` slots on ``shape`` maps of ``cell_size`` cells.

    Args:
      shape: the maps' (H, W).
      cell_size: metres.
      params: the planner's hyperparameters (shared by the batch).
      batch_size: B.
      floor_check: whether steps run the floor-mask safety check (the semantic re-projection).
      strategy: ``mvpnav_jax.batched``'s.
    """

    def __init__(self, shape: tuple[int, int], cell_size: float, params: PlannerParams,
                 batch_size: int, floor_check: bool = True, strategy: str = "auto"):
        self.grid = GridSpec(tuple(shape), cell_size, (0.0, 0.0))
        self.batch_size = batch_size
        self.floor_check = floor_check
        grid = self.grid

        def stage_one(obstacle, unknown, entities, pose, heading, explore, goal, use_goal):
            return plan_stage(obstacle, unknown, entities, pose, heading, params, grid, explore,
                              goal, use_goal)

        def step_one(obstacle, field, goal, pose, camera):
            return plan_step(obstacle, field, goal, pose, params, grid, camera)

        def step_blind(obstacle, field, goal, pose):
            return plan_step(obstacle, field, goal, pose, params, grid)

        self._stage = jax.jit(batched(stage_one, strategy))
        self._step = jax.jit(batched(step_one if floor_check else step_blind, strategy))
        self._layers = jax.jit(lambda *a: plan_stage(*a[:5], params, grid, *a[5:],
                                                     return_layers=True))

    def stage(self, obstacle, unknown, entities: Entities, pose, heading, explore, goal,
              use_goal) -> StagePlan:
        """Stage plans of E episodes: obstacle, unknown bool[E, H, W]; entities [E, N]; pose
        f32[E, 3] (map frame); heading, explore f32[E]; goal f32[E, 2] and use_goal bool[E], the
        find-mode approach points. Returns a ``StagePlan`` of [E, ...] arrays (no layers)."""
        n = len(pose)
        size = bucket_size(n, self.batch_size)
        entities = jax.tree_util.tree_map(np.asarray, entities)
        args = _pad((obstacle, unknown, entities, np.asarray(pose, np.float32),
                     np.asarray(heading, np.float32), np.asarray(explore, np.float32),
                     np.asarray(goal, np.float32), np.asarray(use_goal, bool)), size)
        plan = self._stage(*args)
        return jax.tree_util.tree_map(lambda x: x[:n], plan)

    def layers(self, obstacle, unknown, entities: Entities, pose, heading, explore, goal,
               use_goal) -> StagePlan:
        """One episode's stage plan with its value layers (for the report's figure)."""
        return self._layers(obstacle, unknown, entities, jnp.asarray(pose, jnp.float32),
                            jnp.float32(heading), jnp.float32(explore),
                            jnp.asarray(goal, jnp.float32), jnp.bool_(use_goal))

    def step(self, obstacle, field, goal, pose, camera: CameraView | None) -> StepPlan:
        """One step of all B slots: obstacle bool[B, H, W], field f32[B, H, W], goal f32[B, 2],
        pose f32[B, 3] (map frame), camera a ``CameraView`` of [B, ...] arrays (map frame)."""
        args = (np.asarray(obstacle), np.asarray(field), np.asarray(goal, np.float32),
                np.asarray(pose, np.float32))
        return self._step(*args, camera) if self.floor_check else self._step(*args)
