"""The MVP-Nav planning step in plain numpy, scipy and scikit-fmm, the way the peers run it.

SemExp and the authors' release recompute a full-map scikit-fmm field at every step; this module
does the same, one episode at a time. It is the parity oracle for the JAX kernels in
``mvpnav_jax`` (same formulas, same tie-breaking) and the baseline of ``mvpnav bench kernels``.
Only numpy, scipy and scikit-fmm do the work here; ``mvpnav_jax`` supplies the parameter and grid
types.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.ma as ma
import skfmm
from scipy import ndimage

from mvpnav_jax import GridSpec, PlannerParams

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])


class RefStage(NamedTuple):
    goal: np.ndarray  # [2]
    has_goal: bool
    field: np.ndarray  # [H, W]
    layers: dict  # semantic, directional, traversability, total: [H, W] each


class RefStep(NamedTuple):
    action: int
    short_term_goal: np.ndarray  # [2]
    projected_target: np.ndarray  # [2]
    local_reachable: bool
    at_goal: bool


def _p(params: PlannerParams) -> dict:
    return {k: float(v) for k, v in vars(params).items()}


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def edt(mask: np.ndarray, cell_size: float) -> np.ndarray:
    """Distance in metres to the nearest True cell; +inf everywhere when there is none."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask) * cell_size


def travel_time(traversable, sources, cell_size, speed=None, order=1) -> np.ndarray:
    """scikit-fmm travel time from ``sources`` over ``traversable`` cells; +inf unreachable."""
    if not sources.any():
        return np.full(sources.shape, np.inf)
    passable = traversable | sources
    phi = ma.masked_array(np.where(sources, 0.0, 1.0), ~passable)
    if speed is None:
        out = skfmm.distance(phi, dx=cell_size, order=order)
    else:
        out = skfmm.travel_time(phi, np.where(passable, speed, 1.0), dx=cell_size, order=order)
    return ma.filled(out.astype(np.float64), np.inf)


def cell_centers(grid: GridSpec):
    h, w = grid.shape
    xs = grid.origin[0] + (np.arange(w) + 0.5) * grid.cell_size
    ys = grid.origin[1] + (np.arange(h) + 0.5) * grid.cell_size
    return xs, ys


def to_cell(grid: GridSpec, xy) -> np.ndarray:
    h, w = grid.shape
    j = int(np.floor((xy[0] - grid.origin[0]) / grid.cell_size))
    i = int(np.floor((xy[1] - grid.origin[1]) / grid.cell_size))
    return np.array([min(max(i, 0), h - 1), min(max(j, 0), w - 1)])


def to_world(grid: GridSpec, rc) -> np.ndarray:
    return np.array(
        [grid.origin[0] + (rc[1] + 0.5) * grid.cell_size, grid.origin[1] + (rc[0] + 0.5) * grid.cell_size]
    )


def value_layers(obstacle, unknown, entities, pose, heading, params, grid, explore=None) -> dict:
    """The three layers and their product, entity by entity over the full map as the release does."""
    c = grid.cell_size
    near_unknown = np.zeros_like(unknown)
    near_unknown[1:] |= unknown[:-1]
    near_unknown[:-1] |= unknown[1:]
    near_unknown[:, 1:] |= unknown[:, :-1]
    near_unknown[:, :-1] |= unknown[:, 1:]
    frontier = near_unknown & ~unknown & ~obstacle
    d_obs = edt(obstacle, c)
    layers = layers_from_distances(edt(frontier, c), d_obs, edt(unknown, c), entities, pose,
                                   heading, params, grid, explore)
    return {**layers, "d_obstacle": d_obs}


