"""Bird's-eye-view occupancy from world points, accumulated per episode by scatter (``bincount``).

Each episode has its own grid (the scenes differ): ``GridSpec``'s convention, cell (i, j) covers
x in [x0 + j c, x0 + (j + 1) c) and y in [y0 + i c, y0 + (i + 1) c), rows index y.

What a point says about its cell, by its height z above the floor (world z up):

- seen: ``-floor_tol <= z < band[1]``, the floor and the heights the agent's body occupies. Points
  above (wall tops, ceilings, shelves over the agent's head) say nothing about passing there, so
  they do not mark a cell explored. Only cells that received a seen point (where it is binned,
  see the nudge below) are explored: a cell a ray merely crossed is known free only at the height
  the ray crossed it (a horizontal camera's rays pass over tables), so sweeping rays would call
  cells explored without evidence of their floor.
- obstacle: seen, inside the obstacle band ``band[0] < z`` (bands from ``MAX_CLIMB`` = 0.10 m up
  to the agent's height 0.88 m block its body, as ``eval.world.scenes.Scene.obstacle``; the margin above
  absorbs depth noise at the top of the band), and not a floor-mask pixel. A surface seen from
  outside bounds a solid behind it, so given the camera centres, obstacle points are pushed
  ``nudge`` metres further along their ray (in the floor plane) before binning: a face lying on a
  cell edge (every face of the rasterised scenes) then lands in the solid's cell, not in the free
  cell in front of it (without it, oracle obstacle precision was 0.57-0.86).
- floor (free): seen and either ``|z| <= floor_tol`` or a floor-mask pixel below the band (the mask
  vouches for a point the height test alone would not take; a masked point at an obstacle's height
  contradicts the mask and counts as neither).

Counts, not flags, are kept so that ``planner_inputs`` can demand several hits (noise robustness).
Rays that crossed a cell at the band's heights (``perception.free_space``, when the pipeline is
asked for them) count with its floor points against its obstacle points.
Legend as in ``perception.types``; ``P`` points per episode (any frame dimensions, flattened).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from .morphology import dilate

__all__ = ["OBSTACLE_BAND", "FLOOR_TOL", "NUDGE", "MIN_HITS", "OccupancyMap", "crop", "empty", "update",
           "update_from_depth", "inflate", "occupied_cells", "planner_inputs"]

# (MAX_CLIMB, agent height + margin), metres. The margin is for safety: it also blocks objects
# starting just above the agent (a ProcTHOR cabinet at 0.89 m), which the scenes' rasters do not.
OBSTACLE_BAND = (0.10, 0.88 + 0.05)
FLOOR_TOL = 0.05  # metres: |z| within this is floor
NUDGE = 0.01  # metres an obstacle point is pushed away from the camera
# Obstacle points a cell needs: a wall cell met by a pixel column of a 160x120 image 10 m away
# still gets ~8 points per frame, a stray point (a depth edge artefact) 1. On rendered houses, 2
# rather than 1 raised oracle obstacle precision (0.967 to 0.981 in one house) at no IoU cost.
MIN_HITS = 2
FLOOR_RATIO = 0.5  # obstacle points per floor point above which a cell is an obstacle


@dataclasses.dataclass
class OccupancyMap:
    """Per-episode BEV evidence.

    Attributes:
      obstacle: i64[B, H, W], obstacle points per cell.
      floor: i64[B, H, W], free-floor points per cell.
      clear: f32[B, H, W], rays that crossed the cell at the band's heights
        (``perception.free_space``).
      explored: bool[B, H, W], cells that received a seen point.
      origin: f32[B, 2], each episode's grid corner (x0, y0), metres.
      cell_size: metres per cell, shared.
    """

    obstacle: torch.Tensor
    floor: torch.Tensor
    clear: torch.Tensor
    explored: torch.Tensor
    origin: torch.Tensor
    cell_size: float

    @property
    def shape(self) -> tuple[int, int]:
        """The grid's (H, W)."""
        return tuple(self.obstacle.shape[1:])


def empty(B: int, grid_shape: tuple[int, int], origin: torch.Tensor, cell_size: float,
          device=None) -> OccupancyMap:
    """An ``OccupancyMap`` with nothing seen; ``origin`` f32[B, 2] (x0, y0) per episode."""
    H, W = grid_shape
    origin = torch.as_tensor(origin, dtype=torch.float32, device=device).reshape(B, 2)
    zeros = torch.zeros((B, H, W), dtype=torch.int64, device=origin.device)
    return OccupancyMap(zeros, zeros.clone(), zeros.float(), zeros.bool(), origin, float(cell_size))


