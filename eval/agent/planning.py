"""The agent's JAX side: batched, jitted stage plans and steps on the episodes' maps.

Every episode's map is the grid of its scene's raster with its corner at the origin: the planner
works in map coordinates, ``local = world - corner``, so one static ``GridSpec`` serves every
house of a batch. Steps run for the whole batch, each on windows of its maps around its agent
(all that ``plan_step`` reads). Stage plans (a global Eikonal solve each) run
only for the episodes whose stage ended, each on a crop of its map: the explored cells, the agent
and the approach point with a margin, in sides rounded up to ``CROP_STEP`` cells (a few compiled
shapes). Unknown cells have no value (their traversability is 0), so the crop holds the whole
value map and its argmax; the field is +inf outside it. Episodes with the same crop shape are
solved together, padded to a bucket of 1, 2, 4, ... under ``vmap`` (no ``cond`` there; on CPU,
where ``batched`` maps, one at a time). Everything goes
through ``mvpnav_jax.batched``, which maps episode by episode on CPU, and a crop depends on its
own episode only, so an episode's plan never depends on its batch neighbours.

Legend: ``B`` batch slots, ``E`` episodes planned together, ``H, W`` map, ``N`` entity rows,
``h, w`` image.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from mvpnav_jax import (CameraView, Entities, GridSpec, PlannerParams, StagePlan, StepPlan, batched,
                        plan_stage, plan_step, resolve_strategy)

__all__ = ["Planner", "bucket_size", "crop_box", "step_windows", "CROP_STEP", "CROP_MARGIN",
           "STEP_WINDOW", "clear_footprint", "disc_window"]

CROP_STEP = 128  # crop sides are multiples of this (or the map's side)
CROP_MARGIN = 1.0  # metres around the explored cells, the agent and the approach point
STEP_WINDOW = 40  # plan_step's window_cells: the half side of its local window
# A step reads its maps within STEP_WINDOW cells of the agent's cell (the local window, and the
# descent of the global field up to where it leaves that window); two more cells absorb the
# rounding of the agent's cell in the window's frame.
_STEP_HALF = STEP_WINDOW + 2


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


def crop_box(known: np.ndarray, points: np.ndarray, cell_size: float
             ) -> tuple[int, int, int, int]:
    """(i0, j0, h, w): the crop of a map around its ``known`` bool[H, W] cells and ``points``
    f32[K, 2] (map frame), with ``CROP_MARGIN`` around them, sides rounded up to ``CROP_STEP``
    (at most the map's) and shifted to lie inside the map."""
    H, W = known.shape
    m = int(np.ceil(CROP_MARGIN / cell_size))
    rows, cols = np.nonzero(known.any(1))[0], np.nonzero(known.any(0))[0]
    pi = (np.asarray(points)[:, 1] / cell_size).astype(int)
    pj = (np.asarray(points)[:, 0] / cell_size).astype(int)
    lo_i, hi_i = min([*rows[:1], *pi]) - m, max([*rows[-1:], *pi]) + m + 1
    lo_j, hi_j = min([*cols[:1], *pj]) - m, max([*cols[-1:], *pj]) + m + 1
    h = min(-(-(hi_i - lo_i) // CROP_STEP) * CROP_STEP, H)
    w = min(-(-(hi_j - lo_j) // CROP_STEP) * CROP_STEP, W)
    i0 = int(np.clip(lo_i - (h - (hi_i - lo_i)) // 2, 0, H - h))
    j0 = int(np.clip(lo_j - (w - (hi_j - lo_j)) // 2, 0, W - w))
    return i0, j0, h, w


def disc_window(shape: tuple[int, int], center: np.ndarray, radius: float, cell_size: float):
    """The map window around the disc of ``radius`` metres about ``center`` (x, y), clipped to a
    map of ``shape`` (H, W): (window, x, y), ``window`` a pair of slices and ``x``, ``y`` the
    metres of its cell centres [h, w]; None when it lies off the map."""
    n = int(np.ceil(radius / cell_size)) + 1
    ci, cj = int(center[1] / cell_size), int(center[0] / cell_size)
    i0, i1 = max(ci - n, 0), min(ci + n + 1, shape[0])
    j0, j1 = max(cj - n, 0), min(cj + n + 1, shape[1])
    if i0 >= i1 or j0 >= j1:
        return None
    ii, jj = np.mgrid[i0:i1, j0:j1]
    return (slice(i0, i1), slice(j0, j1)), (jj + 0.5) * cell_size, (ii + 0.5) * cell_size


def clear_footprint(obstacle: np.ndarray, pose: np.ndarray, radius: float, cell_size: float
                    ) -> np.ndarray:
    """A copy of ``obstacle`` bool[E, h, w] with the cells whose centres lie within ``radius``
    metres of each agent's (x, y) ``pose`` f32[E, >= 2] (the maps' frame) free: the agent's own
    footprint is free, and a centre near a wall falls inside the inflation, where no field
    reaches it (SemExp clears it alike)."""
    out = obstacle.copy()
    for e in range(len(out)):
        disc = disc_window(out.shape[1:], pose[e], radius, cell_size)
        if disc is None:  # off the map (a free slot's pose)
            continue
        window, x, y = disc
        out[e][window] &= np.hypot(x - pose[e, 0], y - pose[e, 1]) > radius
    return out


def step_windows(obstacle: np.ndarray, field: np.ndarray, pose: np.ndarray, cell_size: float,
                 half: int = _STEP_HALF, extent: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``[B, 2 half + 1, 2 half + 1]`` windows of the maps around each agent's cell.

    Args:
      obstacle: bool[B, H, W]; cells off the map read True.
      field: f32[B, H, W]; cells off the map read +inf.
      pose: f32[B, 3] (map frame).
      extent: i64[B, 2], each map's own (H, W) within the storage (a smaller house's map fills
        the leading corner); cells beyond it are off the map. Default: the whole storage.

    Returns:
      (obstacle windows, field windows, offset f32[B, 2]): a window's frame is the map's
      shifted by ``offset`` (x, y) metres, so ``pose[:, :2] - offset`` is the pose in it.
    """
    B = obstacle.shape[0]
    extent = np.broadcast_to(obstacle.shape[1:], (B, 2)) if extent is None else extent
    n = 2 * half + 1
    out_obstacle = np.ones((B, n, n), bool)
    out_field = np.full((B, n, n), np.inf, np.float32)
    ci = np.clip(np.floor(pose[:, 1] / cell_size).astype(int), 0, extent[:, 0] - 1)
    cj = np.clip(np.floor(pose[:, 0] / cell_size).astype(int), 0, extent[:, 1] - 1)
    for b in range(B):
        H, W = extent[b]
        i0, j0 = ci[b] - half, cj[b] - half
        a0, a1 = max(i0, 0), min(i0 + n, H)
        b0, b1 = max(j0, 0), min(j0 + n, W)
        out_obstacle[b, a0 - i0:a1 - i0, b0 - j0:b1 - j0] = obstacle[b, a0:a1, b0:b1]
        out_field[b, a0 - i0:a1 - i0, b0 - j0:b1 - j0] = field[b, a0:a1, b0:b1]
    offset = np.stack([(cj - half) * cell_size, (ci - half) * cell_size], -1).astype(np.float32)
    return out_obstacle, out_field, offset


class Planner:
    """Batched planning for ``batch_size`` slots on maps of ``cell_size`` cells, each episode's of
    its own shape.

    Every call takes the planner's hyperparameters per episode (a ``PlannerParams`` whose leaves
    have the episodes' leading axis): they are traced arguments of the compiled kernels, so slots
    running different sweep points share one program.

    Args:
      cell_size: metres.
      batch_size: B.
      window_radius: metres, the largest ``PlannerParams.window_radius`` the steps will see: it
        fixes the compiled size of the local solve's window (a static shape), so episodes whose
        window radii differ run on planners of their own.
      floor_check: whether steps run the floor-mask safety check (the semantic re-projection).
      strategy: ``mvpnav_jax.batched``'s.
      footprint: metres around the agent whose cells count as free in every plan
        (``clear_footprint``); 0: none.
    """

    def __init__(self, cell_size: float, batch_size: int, window_radius: float,
                 floor_check: bool = True, strategy: str = "auto", footprint: float = 0.0):
        self.cell_size = cell_size
        self.footprint = footprint
        self.batch_size = batch_size
        self.floor_check = floor_check

        window = GridSpec((2 * _STEP_HALF + 1,) * 2, cell_size, (0.0, 0.0))
        # the local solve needs only the window_radius around the agent
        solve = min(STEP_WINDOW, math.ceil(float(window_radius) / cell_size))
        kw = dict(window_cells=STEP_WINDOW, solve_cells=solve)

        def step_one(obstacle, field, goal, pose, params, camera):
            return plan_step(obstacle, field, goal, pose, params, window, camera, **kw)

        def step_blind(obstacle, field, goal, pose, params):
            return plan_step(obstacle, field, goal, pose, params, window, **kw)

        self._strategy = strategy
        self._vectorised = resolve_strategy(strategy) == "vmap"
        self._stages: dict[tuple[int, int], object] = {}  # a jitted solver per crop shape
        self._step = jax.jit(batched(step_one if floor_check else step_blind, strategy))
        self._layers = {}  # a jitted whole-map plan with its layers per map shape

    def _stage_fn(self, shape: tuple[int, int]):
        """The batched stage solver on crops of ``shape``."""
        if shape not in self._stages:
            grid = GridSpec(shape, self.cell_size, (0.0, 0.0))

            def stage_one(obstacle, unknown, entities, pose, heading, explore, goal, use_goal,
                          params):
                return plan_stage(obstacle, unknown, entities, pose, heading, params, grid,
                                  explore, goal, use_goal)

            self._stages[shape] = jax.jit(batched(stage_one, self._strategy))
        return self._stages[shape]

    def stage(self, obstacle, unknown, entities: Entities, pose, heading, explore, goal,
              use_goal, params: PlannerParams) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """Stage plans of E episodes: obstacle, unknown E bool maps [h_e, w_e] (each episode's
        own shape); entities [E, N]; pose f32[E, 3] (map frame); heading, explore f32[E]; goal
        f32[E, 2] and use_goal bool[E], the find-mode approach points; params with leaves [E].

        Returns:
          (g_mid f32[E, 2] map frame, has_goal bool[E], E fields f32[h_e, w_e], +inf off the
          crop).
        """
        unknown = [np.asarray(u, bool) for u in unknown]
        pose, goal = np.asarray(pose, np.float32), np.asarray(goal, np.float32)
        heading, explore = np.asarray(heading, np.float32), np.asarray(explore, np.float32)
        use_goal = np.asarray(use_goal, bool)
        entities = jax.tree_util.tree_map(np.asarray, entities)
        params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
        n = len(pose)
        c = self.cell_size
        obstacle = [np.asarray(o, bool) for o in obstacle]
        if self.footprint > 0:
            obstacle = [clear_footprint(o[None], pose[k:k + 1], self.footprint, c)[0]
                        for k, o in enumerate(obstacle)]
        boxes = [crop_box(~unknown[k], np.stack([pose[k, :2], goal[k]])[[True, use_goal[k]]], c)
                 for k in range(n)]
        out_goal = np.zeros((n, 2), np.float32)
        out_has = np.zeros(n, bool)
        out_field = [np.full(o.shape, np.inf, np.float32) for o in obstacle]
        for shape in sorted({(h, w) for _, _, h, w in boxes}):
            group = [k for k in range(n) if boxes[k][2:] == shape]
            h, w = shape
            crop = lambda a, k: a[k][boxes[k][0]:boxes[k][0] + h, boxes[k][1]:boxes[k][1] + w]  # noqa: E731
            shift = np.array([[boxes[k][1] * c, boxes[k][0] * c] for k in group], np.float32)
            ents = jax.tree_util.tree_map(lambda x: x[group], entities)
            ents = dataclasses.replace(ents, center=ents.center - shift[:, None])
            local_pose = pose[group].copy()
            local_pose[:, :2] -= shift
            args = (np.stack([crop(obstacle, k) for k in group]),
                    np.stack([crop(unknown, k) for k in group]), ents, local_pose,
                    heading[group], explore[group], goal[group] - shift, use_goal[group],
                    jax.tree_util.tree_map(lambda x: x[group], params))
            solve = self._stage_fn(shape)
            if self._vectorised:
                plan = solve(*_pad(args, bucket_size(len(group), self.batch_size)))
            else:  # mapped: one at a time costs the same and compiles one size only
                parts = [solve(*jax.tree_util.tree_map(lambda x: x[g:g + 1], args))
                         for g in range(len(group))]
                plan = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts)
            goals, has, fields = (np.asarray(x)[:len(group)]
                                  for x in (plan.goal, plan.has_goal, plan.field))
            for g, k in enumerate(group):
                i0, j0 = boxes[k][:2]
                out_goal[k], out_has[k] = goals[g] + shift[g], has[g]
                out_field[k][i0:i0 + h, j0:j0 + w] = fields[g]
        return out_goal, out_has, out_field

    def layers(self, obstacle, unknown, entities: Entities, pose, heading, explore, goal,
               use_goal, params: PlannerParams) -> StagePlan:
        """One episode's stage plan on its whole map [H, W] with its value layers (for the
        report's figure); params with scalar leaves."""
        shape = tuple(np.shape(obstacle))
        if shape not in self._layers:
            grid = GridSpec(shape, self.cell_size, (0.0, 0.0))
            self._layers[shape] = jax.jit(lambda *a: plan_stage(*a[:5], a[-1], grid, *a[5:-1],
                                                                return_layers=True))
        return self._layers[shape](obstacle, unknown, entities, jnp.asarray(pose, jnp.float32),
                                   jnp.float32(heading), jnp.float32(explore),
                                   jnp.asarray(goal, jnp.float32), jnp.bool_(use_goal),
                                   params.as_arrays())

    def step(self, obstacle, field, goal, pose, params: PlannerParams, camera: CameraView | None,
             extent: np.ndarray | None = None) -> StepPlan:
        """One step of all B slots: obstacle bool[B, H, W], field f32[B, H, W], goal f32[B, 2],
        pose f32[B, 3] (map frame), params with leaves [B], camera a ``CameraView`` of [B, ...]
        arrays (map frame), extent i64[B, 2] each map's own shape within the storage
        (``step_windows``).

        Each slot's step runs on the windows of its maps around the agent (``step_windows``),
        all that ``plan_step`` reads; the plan's points are in the map frame.
        """
        pose = np.asarray(pose, np.float32)
        obstacle, field, offset = step_windows(np.asarray(obstacle), np.asarray(field), pose,
                                               self.cell_size, extent=extent)
        local_pose = pose.copy()
        local_pose[:, :2] -= offset
        if self.footprint > 0:
            obstacle = clear_footprint(obstacle, local_pose, self.footprint, self.cell_size)
        args = (obstacle, field, np.asarray(goal, np.float32) - offset, local_pose,
                jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params))
        if self.floor_check:
            # p_cam = R (p_window + offset) + t
            shift = np.concatenate([offset, np.zeros((len(pose), 1), np.float32)], -1)
            t = np.asarray(camera.translation) + np.einsum("bij,bj->bi", np.asarray(camera.rotation),
                                                          shift)
            plan = self._step(*args, camera._replace(translation=t.astype(np.float32)))
        else:
            plan = self._step(*args)
        return plan._replace(short_term_goal=np.asarray(plan.short_term_goal) + offset,
                             projected_target=np.asarray(plan.projected_target) + offset)