def layers_from_distances(d_frontier, d_obstacle, d_unknown, entities, pose, heading, params,
                          grid, explore=None) -> dict:
    """``value_layers`` given the maps' distance transforms (metres, [H, W])."""
    p = _p(params)
    c = grid.cell_size
    xs, ys = cell_centers(grid)
    X, Y = np.meshgrid(xs, ys)
    center = np.asarray(entities.center, np.float64)
    extent = np.asarray(entities.extent, np.float64)
    score = np.asarray(entities.score, np.float64)
    explored = np.asarray(entities.explored, bool)
    valid = np.asarray(entities.valid, bool)
    attraction = np.zeros(grid.shape)
    for n in np.flatnonzero(valid):
        sigma = max(p["sigma_extent"] * 0.5 * np.hypot(*extent[n]), p["sigma_min"])
        eta = p["eta_explored"] if explored[n] else 1.0
        d2 = (X - center[n, 0]) ** 2 + (Y - center[n, 1]) ** 2
        attraction += score[n] * eta * np.exp(-d2 / (2 * sigma**2))
    if explore is None:
        explore = 0.0 if np.any(valid & (score > 0)) else 1.0
    d_f = np.minimum(d_frontier, 1e4)
    reward = explore * p["explore_weight"] * np.exp(-(d_f**2) / (2 * p["explore_sigma"] ** 2))
    semantic = np.minimum(attraction + reward, 1.0)
    dtheta = wrap(np.arctan2(Y - pose[1], X - pose[0]) - heading)
    own_cell = (np.abs(X - pose[0]) <= c / 2) & (np.abs(Y - pose[1]) <= c / 2)
    directional = np.exp(-(dtheta**2) / (2 * p["sigma_theta"] ** 2)) * (
        (np.abs(dtheta) <= np.pi / 2) & ~own_cell
    )
    trav = np.minimum(
        1 - np.exp(-p["k_obstacle"] * np.minimum(d_obstacle, 1e4)),
        1 - np.exp(-p["k_unknown"] * np.minimum(d_unknown, 1e4)),
    )
    return {
        "semantic": semantic,
        "directional": directional,
        "traversability": trav,
        "total": semantic * directional * trav,
    }


def soft_goal_cost(row, params, temperature: float) -> float:
    """``mvpnav_jax.soft_goal_cost`` of a tuning row (``eval.tune.decision_data.TuneRow``: its
    live cells' centres, distances, bearings and costs, its entities) under ``params``, in numpy
    and float64, entity by entity."""
    p = _p(params)
    e = row.entities
    x, y = np.asarray(row.xy, np.float64).T
    attraction = np.zeros(len(x))
    for n in np.flatnonzero(e["valid"]):
        sigma = max(p["sigma_extent"] * 0.5 * np.hypot(*e["extent"][n]), p["sigma_min"])
        eta = p["eta_explored"] if e["explored"][n] else 1.0
        d2 = (x - e["center"][n, 0]) ** 2 + (y - e["center"][n, 1]) ** 2
        attraction += e["score"][n] * eta * np.exp(-d2 / (2 * sigma**2))
    d_f = np.minimum(np.asarray(row.d_frontier, np.float64), 1e4)
    reward = row.explore * p["explore_weight"] * np.exp(-(d_f**2) / (2 * p["explore_sigma"] ** 2))
    dtheta = np.asarray(row.dtheta, np.float64)
    directional = np.exp(-(dtheta**2) / (2 * p["sigma_theta"] ** 2)) * (np.abs(dtheta) <= np.pi / 2)
    trav = np.minimum(1 - np.exp(-p["k_obstacle"] * np.minimum(row.d_obstacle, 1e4)),
                      1 - np.exp(-p["k_unknown"] * np.minimum(row.d_unknown, 1e4)))
    total = np.minimum(attraction + reward, 1.0) * directional * trav
    t_max = max(total.max(), 1e-12)
    w = np.exp((total - t_max) / (temperature * t_max))
    return float(np.sum(w * row.cost) / np.sum(w))


def hazard_speed(d_obstacle, params) -> np.ndarray:
    p = _p(params)
    return np.maximum(1 - np.exp(-p["k_obstacle"] * np.minimum(d_obstacle, 1e4)), p["min_speed"])


