"""The multi-layer value map (paper, Sec. Multi-layer Value Map Planning) and the midterm goal."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._distance import distance_transform
from ._grid import GridSpec
from ._types import Entities, PlannerParams, ValueLayers

# Distances beyond this (metres) are clamped before exponentials: exp(-k d) is 0 there in float32
# and a finite d keeps gradients finite where the true distance is +inf.
_FAR = 1e4


def wrap_angle(a: jnp.ndarray) -> jnp.ndarray:
    """Angles wrapped to ``[-pi, pi)``."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def entity_sigma(entities: Entities, params: PlannerParams) -> jnp.ndarray:
    """``f32[N]``: each entity's Gaussian sigma from its physical extent."""
    half_diag = 0.5 * jnp.sqrt(jnp.sum(entities.extent**2, axis=-1))
    return jnp.maximum(params.sigma_extent * half_diag, params.sigma_min)


def semantic_attraction(entities: Entities, params: PlannerParams, grid: GridSpec) -> jnp.ndarray:
    """``f32[H, W]``: ``sum_i alpha_i eta_i exp(-|p - c_i|^2 / (2 sigma_i^2))``, not yet clipped.

    Isotropic Gaussians are separable, so the sum over ``N`` entities is one ``[H, N] @ [N, W]``
    matrix product instead of ``N`` passes over the map.
    """
    xs, ys = grid.cell_centers()
    sigma = entity_sigma(entities, params)  # [N]
    eta = jnp.where(entities.explored, params.eta_explored, 1.0)
    weight = jnp.where(entities.valid, entities.score * eta, 0.0)  # [N]
    inv = 1.0 / (2.0 * sigma**2)
    gx = jnp.exp(-((xs[None, :] - entities.center[:, 0:1]) ** 2) * inv[:, None])  # [N, W]
    gy = jnp.exp(-((ys[None, :] - entities.center[:, 1:2]) ** 2) * inv[:, None])  # [N, H]
    return jnp.matmul(gy.T * weight[None, :], gx, precision=jax.lax.Precision.HIGHEST)


def entity_attraction(
    points: jnp.ndarray, entities: Entities, params: PlannerParams
) -> jnp.ndarray:
    """``f32[...]``: :func:`semantic_attraction` at ``points`` ``f32[..., 2]`` (x, y) instead of
    on a grid; ``entities``' leaves may carry the points' leading axes (``[..., N]``: each point
    its own entities)."""
    sigma = entity_sigma(entities, params)  # [..., N]
    eta = jnp.where(entities.explored, params.eta_explored, 1.0)
    weight = jnp.where(entities.valid, entities.score * eta, 0.0)
    d2 = jnp.sum((points[..., None, :] - entities.center) ** 2, axis=-1)  # [..., N]
    return jnp.sum(weight * jnp.exp(-d2 / (2.0 * sigma**2)), axis=-1)


def frontier_mask(obstacle: jnp.ndarray, unknown: jnp.ndarray) -> jnp.ndarray:
    """``bool[H, W]``: known free cells with an unknown 4-neighbour."""
    u = jnp.pad(unknown, 1, constant_values=False)
    near_unknown = u[:-2, 1:-1] | u[2:, 1:-1] | u[1:-1, :-2] | u[1:-1, 2:]
    return near_unknown & ~unknown & ~obstacle


def directional_layer(
    pose: jnp.ndarray, heading: jnp.ndarray, params: PlannerParams, grid: GridSpec
) -> jnp.ndarray:
    """``f32[H, W]``: ``exp(-dtheta^2 / (2 sigma_theta^2)) * 1(|dtheta| <= pi/2)``.

    ``dtheta`` is the bearing of each cell from the agent's position ``pose[:2]`` minus ``heading``
    (a world yaw), wrapped to ``[-pi, pi)``. The cell holding the agent has no bearing and gets 0,
    so it is never a midterm goal.
    """
    xs, ys = grid.cell_centers()
    dx = xs[None, :] - pose[0]
    dy = ys[:, None] - pose[1]
    half = 0.5 * grid.cell_size
    own_cell = (jnp.abs(dx) <= half) & (jnp.abs(dy) <= half)
    gain = directional_gain(wrap_angle(jnp.arctan2(dy, dx) - heading), params)
    return jnp.where(own_cell, 0.0, gain)


