"""Stage-level planning: the value map, the midterm goal and the global field toward it."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._eikonal import eikonal_distance
from ._grid import GridSpec
from ._lowlevel import hazard_speed
from ._types import Entities, PlannerParams, ValueLayers
from ._value_map import midterm_goal, value_layers_and_obstacle_distance


class StagePlan(NamedTuple):
    """What one reasoning stage fixes for the low-level loop."""

    goal: jax.Array  # f32[2] g_mid, world (x, y)
    has_goal: jax.Array  # bool[] the value map had a positive cell (else goal is the agent's position)
    field: jax.Array  # f32[H, W] travel time to g_mid, slowed near obstacles; +inf unreachable
    layers: ValueLayers | None  # the value map, when asked for


def plan_stage(
    obstacle: jnp.ndarray,
    unknown: jnp.ndarray,
    entities: Entities,
    pose: jnp.ndarray,
    heading: jnp.ndarray,
    params: PlannerParams,
    grid: GridSpec,
    explore: jnp.ndarray | float | None = None,
    goal: jnp.ndarray | None = None,
    use_goal: jnp.ndarray | bool = True,
    *,
    return_layers: bool = False,
) -> StagePlan:
    """Value layers, ``g_mid = argmax Phi_total`` and the global Eikonal field toward ``g_mid``.

    The argmax runs over the cells at least ``params.min_goal_distance`` from the agent.

    The field is solved over the cells that are not obstacles (unknown cells count as free, the
    optimistic assumption of SemExp and the authors' release) with the front slowed near
    obstacles (:func:`hazard_speed`), as the paper's FMM on the value map keeps away from hazards.
    Arguments are those of :func:`value_layers`; ``return_layers`` (static) keeps the four
    ``[H, W]`` layers in the result (for plots; they cost memory in a batch).

    ``goal`` f32[2], where ``use_goal`` bool[] holds, replaces the argmax as g_mid (and
    ``has_goal`` is then True): the agent's approach point in find mode, a point beside the target
    entity. Being arguments, not a Python branch, they batch with the rest.
    """
    layers, d_obstacle = value_layers_and_obstacle_distance(
        obstacle, unknown, entities, pose, heading, params, grid, explore
    )
    pose = jnp.asarray(pose, jnp.float32)
    xs, ys = grid.cell_centers()
    near = (xs[None, :] - pose[0]) ** 2 + (ys[:, None] - pose[1]) ** 2 < params.min_goal_distance**2
    candidates = jnp.where(near, 0.0, layers.total)
    best = midterm_goal(candidates, grid, fallback=pose[:2])
    has_goal = jnp.max(candidates) > 0
    if goal is None:
        goal = best
    else:
        use_goal = jnp.asarray(use_goal, bool)
        goal = jnp.where(use_goal, jnp.asarray(goal, jnp.float32), best)
        has_goal = has_goal | use_goal
    goal_cell = grid.clip_cell(grid.world_to_cell(goal))
    sources = jnp.zeros(grid.shape, bool).at[goal_cell[0], goal_cell[1]].set(True)
    field = eikonal_distance(
        ~jnp.asarray(obstacle, bool), sources, grid.cell_size, hazard_speed(d_obstacle, params))
    return StagePlan(goal, has_goal, field, layers if return_layers else None)