def plan_stage(obstacle, unknown, entities, pose, heading, params, grid, explore=None, order=1):
    layers = value_layers(obstacle, unknown, entities, pose, heading, params, grid, explore)
    xs, ys = cell_centers(grid)
    near = np.hypot(xs[None, :] - pose[0], ys[:, None] - pose[1]) < _p(params)["min_goal_distance"]
    total = np.where(near, 0.0, layers["total"])
    has_goal = bool(total.max() > 0)
    if has_goal:
        goal = to_world(grid, np.unravel_index(np.argmax(total), total.shape))
    else:
        goal = np.asarray(pose[:2], np.float64)
    sources = np.zeros(grid.shape, bool)
    sources[tuple(to_cell(grid, goal))] = True
    speed = hazard_speed(layers.pop("d_obstacle"), params)
    field = travel_time(~obstacle, sources, grid.cell_size, speed, order)
    return RefStage(goal, has_goal, field, layers)


def descent_path(field, start, num_steps) -> np.ndarray:
    f = np.where(np.isfinite(field), field, 1e30)
    padded = np.pad(f, 1, constant_values=1e30)
    cell = np.array(start)
    path = [cell]
    for _ in range(num_steps):
        nb = cell[None] + NEIGHBOURS
        vals = padded[nb[:, 0] + 1, nb[:, 1] + 1]
        k = int(np.argmin(vals))
        if vals[k] < padded[cell[0] + 1, cell[1] + 1]:
            cell = nb[k]
        path.append(cell)
    return np.array(path)


def plan_step(obstacle, field, goal, pose, params, grid, window_cells=40, path_steps=160, order=1):
    p = _p(params)
    c = grid.cell_size
    agent = to_cell(grid, pose)
    radius = int(np.clip(np.round(p["window_radius"] / c), 1, window_cells))
    path = descent_path(field, agent, path_steps)
    cheb = np.abs(path - agent).max(axis=1)
    out = np.flatnonzero(cheb >= radius)
    target = path[out[0]] if out.size else path[-1]

    half = window_cells
    local_obs = np.pad(obstacle, half, constant_values=True)[
        agent[0] : agent[0] + 2 * half + 1, agent[1] : agent[1] + 2 * half + 1
    ]
    r = np.arange(2 * half + 1) - half
    inside = np.maximum(np.abs(r)[:, None], np.abs(r)[None, :]) <= radius
    src = np.zeros_like(local_obs)
    tl = target - agent + half
    src[tl[0], tl[1]] = True
    speed = hazard_speed(edt(local_obs, c), params)
    local = travel_time(inside & ~local_obs, src, c, speed, order)

    look = max(p["stg_lookahead"] / c, 1.0)
    disc = (r[:, None] ** 2 + r[None, :] ** 2) <= look**2
    vals = np.where(disc & np.isfinite(local), local, 1e30)
    flat = int(np.argmin(vals))
    reachable = bool(vals.reshape(-1)[flat] < 1e30)
    target_world = to_world(grid, target)
    if reachable:
        stg = to_world(grid, np.array(np.unravel_index(flat, vals.shape)) - half + agent)
    else:
        stg = target_world
    at_goal = bool(np.hypot(*(np.asarray(pose[:2]) - goal)) <= p["stop_radius"])
    d = stg - np.asarray(pose[:2])
    err = wrap(np.arctan2(d[1], d[0]) - pose[2])
    if at_goal:
        action = STOP
    elif abs(err) > 0.5 * p["turn_angle"]:
        action = TURN_LEFT if err > 0 else TURN_RIGHT
    else:
        action = MOVE_FORWARD
    return RefStep(action, stg, target_world, reachable, at_goal)


def planning_step(obstacle, unknown, entities, pose, heading, params, grid, explore=None, order=1):
    """One step as the peers run it: the whole value map and a full-map field, then the low level."""
    stage = plan_stage(obstacle, unknown, entities, pose, heading, params, grid, explore, order)
    return stage, plan_step(obstacle, stage.field, stage.goal, pose, params, grid, order=order)