def directional_gain(dtheta: jnp.ndarray, params: PlannerParams) -> jnp.ndarray:
    """``exp(-dtheta^2 / (2 sigma_theta^2)) * 1(|dtheta| <= pi/2)`` at bearings ``dtheta`` (any
    shape, radians from the heading): :func:`directional_layer` at given bearings."""
    gauss = jnp.exp(-(dtheta**2) / (2.0 * params.sigma_theta**2))
    return jnp.where(jnp.abs(dtheta) <= jnp.pi / 2, gauss, 0.0)


def traversability_layer(
    d_obstacle: jnp.ndarray, d_unknown: jnp.ndarray, params: PlannerParams
) -> jnp.ndarray:
    """``min(1 - exp(-k_obstacle d_obs), 1 - exp(-k_unknown d_unk))``; distances ``f32[H, W]`` in metres.

    Zero wherever either distance is zero (obstacle and unknown cells); 1 where both are infinite.
    """
    d_o = jnp.minimum(d_obstacle, _FAR)
    d_u = jnp.minimum(d_unknown, _FAR)
    return jnp.minimum(
        -jnp.expm1(-params.k_obstacle * d_o), -jnp.expm1(-params.k_unknown * d_u)
    )


def exploration_reward(d_frontier: jnp.ndarray, params: PlannerParams) -> jnp.ndarray:
    """``f32[H, W]``: ``explore_weight * exp(-d_f^2 / (2 explore_sigma^2))``, d_f metres to a frontier."""
    d = jnp.minimum(d_frontier, _FAR)
    return params.explore_weight * jnp.exp(-(d**2) / (2.0 * params.explore_sigma**2))


def value_layers(
    obstacle: jnp.ndarray,
    unknown: jnp.ndarray,
    entities: Entities,
    pose: jnp.ndarray,
    heading: jnp.ndarray,
    params: PlannerParams,
    grid: GridSpec,
    explore: jnp.ndarray | float | None = None,
) -> ValueLayers:
    """The value map of one episode: semantic, directional and traversability layers and their product.

    Args:
      obstacle: ``bool[H, W]`` occupied cells.
      unknown: ``bool[H, W]`` cells not yet observed.
      entities: :class:`Entities` with capacity ``N``.
      pose: ``f32[3]`` agent ``(x, y, yaw)``.
      heading: ``f32[]`` world yaw of the suggested direction (explore mode) or of the bearing to the
        target entity (find and judge modes).
      params: :class:`PlannerParams`.
      grid: the static :class:`GridSpec` of the maps.
      explore: gate in ``[0, 1]`` of the exploration reward added to the semantic layer. Pass 1 in
        explore mode and 0 in find and judge modes. ``None`` (default) turns it on exactly when no
        valid entity has a positive score: the fallback that keeps a map with no scored entity from
        being all zeros. The reward is ``explore_weight * exp(-d_f^2 / (2 explore_sigma^2))``, ``d_f``
        the distance to the nearest frontier cell (known free cell next to an unknown one).

    Returns:
      :class:`ValueLayers` of ``f32[H, W]`` arrays.
    """
    return value_layers_and_obstacle_distance(
        obstacle, unknown, entities, pose, heading, params, grid, explore
    )[0]


