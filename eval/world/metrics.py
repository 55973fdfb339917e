"""Habitat's ObjectNav metrics as JAX functions (jit- and vmap-friendly), and their aggregation.

Definitions follow habitat-lab's measures (``habitat/tasks/nav/nav.py``):

* DistanceToGoal ``d``: geodesic metres from the agent to the nearest view point of the goal
  category (ObjectNav measures ``distance_to: VIEW_POINTS``), read from a goal field
  (``eval.world.episodes.goal_distance_field``).
* Success ``S = 1`` if STOP was called and ``d < success_distance`` (strict, as habitat-lab),
  else 0. habitat-lab's ObjectNav task uses 0.1 m; the MVP-Nav authors' release uses 1.0 m.
* SPL ``= S * l / max(l, p)``, ``l`` the geodesic start distance, ``p`` the agent's path length.
* SoftSPL ``= max(0, 1 - d_T / l) * l / max(l, p)`` with ``d_T`` the final DistanceToGoal,
  whether or not STOP was called (habitat-lab's ``SoftSPL`` does not look at STOP).

At ``l = 0`` habitat-lab divides by zero (Python floats raise; its generators never make such
episodes, starting at least 1 m away). Here both ratios take their limit as ``l -> 0+`` with ``d``
and ``p`` fixed: ``l / max(l, p)`` is 1 when ``p = 0`` and 0 otherwise, and the soft success is 1
when ``d_T = 0`` and 0 otherwise. ``l`` is expected finite.

Lookup, not interpolation: DistanceToGoal is the field's value in the cell containing the agent.
The field is +inf off the navigable map, so bilinear weights would turn every position near a wall
into +inf; a cell lookup errs by at most half a cell diagonal (3.5 cm at 5 cm cells), and the
sampler's starts, being cell centres, read their exact start distance. Positions off the grid read
+inf, as do positions on non-navigable cells: the simulator keeps the agent on navigable cells.

Legend: ``B`` episodes; ``C`` goal fields; ``H, W`` map rows and columns; ``T`` trajectory steps.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mvpnav_jax import GridSpec

__all__ = [
    "SUCCESS_DISTANCE",
    "EpisodeMetrics",
    "distance_to_goal",
    "distance_to_goal_host",
    "field_at",
    "path_length",
    "success",
    "spl",
    "soft_spl",
    "metrics_from_distance",
    "episode_metrics",
    "batch_metrics",
    "aggregate",
]

SUCCESS_DISTANCE = 0.1  # habitat-lab objectnav_hm3d.yaml, measurements.success.success_distance


class EpisodeMetrics(NamedTuple):
    """Per-episode metrics, each ``f32[...]`` of one batch shape (a pytree, so vmap stacks it)."""

    distance_to_goal: jnp.ndarray  # metres at the end of the episode
    success: jnp.ndarray  # 0 or 1
    spl: jnp.ndarray
    soft_spl: jnp.ndarray


def field_at(fields, index, xy, origin, cell_size) -> jnp.ndarray:
    """``f32[...]``: ``fields[index]`` in the cells containing ``xy`` f32[..., 2], for grids with
    corner ``origin`` f32[..., 2] and ``cell_size``; +inf off the grid. ``fields`` is f32[C, H, W],
    ``index`` i32[...]. The cell rule is the simulator's (``eval.world.sim.simulator.is_navigable``), so
    a position it accepted reads the field of the cell it checked."""
    H, W = fields.shape[-2:]
    xy = jnp.asarray(xy, jnp.float32)
    ij = jnp.floor((xy[..., ::-1] - jnp.asarray(origin, jnp.float32)[..., ::-1]) / cell_size)
    ij = ij.astype(jnp.int32)
    i, j = ij[..., 0], ij[..., 1]
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    value = fields[index, jnp.clip(i, 0, H - 1), jnp.clip(j, 0, W - 1)]
    return jnp.where(inside, value, jnp.inf)


def distance_to_goal(field: jnp.ndarray, xy: jnp.ndarray, grid: GridSpec) -> jnp.ndarray:
    """``f32[...]``: DistanceToGoal, the goal ``field`` f32[H, W] in the cells containing ``xy``
    f32[..., 2] (world metres); +inf off the grid. ``grid`` is static."""
    return field_at(jnp.asarray(field)[None], 0, xy, grid.origin, grid.cell_size)


def distance_to_goal_host(field: np.ndarray, xy, grid: GridSpec) -> float:
    """:func:`distance_to_goal` of one position in numpy: no compilation per field shape, for
    host loops over houses of many sizes."""
    i = int(np.floor((float(xy[1]) - grid.origin[1]) / grid.cell_size))
    j = int(np.floor((float(xy[0]) - grid.origin[0]) / grid.cell_size))
    H, W = field.shape
    return float(field[i, j]) if 0 <= i < H and 0 <= j < W else math.inf


def path_length(trajectory: jnp.ndarray, valid: jnp.ndarray | None = None) -> jnp.ndarray:
    """``f32[...]``: length of ``trajectory`` f32[..., T, 2], the sum of its step lengths.

    ``valid`` bool[..., T] marks the positions that exist (a prefix, for episodes of different
    lengths padded to ``T``); a step counts when both its ends are valid.
    """
    traj = jnp.asarray(trajectory, jnp.float32)
    steps = jnp.linalg.norm(traj[..., 1:, :] - traj[..., :-1, :], axis=-1)
    if valid is not None:
        valid = jnp.asarray(valid, bool)
        steps = jnp.where(valid[..., 1:] & valid[..., :-1], steps, 0.0)
    return jnp.sum(steps, axis=-1)


def success(distance, stopped, success_distance: float = SUCCESS_DISTANCE) -> jnp.ndarray:
    """``f32[...]``: 1 where STOP was called (``stopped`` bool[...]) and ``distance`` f32[...] is
    below ``success_distance`` metres, else 0."""
    return (jnp.asarray(stopped, bool) & (jnp.asarray(distance) < success_distance)).astype(
        jnp.float32)


def _efficiency(start_distance, path_length) -> jnp.ndarray:
    """``l / max(l, p)``, 1 where both are 0."""
    l, p = jnp.asarray(start_distance, jnp.float32), jnp.asarray(path_length, jnp.float32)
    m = jnp.maximum(l, p)
    return jnp.where(m > 0, l / jnp.where(m > 0, m, 1.0), 1.0)


def spl(success, start_distance, path_length) -> jnp.ndarray:
    """``f32[...]``: Success weighted by Path Length, ``S * l / max(l, p)``."""
    return jnp.asarray(success, jnp.float32) * _efficiency(start_distance, path_length)


def soft_spl(distance, start_distance, path_length) -> jnp.ndarray:
    """``f32[...]``: ``max(0, 1 - d / l) * l / max(l, p)`` (at ``l = 0``: soft success 1 iff
    ``d = 0``)."""
    d, l = jnp.asarray(distance, jnp.float32), jnp.asarray(start_distance, jnp.float32)
    soft = jnp.where(l > 0, jnp.maximum(0.0, 1.0 - d / jnp.where(l > 0, l, 1.0)),
                     (d <= 0).astype(jnp.float32))
    return soft * _efficiency(l, path_length)


def metrics_from_distance(distance, stopped, start_distance, path_length,
                          success_distance: float = SUCCESS_DISTANCE) -> EpisodeMetrics:
    """All metrics from the final DistanceToGoal; every argument ``[...]`` of one shape."""
    s = success(distance, stopped, success_distance)
    return EpisodeMetrics(
        distance_to_goal=jnp.asarray(distance, jnp.float32),
        success=s,
        spl=spl(s, start_distance, path_length),
        soft_spl=soft_spl(distance, start_distance, path_length),
    )


def episode_metrics(field, final_xy, stopped, start_distance, path_length, *, grid: GridSpec,
                    success_distance: float = SUCCESS_DISTANCE) -> EpisodeMetrics:
    """One episode's metrics.

    Args:
      field: f32[H, W], the goal category's geodesic field.
      final_xy: f32[2], the agent's final (x, y).
      stopped: bool[], whether the agent called STOP.
      start_distance: f32[], the geodesic start distance ``l``.
      path_length: f32[], the distance the agent travelled ``p``.
      grid: the field's grid (static: bind it with ``functools.partial`` before vmap or jit).
      success_distance: metres.

    Returns:
      :class:`EpisodeMetrics` of scalars; ``jax.vmap`` over leading axes gives ``[B]``.
    """
    d = distance_to_goal(field, final_xy, grid)
    return metrics_from_distance(d, stopped, start_distance, path_length, success_distance)


@functools.partial(jax.jit, static_argnames=("cell_size", "success_distance"))
def batch_metrics(fields, origins, field_index, final_xy, stopped, start_distance, path_length, *,
                  cell_size: float, success_distance: float = SUCCESS_DISTANCE) -> EpisodeMetrics:
    """Metrics of ``B`` episodes sharing ``C`` goal fields (one per scene and category, scenes
    padded to one shape as ``eval.world.sim.stack_scenes`` does), each episode reading its field by
    index instead of stacking a copy per episode.

    Args:
      fields: f32[C, H, W] goal fields.
      origins: f32[C, 2], the (x0, y0) grid corner of each field's scene.
      field_index: i32[B], the field of each episode.
      final_xy: f32[B, 2]; stopped: bool[B]; start_distance, path_length: f32[B].
      cell_size: metres per cell, shared by the fields (static).
      success_distance: metres (static).

    Returns:
      :class:`EpisodeMetrics` of ``[B]`` arrays.
    """
    d = field_at(fields, field_index, final_xy, jnp.asarray(origins)[field_index], cell_size)
    return metrics_from_distance(d, stopped, start_distance, path_length, success_distance)


def _means(m: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, float]:
    out = {"episodes": int(sel.sum())}
    out.update({k: float(np.mean(v[sel])) for k, v in m.items()})
    return out


def aggregate(metrics: EpisodeMetrics, categories: Sequence[str]) -> dict:
    """Means over episodes, overall and per goal category (host-side numpy).

    Args:
      metrics: :class:`EpisodeMetrics` of ``[B]`` arrays.
      categories: ``B`` goal category names, one per episode.

    Returns:
      ``{"episodes": B, "success": ..., "spl": ..., "soft_spl": ..., "distance_to_goal": ...,
      "by_category": {category: {the same keys}}}``, categories in first-seen order. A mean
      distance is +inf when some episode ended off the navigable map.

    Raises:
      ValueError: no episodes, or ``categories`` of another length than the metrics.
    """
    m = {k: np.asarray(v, np.float64).reshape(-1) for k, v in metrics._asdict().items()}
    n = len(m["success"])
    if n == 0 or len(categories) != n or any(len(v) != n for v in m.values()):
        raise ValueError(f"aggregate: need B > 0 episodes and B categories, got metrics of "
                         f"{ {k: len(v) for k, v in m.items()} } and {len(categories)} categories")
    cats = np.asarray(categories, dtype=object)
    out = _means(m, np.ones(n, bool))
    out["by_category"] = {c: _means(m, cats == c) for c in dict.fromkeys(categories)}
    return out
