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
    *,
    return_layers: bool = False,
) -> StagePlan:
    """Value layers, ``g_mid = argmax Phi_total`` and the global Eikonal field toward ``g_mid``.

    The field is solved over the cells that are not obstacles (unknown cells count as free, the
    optimistic assumption of SemExp and the authors' release) with the front slowed near
    obstacles (:func:`hazard_speed`), as the paper's FMM on the value map keeps away from hazards.
    Arguments are those of :func:`value_layers`; ``return_layers`` (static) keeps the four
    ``[H, W]`` layers in the result (for plots; they cost memory in a batch).
    """
    layers, d_obstacle = value_layers_and_obstacle_distance(
        obstacle, unknown, entities, pose, heading, params, grid, explore
    )
    pose = jnp.asarray(pose, jnp.float32)
    goal = midterm_goal(layers.total, grid, fallback=pose[:2])
    has_goal = jnp.max(layers.total) > 0
    goal_cell = grid.clip_cell(grid.world_to_cell(goal))
    sources = jnp.zeros(grid.shape, bool).at[goal_cell[0], goal_cell[1]].set(True)
    field = eikonal_distance(
        ~jnp.asarray(obstacle, bool), sources, grid.cell_size, hazard_speed(d_obstacle, params)
    )
    return StagePlan(goal, has_goal, field, layers if return_layers else None)