def crop(state: OccupancyMap, shape: tuple[int, int]) -> OccupancyMap:
    """The map cut to its first ``shape`` (H, W) cells (views, not copies): an episode whose
    house is smaller than the batch's storage sees a map of its own house's size."""
    H, W = shape
    return dataclasses.replace(state, obstacle=state.obstacle[:, :H, :W],
                               floor=state.floor[:, :H, :W], clear=state.clear[:, :H, :W],
                               explored=state.explored[:, :H, :W])


def _cells(rel_x: torch.Tensor, rel_y: torch.Tensor, shape: tuple[int, int]
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices into [B, H, W] of the cells holding points at ``(rel_x, rel_y)`` f32[B, ...]
    cell widths from their episode's grid corner, and whether each lies inside the grid
    (bool[B, ...]); outside points get the index of a cell of their episode (clamped), which the
    caller masks out.

    Indices are int32 where ``3 B H W`` allows (the counts' scatter reads half the bytes)."""
    H, W = shape
    B = rel_x.shape[0]
    lead = (B,) + (1,) * (rel_x.dim() - 1)
    fj, fi = torch.floor(rel_x), torch.floor(rel_y)
    cj, ci = fj.clamp(0, W - 1), fi.clamp(0, H - 1)
    inside = (cj == fj) & (ci == fi)  # NaN is never inside
    dtype = torch.int32 if 3 * B * H * W < 2 ** 31 else torch.int64
    base = (torch.arange(B, device=rel_x.device, dtype=dtype) * (H * W)).reshape(lead)
    flat = torch.add(cj.to(dtype), ci.to(dtype), alpha=W).add_(base)
    return flat, inside


def _classes(z: torch.Tensor, valid: torch.Tensor, floor_mask: torch.Tensor | None,
             band: tuple[float, float], floor_tol: float
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(seen, floor, obstacle) bool[B, ...] of the ``valid`` points at heights ``z`` (module
    docstring)."""
    seen = (z >= -floor_tol) & (z < band[1]) & valid
    high = z > band[0]
    floor = z.abs() <= floor_tol
    obstacle = seen & high
    if floor_mask is not None:
        obstacle &= ~floor_mask
        floor |= floor_mask & ~high
    return seen, floor & seen, obstacle


def _select(code: torch.Tensor, keep: torch.Tensor, spare: int) -> torch.Tensor:
    """``code`` where ``keep``, else ``spare``, by integer arithmetic (cheaper than ``where`` over
    millions of points)."""
    return (code - spare).mul_(keep).add_(spare)


def _add_counts(state: OccupancyMap, flat: torch.Tensor, seen: torch.Tensor, floor: torch.Tensor,
                obstacle_at: torch.Tensor, obstacle: torch.Tensor) -> OccupancyMap:
    """The map with the points' counts added: one ``bincount`` over three stacked grids, each
    point binned at most twice, at its own cell in the floor grid (a floor point) or the seen
    grid (another seen point), and at its nudged cell in the obstacle grid (an obstacle point);
    what counts for none goes to a spare bin."""
    B = flat.shape[0]
    H, W = state.shape
    cells = B * H * W
    spare = 3 * cells
    own = _select(torch.add(flat, (~floor).to(flat.dtype), alpha=cells), seen, spare)
    ahead = _select(obstacle_at + 2 * cells, obstacle, spare)
    counts = torch.bincount(torch.cat([own.reshape(-1), ahead.reshape(-1)]), minlength=spare + 1)
    counts = counts[:spare].view(3, B, H, W)
    hit = counts.bool()
    return OccupancyMap(
        obstacle=state.obstacle + counts[2],
        floor=state.floor + counts[0],
        clear=state.clear,
        explored=state.explored | hit[0] | hit[1] | hit[2],
        origin=state.origin,
        cell_size=state.cell_size,
    )


def update(state: OccupancyMap, points: torch.Tensor, valid: torch.Tensor,
           floor_mask: torch.Tensor | None = None, *, eye: torch.Tensor | None = None,
           nudge: float = NUDGE, band: tuple[float, float] = OBSTACLE_BAND,
           floor_tol: float = FLOOR_TOL) -> OccupancyMap:
    """Add a stage's points to the map (see the module docstring for what each point counts as).

    Args:
      state: the map so far.
      points: f32[B, ..., 3], world points (e.g. ``backproject``'s [B, T, h', w', 3]; a planar
        layout, ``backproject(..., planar=True)``, is read without a copy).
      valid: bool[B, ...], which points exist (invalid depth, missing frames).
      floor_mask: bool[B, ...], the floor segmentation of the same pixels, or None (height only).
      eye: f32[B, ..., 3] broadcastable to ``points``, the camera centre of each point (e.g.
        ``cam_to_world[:, :, None, None, :3, 3]``), or None (no nudge).
      nudge: metres to push obstacle points away from ``eye`` in the floor plane.
      band: (lo, hi) metres, the heights that block the agent.
      floor_tol: metres, how far from z = 0 a point still counts as floor by its height alone.

    Returns:
      The updated map (a new ``OccupancyMap``; ``state`` is not modified).
    """
    B = points.shape[0]
    c = state.cell_size
    x, y, z = points.movedim(-1, 0)
    lead = (B,) + (1,) * (x.dim() - 1)
    o = state.origin.to(x.dtype)
    ox, oy = o[:, 0].reshape(lead), o[:, 1].reshape(lead)
    flat, inside = _cells((x - ox) / c, (y - oy) / c, state.shape)
    seen, floor, obstacle = _classes(z, valid & inside, floor_mask, band, floor_tol)
    if eye is not None:
        rx, ry = x - eye[..., 0], y - eye[..., 1]
        norm = torch.hypot(rx, ry).clamp_min_(1e-9)
        ax, ay = torch.addcdiv(x, rx, norm, value=nudge), torch.addcdiv(y, ry, norm, value=nudge)
        obstacle_at, inside = _cells((ax - ox) / c, (ay - oy) / c, state.shape)
        obstacle &= inside
    else:
        obstacle_at = flat
    return _add_counts(state, flat, seen, floor, obstacle_at, obstacle)


def update_from_depth(state: OccupancyMap, depth: torch.Tensor, K: torch.Tensor,
                      cam_to_world: torch.Tensor, *, frame_valid: torch.Tensor | None = None,
                      floor_mask: torch.Tensor | None = None, stride: int = 1,
                      min_depth: float = 0.1, max_depth: float = 10.0, nudge: float = NUDGE,
                      band: tuple[float, float] = OBSTACLE_BAND,
                      floor_tol: float = FLOOR_TOL) -> OccupancyMap:
    """``update`` of the points ``backproject(depth, K, cam_to_world, stride=stride)`` (valid in
    frames ``frame_valid``), nudged away from their cameras, without forming the points.

    Each pixel's coordinates come straight from its ray, ``x = d z + t`` for the ray's world
    direction ``d`` (a row term plus a column term, ``perception.backproject``) and the camera
    centre ``t``, one coordinate plane at a time; the nudge moves along ``d`` in
    the floor plane, the direction from the camera to the point. The counts go to grids with a
    border one cell wide, which takes the points outside the map (clamped there) and is dropped
    after: no point needs an inside test. A point outside the map stays outside when nudged away
    from a camera inside it (the map is convex), as ``update`` wants; where a valid frame's camera
    lies outside its map, ``update`` itself runs. Frames are binned ``_CHUNK_FRAMES`` at a time
    (their planes stay in cache), all in one ``bincount``. The same map as ``update``: each
    point's own cell and height are computed as ``backproject`` and ``update`` compute them, and
    only a nudged cell may differ, for a point within a float32 rounding of a cell edge after the
    nudge.

    Args:
      state: the map so far.
      depth: f32[B, T, h, w], metric z-depth; K: f32[B, T, 3, 3]; cam_to_world: f32[B, T, 4, 4].
      frame_valid: bool[B, T], frames present (default all).
      floor_mask: bool[B, T, h, w], the floor segmentation at full resolution, or None.
      stride: keep every ``stride``-th pixel row and column.
      min_depth, max_depth: ``backproject``'s valid depth range.
      nudge, band, floor_tol: as ``update``.

    Returns:
      The updated map.
    """
    from .backproject import _ray_terms, backproject

    B, T, h, w = depth.shape
    H, W = state.shape
    c = state.cell_size
    s = stride
    mask = None if floor_mask is None else floor_mask[..., ::s, ::s]
    if frame_valid is not None:  # missing frames may hold anything: identity cameras there
        keep = frame_valid[:, :, None, None]
        K = torch.where(keep, K, torch.eye(3, dtype=K.dtype, device=K.device))
        cam_to_world = torch.where(keep, cam_to_world,
                                   torch.eye(4, dtype=cam_to_world.dtype, device=K.device))
    u = torch.arange(0, w, s, dtype=K.dtype, device=K.device)
    v = torch.arange(0, h, s, dtype=K.dtype, device=K.device)
    col, row = _ray_terms(K, cam_to_world[..., :3, :3], u, v)  # [B, T, w', 3], [B, T, h', 3]
    centre = cam_to_world[..., :3, 3]
    # each camera in cells from its grid corner: inside the map (by a margin far above rounding)
    o = state.origin.to(depth.dtype)
    camera = (centre[..., :2] - o[:, None]) / c  # [B, T, 2]
    margin = 1e-3
    limit = torch.tensor([W - margin, H - margin], dtype=camera.dtype, device=camera.device)
    inside = (camera >= margin).all(-1) & (camera <= limit).all(-1)
    if frame_valid is not None:
        inside |= ~frame_valid
    if not (bool(inside.all()) and bool(torch.isfinite(col).all())
            and bool(torch.isfinite(row).all()) and bool(torch.isfinite(centre).all())):
        # a camera off its map, or rays that are not finite: the points themselves
        points, valid = backproject(depth, K, cam_to_world, stride=s, min_depth=min_depth,
                                    max_depth=max_depth, planar=True)
        if frame_valid is not None:
            valid &= frame_valid[:, :, None, None]
        return update(state, points, valid, mask, eye=cam_to_world[:, :, None, None, :3, 3],
                      nudge=nudge, band=band, floor_tol=floor_tol)

    # four stacked grids with a border, floor, other seen, obstacle, and one for what counts for
    # none; a cell index is the floor clamped into the border, shifted by one
    Hp, Wp = H + 2, W + 2
    cells = B * Hp * Wp
    dtype = torch.int32 if 4 * cells < 2 ** 31 else torch.int64
    # frames one after another, a chunk at a time (the chunk's planes stay in cache); per frame:
    # its episode's grid corner and the index of its grid's first inner cell
    F = B * T
    episode = torch.arange(B, device=depth.device).repeat_interleave(T)
    corner = o[episode]  # [F, 2]
    base = episode.to(dtype) * (Hp * Wp) + (Wp + 1)  # [F]
    flat = lambda x: None if x is None else x.reshape(F, *x.shape[2:])  # noqa: E731
    depth_f, row, col, centre = flat(depth), flat(row), flat(col), flat(centre)
    frame_ok = flat(frame_valid)
    mask = flat(mask)
    rows, cols = row.shape[1], col.shape[1]
    codes = torch.empty(2, F, rows, cols, dtype=dtype, device=depth.device)
    for first in range(0, F, _CHUNK_FRAMES):
        part = slice(first, first + _CHUNK_FRAMES)
        _codes(codes[:, part], depth_f[part, ::s, ::s], row[part], col[part], centre[part],
               corner[part], base[part], None if frame_ok is None else frame_ok[part],
               None if mask is None else mask[part], (H, W), c, cells, min_depth, max_depth,
               nudge, band, floor_tol)
    counts = torch.bincount(codes.reshape(-1), minlength=4 * cells).view(4, B, Hp, Wp)
    hit = counts[:3].bool()
    inner = (slice(None), slice(1, -1), slice(1, -1))  # the grids less their border
    return OccupancyMap(
        obstacle=state.obstacle + counts[2][inner],
        floor=state.floor + counts[0][inner],
        clear=state.clear,
        explored=state.explored | (hit[0] | hit[1] | hit[2])[inner],
        origin=state.origin,
        cell_size=state.cell_size,
    )


_CHUNK_FRAMES = 64  # frames binned together by update_from_depth


def _codes(out, z, row, col, centre, corner, base, frame_ok, mask, shape, c, cells, min_depth,
           max_depth, nudge, band, floor_tol):
    """``update_from_depth``'s bins of a chunk of ``n`` frames, written to ``out`` [2, n, h', w']:
    each point's own cell in the floor (0), seen (1) or spare (3) grid, and its nudged cell in
    the obstacle (2) or spare grid. ``z`` [n, h', w'] the depths, ``row`` [n, h', 3] and ``col``
    [n, w', 3] the rays' terms, ``centre`` [n, 3] the cameras, ``corner`` [n, 2] their grids'
    corners, ``base`` [n] their grids' first inner cells; ``frame_ok`` bool[n] or None, ``mask``
    [n, h', w'] or None."""
    from .backproject import _depth_valid

    H, W = shape
    Wp = W + 2
    at = lambda x: x[:, None, None]  # noqa: E731  per frame, broadcast over its pixels
    # NaN and infinite depths are invalid either way; as 0 every ray's cell stays finite
    z = torch.nan_to_num(z, 0.0, 0.0, 0.0)
    valid = _depth_valid(z, min_depth, max_depth)
    if frame_ok is not None:
        valid &= at(frame_ok)
    # each point's coordinates as ``backproject`` and ``update`` compute them, one plane at a
    # time: world x and y in cells from the grid corner, and the height
    direction = [row[:, :, None, k] + col[:, None, :, k] for k in range(3)]  # the rays
    rel_x = (direction[0] * z).add_(at(centre[:, 0])).sub_(at(corner[:, 0])).div_(c)
    rel_y = (direction[1] * z).add_(at(centre[:, 1])).sub_(at(corner[:, 1])).div_(c)
    height = (direction[2] * z).add_(at(centre[:, 2]))
    seen, floor, obstacle = _classes(height, valid, mask, band, floor_tol)
    # integer-valued floats are exact below 2 ** 24: the index is summed there, converted once
    exact = 4 * cells < 2 ** 24

    def padded_cells(x, y, channel):
        j, i = x.floor_().clamp_(-1, W), y.floor_().clamp_(-1, H)
        first = at(base + channel * cells)
        if exact:
            return torch.add(j, i, alpha=Wp).add_(first.to(j.dtype))
        return torch.add(j.to(base.dtype), i.to(base.dtype), alpha=Wp).add_(first)

    # the nudge: along the ray in the floor plane, the direction from the camera to the point
    dx, dy = direction[0].div_(c), direction[1].div_(c)
    step = torch.addcmul(dx * dx, dy, dy).clamp_min_(1e-18).rsqrt_().mul_(nudge / c)
    ahead_x, ahead_y = torch.addcmul(rel_x, dx, step), torch.addcmul(rel_y, dy, step)
    # floor: grid 0, seen: 1, none: 3 (= 3 - 2 seen - floor, floor implying seen)
    out[0].copy_(padded_cells(rel_x, rel_y, 3).add_(seen, alpha=-2 * cells).add_(floor,
                                                                               alpha=-cells))
    out[1].copy_(padded_cells(ahead_x, ahead_y, 3).add_(obstacle, alpha=-cells))


def _disc(radius_cells: float, device) -> torch.Tensor:
    """f32[k, k]: 1 at cell offsets whose centre distance is below ``radius_cells``."""
    m = max(math.ceil(radius_cells - 1e-6) - 1, 0)
    d = torch.arange(-m, m + 1, dtype=torch.float32, device=device)
    return ((d[:, None] ** 2 + d[None, :] ** 2) < radius_cells ** 2 - 1e-6).float()


def inflate(obstacle: torch.Tensor, agent_radius: float, cell_size: float) -> torch.Tensor:
    """Morphological dilation of ``obstacle`` bool[B, H, W] by the agent's disc.

    A cell is blocked when its centre lies within ``agent_radius`` of an obstacle cell's edge, i.e.
    its centre distance to an obstacle cell's centre is below ``agent_radius + cell_size / 2``:
    the same rule as ``eval.world.scenes.Scene.navigable`` (the free space eroded by the radius).
    """
    return dilate(obstacle, _disc(agent_radius / cell_size + 0.5, obstacle.device))


def occupied_cells(state: OccupancyMap, min_hits: int = MIN_HITS,
                   floor_ratio: float = FLOOR_RATIO) -> torch.Tensor:
    """bool[B, H, W]: the obstacle cells before inflation (``planner_inputs`` explains the
    thresholds)."""
    free = state.floor + state.clear
    return (state.obstacle >= min_hits) & (state.obstacle > floor_ratio * free)


def planner_inputs(state: OccupancyMap, agent_radius: float = 0.18, min_hits: int = MIN_HITS,
                   min_floor_hits: int = 1, floor_ratio: float = FLOOR_RATIO
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The planner's maps.

    Args:
      state: the accumulated map.
      agent_radius: metres, the inflation radius.
      min_hits: obstacle points a cell needs to count as an obstacle.
      min_floor_hits: floor points a cell needs to count as free floor.
      floor_ratio: a cell is an obstacle only with more than ``floor_ratio`` obstacle points per
        floor point or clearing ray: depth noise and flying pixels scatter a few obstacle points
        over free floor that is seen (or seen through) again and again, while the floor under a
        solid stays hidden.

    Returns:
      (obstacle, unknown, floor), bool[B, H, W] each: obstacle cells inflated by ``agent_radius``;
      cells never explored; free-floor cells that are not (uninflated) obstacles.
    """
    occupied = occupied_cells(state, min_hits, floor_ratio)
    floor = (state.floor >= min_floor_hits) & ~occupied
    return inflate(occupied, agent_radius, state.cell_size), ~state.explored, floor
