"""The low-level execution loop (paper, Sec. Low-level Execution Loop) for one episode.

Per step: descend the stage's global field from the agent toward ``g_mid``; the point where that
path leaves the sliding window around the agent is the projected target; a local Eikonal solve
inside the window, slowed near obstacles, gives the short-term goal ``g_st``; the discrete action
turns toward ``g_st`` or moves forward; the floor-mask safety check can veto a forward move.

The paper runs A* on the occupancy map for the path; descending the Eikonal field on the same map
gives a shortest path in the same sense (continuous rather than 8-connected) and reuses the field.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._distance import distance_transform
from ._eikonal import eikonal_distance
from ._grid import GridSpec
from ._types import PlannerParams
from ._value_map import _FAR, wrap_angle

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3

# The eight neighbours in the order that breaks ties (first minimum wins).
NEIGHBOURS = np.array(
    [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], np.int32
)
_BIG = np.float32(1e30)


class FloorCheck(NamedTuple):
    """Result of projecting a floor point into the current image."""

    on_floor: jax.Array  # bool[] the point is visible and its pixel is floor
    visible: jax.Array  # bool[] the point is in front of the camera and projects inside the image
    pixel: jax.Array  # f32[2] (u, v) where it projects


class CameraView(NamedTuple):
    """What the safety check needs from the current frame (OpenCV camera axes: x right, y down, z forward)."""

    intrinsics: jax.Array  # f32[3, 3] K
    rotation: jax.Array  # f32[3, 3] R, world to camera
    translation: jax.Array  # f32[3] t, world to camera: p_cam = R p_world + t
    floor: jax.Array  # bool[h, w] floor mask of the frame


class StepPlan(NamedTuple):
    """One low-level step of one episode."""

    action: jax.Array  # i32[] Habitat action id
    short_term_goal: jax.Array  # f32[2] g_st, world (x, y)
    projected_target: jax.Array  # f32[2] where the global path leaves the window
    local_reachable: jax.Array  # bool[] the projected target is reachable inside the window
    at_goal: jax.Array  # bool[] within stop_radius of the goal
    floor_ok: jax.Array  # bool[] the safety check passed (True when no camera was given)


def _descender(field: jnp.ndarray, start: jnp.ndarray):
    """(start clipped to the grid, ``move``): ``move(cell)`` gives (the next cell, whether it
    moved) one step down ``field f32[H, W]``: to the 8-neighbour of least value if it is lower
    than the cell's own (unreached cells count as ``_BIG``, off the grid too)."""
    h, w = field.shape
    padded = jnp.pad(jnp.where(jnp.isfinite(field), field, _BIG), 1, constant_values=_BIG)

    def move(cell):
        nb = cell[None, :] + NEIGHBOURS  # [8, 2]
        vals = padded[nb[:, 0] + 1, nb[:, 1] + 1]
        k = jnp.argmin(vals)
        moved = vals[k] < padded[cell[0] + 1, cell[1] + 1]
        return jnp.where(moved, nb[k], cell), moved

    return jnp.clip(jnp.asarray(start, jnp.int32), 0, jnp.array([h - 1, w - 1])), move


def descent_path(field: jnp.ndarray, start: jnp.ndarray, num_steps: int) -> jnp.ndarray:
    """``i32[num_steps + 1, 2]`` cells (row, col) from ``start`` down ``field f32[H, W]``.

    Each step moves to the 8-neighbour of least value if it is lower than the current cell's, else
    stays, so the path ends by repeating its last cell (a source, or a cell with no lower neighbour
    such as an unreachable one).
    """
    start, move = _descender(field, start)

    def step(cell, _):
        nxt = move(cell)[0]
        return nxt, nxt

    _, cells = jax.lax.scan(step, start, None, length=num_steps)
    return jnp.concatenate([start[None], cells], axis=0)


def window_exit(path: jnp.ndarray, center: jnp.ndarray, radius: jnp.ndarray) -> jnp.ndarray:
    """``i32[2]``: the first cell of ``path i32[L, 2]`` at Chebyshev distance ``>= radius`` (cells)
    from ``center``, or the path's last cell when it never leaves the window."""
    cheb = jnp.max(jnp.abs(path - center[None, :]), axis=-1)
    out = cheb >= radius
    idx = jnp.where(jnp.any(out), jnp.argmax(out), path.shape[0] - 1)
    return path[idx]