def value_layers_and_obstacle_distance(
    obstacle: jnp.ndarray,
    unknown: jnp.ndarray,
    entities: Entities,
    pose: jnp.ndarray,
    heading: jnp.ndarray,
    params: PlannerParams,
    grid: GridSpec,
    explore: jnp.ndarray | float | None = None,
) -> tuple[ValueLayers, jnp.ndarray]:
    """:func:`value_layers` and the ``f32[H, W]`` distance to obstacles it computed on the way."""
    obstacle = jnp.asarray(obstacle, bool)
    unknown = jnp.asarray(unknown, bool)
    if obstacle.shape != tuple(grid.shape) or unknown.shape != tuple(grid.shape):
        raise ValueError(
            f"value_layers: obstacle {obstacle.shape} and unknown {unknown.shape} must match "
            f"grid.shape {grid.shape}"
        )
    c = grid.cell_size
    d_frontier = distance_transform(frontier_mask(obstacle, unknown), c)
    d_obstacle = distance_transform(obstacle, c)
    layers = value_layers_from_distances(
        d_frontier, d_obstacle, distance_transform(unknown, c), entities, pose, heading, params,
        grid, explore
    )
    return layers, d_obstacle


def value_layers_from_distances(
    d_frontier: jnp.ndarray,
    d_obstacle: jnp.ndarray,
    d_unknown: jnp.ndarray,
    entities: Entities,
    pose: jnp.ndarray,
    heading: jnp.ndarray,
    params: PlannerParams,
    grid: GridSpec,
    explore: jnp.ndarray | float | None = None,
) -> ValueLayers:
    """:func:`value_layers` given the maps' distance transforms ``f32[H, W]`` (metres to the
    nearest frontier, obstacle and unknown cell), which no :class:`PlannerParams` leaf changes:
    for evaluating many settings on the same maps, the transforms (most of the cost) once. The
    other arguments are :func:`value_layers`'."""
    pose = jnp.asarray(pose, jnp.float32)
    attraction = semantic_attraction(entities, params, grid)
    if explore is None:
        scored = entities.valid & (entities.score > 0)
        explore = jnp.where(jnp.any(scored), 0.0, 1.0)
    reward = jnp.asarray(explore, jnp.float32) * exploration_reward(d_frontier, params)
    semantic = jnp.minimum(attraction + reward, 1.0)
    directional = directional_layer(pose, jnp.asarray(heading, jnp.float32), params, grid)
    trav = traversability_layer(d_obstacle, d_unknown, params)
    return ValueLayers(semantic, directional, trav, semantic * directional * trav)


def midterm_goal(total: jnp.ndarray, grid: GridSpec, fallback: jnp.ndarray | None = None):
    """``f32[2]``: world ``(x, y)`` of the centre of the cell where ``total`` is largest.

    Ties go to the first cell in row-major order. Where ``total`` has no positive cell there is no
    goal: the result is ``fallback`` (for example the agent's position) when given, else the centre
    of the map.
    """
    flat = jnp.argmax(total.reshape(-1))
    rc = jnp.stack([flat // grid.shape[1], flat % grid.shape[1]])
    goal = grid.cell_to_world(rc)
    if fallback is None:
        h, w = grid.shape
        fallback = grid.cell_to_world(jnp.array([(h - 1) / 2, (w - 1) / 2]))
    return jnp.where(jnp.max(total) > 0, goal, jnp.asarray(fallback, jnp.float32)[:2])


def soft_midterm_goal(total: jnp.ndarray, grid: GridSpec, temperature) -> jnp.ndarray:
    """``f32[2]``: the softmax-weighted mean cell centre, ``softmax(total / temperature)``.

    Differentiable in ``total`` (and through it in every :class:`PlannerParams` leaf); tends to
    :func:`midterm_goal` as ``temperature`` goes to 0.
    """
    xs, ys = grid.cell_centers()
    w = jax.nn.softmax(total.reshape(-1) / temperature).reshape(total.shape)
    return jnp.stack([jnp.sum(w * xs[None, :]), jnp.sum(w * ys[:, None])])
