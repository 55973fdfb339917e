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
  to the agent's height 0.88 m block its body, as ``eval.scenes.Scene.obstacle``; the margin above
  absorbs depth noise at the top of the band), and not a floor-mask pixel. A surface seen from
  outside bounds a solid behind it, so given the camera centres, obstacle points are pushed
  ``nudge`` metres further along their ray (in the floor plane) before binning: a face lying on a
  cell edge (every face of the rasterised scenes) then lands in the solid's cell, not in the free
  cell in front of it (without it, oracle obstacle precision was 0.57-0.86).
- floor (free): seen and either ``|z| <= floor_tol`` or a floor-mask pixel below the band (the mask
  vouches for a point the height test alone would not take; a masked point at an obstacle's height
  contradicts the mask and counts as neither).

Counts, not flags, are kept so that ``planner_inputs`` can demand several hits (noise robustness).
Legend as in ``perception.types``; ``P`` points per episode (any frame dimensions, flattened).
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

__all__ = ["OBSTACLE_BAND", "FLOOR_TOL", "NUDGE", "MIN_HITS", "OccupancyMap", "empty", "update",
           "inflate", "planner_inputs"]

# (MAX_CLIMB, agent height + margin), metres. The margin is for safety: it also blocks objects
# starting just above the agent (a ProcTHOR cabinet at 0.89 m), which the scenes' rasters do not.
OBSTACLE_BAND = (0.10, 0.88 + 0.05)
FLOOR_TOL = 0.05  # metres: |z| within this is floor
NUDGE = 0.01  # metres an obstacle point is pushed away from the camera
# Obstacle points a cell needs: a wall cell met by a pixel column of a 160x120 image 10 m away
# still gets ~8 points per frame, a stray point (a depth edge artefact) 1. On rendered houses, 2
# rather than 1 raised oracle obstacle precision (0.967 to 0.981 in one house) at no IoU cost.
MIN_HITS = 2


@dataclasses.dataclass
class OccupancyMap:
    """Per-episode BEV evidence.

    Attributes:
      obstacle: i64[B, H, W], obstacle points per cell.
      floor: i64[B, H, W], free-floor points per cell.
      explored: bool[B, H, W], cells that received a seen point.
      origin: f32[B, 2], each episode's grid corner (x0, y0), metres.
      cell_size: metres per cell, shared.
    """

    obstacle: torch.Tensor
    floor: torch.Tensor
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
    return OccupancyMap(zeros, zeros.clone(), zeros.bool(), origin, float(cell_size))


def _cells(xy: torch.Tensor, origin: torch.Tensor, cell_size: float,
           shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices into [B, H, W] of the cells holding ``xy`` f32[B, P, 2], and whether each lies
    inside its episode's grid (bool[B, P]); outside points get index 0."""
    H, W = shape
    B = xy.shape[0]
    rel = (xy - origin[:, None, :].to(xy.dtype)) / cell_size
    j, i = torch.floor(rel[..., 0]), torch.floor(rel[..., 1])
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    b = torch.arange(B, device=xy.device)[:, None]
    flat = (b * H + i.clamp(0, H - 1).long()) * W + j.clamp(0, W - 1).long()
    return torch.where(inside, flat, torch.zeros_like(flat)), inside


def _count(flat: torch.Tensor, keep: torch.Tensor, B: int, shape: tuple[int, int]) -> torch.Tensor:
    """i64[B, H, W]: how many kept points fall in each cell."""
    H, W = shape
    return torch.bincount(flat[keep], minlength=B * H * W).view(B, H, W)


def update(state: OccupancyMap, points: torch.Tensor, valid: torch.Tensor,
           floor_mask: torch.Tensor | None = None, *, eye: torch.Tensor | None = None,
           nudge: float = NUDGE, band: tuple[float, float] = OBSTACLE_BAND,
           floor_tol: float = FLOOR_TOL) -> OccupancyMap:
    """Add a stage's points to the map (see the module docstring for what each point counts as).

    Args:
      state: the map so far.
      points: f32[B, ..., 3], world points (e.g. ``backproject``'s [B, T, h', w', 3]).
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
    pts = points.reshape(B, -1, 3)
    ok = valid.reshape(B, -1)
    mask = torch.zeros_like(ok) if floor_mask is None else floor_mask.reshape(B, -1)
    z = pts[..., 2]
    flat, inside = _cells(pts[..., :2], state.origin, state.cell_size, state.shape)
    seen = ok & inside & (z >= -floor_tol) & (z < band[1])
    obstacle = seen & (z > band[0]) & ~mask
    floor = seen & ((z.abs() <= floor_tol) | (mask & (z <= band[0])))
    if eye is not None:
        ray = (points[..., :2] - eye[..., :2]).reshape(B, -1, 2)
        ahead = pts[..., :2] + nudge * ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        flat_ahead, inside = _cells(ahead, state.origin, state.cell_size, state.shape)
        obstacle_at, obstacle = flat_ahead, obstacle & inside
    else:
        obstacle_at = flat
    return OccupancyMap(
        obstacle=state.obstacle + _count(obstacle_at, obstacle, B, state.shape),
        floor=state.floor + _count(flat, floor, B, state.shape),
        explored=state.explored | (_count(flat, seen, B, state.shape) > 0)
        | (_count(obstacle_at, obstacle, B, state.shape) > 0),
        origin=state.origin,
        cell_size=state.cell_size,
    )


def _disc(radius_cells: float, device) -> torch.Tensor:
    """f32[k, k]: 1 at cell offsets whose centre distance is below ``radius_cells``."""
    m = max(math.ceil(radius_cells - 1e-6) - 1, 0)
    d = torch.arange(-m, m + 1, dtype=torch.float32, device=device)
    return ((d[:, None] ** 2 + d[None, :] ** 2) < radius_cells ** 2 - 1e-6).float()


def inflate(obstacle: torch.Tensor, agent_radius: float, cell_size: float) -> torch.Tensor:
    """Morphological dilation of ``obstacle`` bool[B, H, W] by the agent's disc.

    A cell is blocked when its centre lies within ``agent_radius`` of an obstacle cell's edge, i.e.
    its centre distance to an obstacle cell's centre is below ``agent_radius + cell_size / 2``:
    the same rule as ``eval.scenes.Scene.navigable`` (the free space eroded by the radius).
    """
    kernel = _disc(agent_radius / cell_size + 0.5, obstacle.device)
    m = kernel.shape[0] // 2
    hits = F.conv2d(obstacle[:, None].float(), kernel[None, None], padding=m)
    return hits[:, 0] > 0.5


def planner_inputs(state: OccupancyMap, agent_radius: float = 0.18, min_hits: int = MIN_HITS,
                   min_floor_hits: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The planner's maps.

    Args:
      state: the accumulated map.
      agent_radius: metres, the inflation radius.
      min_hits: obstacle points a cell needs to count as an obstacle.
      min_floor_hits: floor points a cell needs to count as free floor.

    Returns:
      (obstacle, unknown, floor), bool[B, H, W] each: obstacle cells inflated by ``agent_radius``;
      cells never explored; free-floor cells that are not (uninflated) obstacles.
    """
    occupied = state.obstacle >= min_hits
    floor = (state.floor >= min_floor_hits) & ~occupied
    return inflate(occupied, agent_radius, state.cell_size), ~state.explored, floor