def projected_target(field: jnp.ndarray, start: jnp.ndarray, radius: jnp.ndarray,
                     num_steps: int) -> jnp.ndarray:
    """``i32[2]``: ``window_exit(descent_path(field, start, num_steps), start, radius)`` without
    the whole path: the descent stops at its first cell ``radius`` (Chebyshev, cells) or more from
    ``start``, or where it stops moving, so it takes about ``radius`` steps, not ``num_steps``."""
    start, move = _descender(field, start)

    def going(state):
        k, cell, moved = state
        return (k < num_steps) & moved & (jnp.max(jnp.abs(cell - start)) < radius)

    def step(state):
        k, cell, _ = state
        return (k + 1, *move(cell))

    return jax.lax.while_loop(going, step, (0, start, jnp.bool_(True)))[1]


def crop_window(grid_map: jnp.ndarray, center: jnp.ndarray, half: int, fill) -> jnp.ndarray:
    """``[2*half+1, 2*half+1]`` window of ``grid_map [H, W]`` centred on cell ``center``;
    cells outside the map read ``fill``."""
    padded = jnp.pad(grid_map, half, constant_values=fill)
    return jax.lax.dynamic_slice(padded, (center[0], center[1]), (2 * half + 1, 2 * half + 1))


def short_term_goal(
    local_field: jnp.ndarray, lookahead_cells: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The window cell within ``lookahead_cells`` of the centre with the least ``local_field``.

    Returns ``(cell i32[2] in window coordinates, reachable bool[])``; unreachable (every candidate
    infinite) returns the centre.
    """
    n = local_field.shape[0]
    half = n // 2
    r = jnp.arange(n) - half
    disc = (r[:, None] ** 2 + r[None, :] ** 2) <= lookahead_cells**2
    vals = jnp.where(disc & jnp.isfinite(local_field), local_field, _BIG)
    flat = jnp.argmin(vals.reshape(-1))
    cell = jnp.stack([flat // n, flat % n]).astype(jnp.int32)
    reachable = vals.reshape(-1)[flat] < _BIG
    return jnp.where(reachable, cell, jnp.array([half, half], jnp.int32)), reachable


def discrete_action(pose: jnp.ndarray, target: jnp.ndarray, params: PlannerParams) -> jnp.ndarray:
    """``i32[]`` Habitat action toward world point ``target f32[2]`` from ``pose f32[3]``.

    TURN_LEFT (counter-clockwise) or TURN_RIGHT while the bearing error exceeds half a turn, else
    MOVE_FORWARD. Never STOP: stopping is the caller's decision.
    """
    delta = target - pose[:2]
    err = wrap_angle(jnp.arctan2(delta[1], delta[0]) - pose[2])
    turn = jnp.where(err > 0, TURN_LEFT, TURN_RIGHT)
    return jnp.where(jnp.abs(err) > 0.5 * params.turn_angle, turn, MOVE_FORWARD).astype(jnp.int32)


def floor_check(point: jnp.ndarray, camera: CameraView, floor_height=0.0) -> FloorCheck:
    """Projects the floor point ``(x, y, floor_height)`` into the image: ``q = K (R p + t)``.

    Only a point that lands inside the image is checked. One below it (near the feet: a level
    camera at 0.88 m sees the floor from about 1.5 m on) is not visible, so it vetoes nothing:
    checking the bottom row of its column instead would test the floor well beyond the point and
    stop the agent beside every nearby obstacle.
    """
    p = jnp.array([point[0], point[1], floor_height], jnp.float32)
    q = camera.intrinsics @ (camera.rotation @ p + camera.translation)
    h, w = camera.floor.shape
    z = q[2]
    safe_z = jnp.where(z > 1e-6, z, 1.0)
    u, v = q[0] / safe_z, q[1] / safe_z
    visible = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    col = jnp.clip(jnp.floor(u), 0, w - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(v), 0, h - 1).astype(jnp.int32)
    on_floor = visible & camera.floor[row, col]
    return FloorCheck(on_floor, visible, jnp.stack([u, v]))


def hazard_speed(d_obstacle: jnp.ndarray, params: PlannerParams) -> jnp.ndarray:
    """``f32[H, W]`` front speed ``max(1 - exp(-k_obstacle d_obs), min_speed)`` from the distance to
    obstacles in metres: the front slows near hazards, so paths keep their distance."""
    d = jnp.minimum(d_obstacle, _FAR)
    return jnp.maximum(-jnp.expm1(-params.k_obstacle * d), params.min_speed)


def plan_step(
    obstacle: jnp.ndarray,
    global_field: jnp.ndarray,
    goal: jnp.ndarray,
    pose: jnp.ndarray,
    params: PlannerParams,
    grid: GridSpec,
    camera: CameraView | None = None,
    *,
    window_cells: int = 40,
    solve_cells: int | None = None,
    path_steps: int = 160,
) -> StepPlan:
    """One low-level step: projected target, local solve, short-term goal, action, safety check.

    Args:
      obstacle: ``bool[H, W]`` the current occupancy map (unknown cells count as free).
      global_field: ``f32[H, W]`` the stage's travel time to ``goal`` (from :func:`plan_stage`).
      goal: ``f32[2]`` g_mid, world (x, y).
      pose: ``f32[3]`` agent (x, y, yaw).
      params: :class:`PlannerParams`; ``window_radius`` is clipped to ``window_cells`` cells.
      grid: the static :class:`GridSpec`.
      camera: optional :class:`CameraView` of the current frame for the floor-mask safety check.
      window_cells: static half side of the local window in cells (its size is a shape).
      solve_cells: static half side, at most ``window_cells``, of the window's centre where the
        local solve runs (the rest only slows the front near obstacles); ``window_radius`` is
        clipped to it. None: ``window_cells``. A solve on the centre equals one on the whole window,
        whose cells beyond ``window_radius`` are closed, and costs less.
      path_steps: static bound on the descent path's length in cells.

    Returns:
      :class:`StepPlan`.
    """
    pose = jnp.asarray(pose, jnp.float32)
    c = grid.cell_size
    agent = grid.clip_cell(grid.world_to_cell(pose[:2]))
    n = window_cells if solve_cells is None else min(solve_cells, window_cells)
    radius = jnp.clip(jnp.round(params.window_radius / c), 1, n).astype(jnp.int32)
    target = projected_target(global_field, agent, radius, path_steps)  # [2] global cell

    local_obstacle = crop_window(obstacle, agent, window_cells, True)
    speed = hazard_speed(distance_transform(local_obstacle, c), params)
    inner = slice(window_cells - n, window_cells + n + 1)
    local_obstacle, speed = local_obstacle[inner, inner], speed[inner, inner]
    r = jnp.arange(2 * n + 1) - n
    inside = jnp.maximum(jnp.abs(r)[:, None], jnp.abs(r)[None, :]) <= radius
    target_local = target - agent + n
    sources = jnp.zeros_like(local_obstacle).at[target_local[0], target_local[1]].set(True)
    # The grid method: in the batched step (bench kernels, B = 64) 1.3 ms per episode against
    # 2.2 ms with the strips, which win on larger maps.
    local_field = eikonal_distance(inside & ~local_obstacle, sources, c, speed, method="grid")

    lookahead = jnp.maximum(params.stg_lookahead / c, 1.0)
    stg_local, reachable = short_term_goal(local_field, lookahead)
    stg_world = grid.cell_to_world(stg_local - n + agent)
    target_world = grid.cell_to_world(target)
    # Unreachable inside the window: head for the projected target and let the map update.
    stg_world = jnp.where(reachable, stg_world, target_world)

    at_goal = jnp.linalg.norm(pose[:2] - goal) <= params.stop_radius
    action = discrete_action(pose, stg_world, params)
    if camera is None:
        floor_ok = jnp.bool_(True)
    else:
        check = floor_check(stg_world, camera)
        floor_ok = check.on_floor | ~check.visible
        # Halt and rotate toward g_st's side until it lands on floor.
        delta = stg_world - pose[:2]
        side = wrap_angle(jnp.arctan2(delta[1], delta[0]) - pose[2])
        veto = jnp.where(side > 0, TURN_LEFT, TURN_RIGHT)
        action = jnp.where((action == MOVE_FORWARD) & ~floor_ok, veto, action)
    action = jnp.where(at_goal, STOP, action).astype(jnp.int32)
    return StepPlan(action, stg_world, target_world, reachable, at_goal, floor_ok)
