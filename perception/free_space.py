"""Free-space evidence from the rays that pass through a cell at the heights of the agent's body.

Counting the points that land in a cell says what is there, not what is not: depth noise and
flying pixels at a door's jambs scatter obstacle points into the doorway, and the agent's radius
inflates them until the opening is shut (a 0.9 m door leaves 0.5 m after the inflation). A ray
that passes a cell on its way to a surface beyond says the cell is empty at the heights the ray
crossed it. This module counts that evidence, per cell, in 2D:

- per frame and pixel column (a vertical fan of rays, the camera level), the column's free range
  is the horizontal distance to its nearest point inside the obstacle band (an obstacle, or an
  object top below the agent's height), less ``margin``, and at most ``max_depth``; a column with
  no such point is free to ``max_depth`` (its band-height rays all ended farther or saw nothing);
- every height of the band is crossed by one of the column's rays only from ``near`` on, where
  its lowest ray has come down to the band's bottom (closer, a low object can hide under the
  image): the column clears the cells from ``near`` to its free range, each by the number of its
  kept rows that cross the band there (at distance ``d``, band height over ``d`` times the rise
  between two rows), so that a clearing column weighs what the points of a wall seen at that
  distance would.

Depth noise only shortens a free range (the column's nearest band point is the one noise pulls
closest), so it errs towards keeping obstacles; what it misses is what falls between two kept
columns or rows (``stride``: a thin table edge far away). ``occupancy.occupied_cells`` weighs the
clear count against the obstacle points, with the floor points.
"""

from __future__ import annotations

import math

import torch

__all__ = ["CLEAR_MARGIN", "clear_counts"]

CLEAR_MARGIN = 0.15  # metres a column's clearing stops short of its nearest band point


def clear_counts(shape: tuple[int, int], origin: torch.Tensor, cell_size: float,
                 depth: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor, *,
                 frame_valid: torch.Tensor | None, band: tuple[float, float], stride: int,
                 min_depth: float = 0.1, max_depth: float, margin: float = CLEAR_MARGIN
                 ) -> torch.Tensor:
    """f32[B, H, W]: per cell, how many rays crossed it at the band's heights on their way to a
    surface beyond (the kept rows of a column that span the band where the column passes the
    cell, summed over columns and frames).

    Args:
      shape: the grid's (H, W); origin: f32[B, 2] each episode's grid corner; cell_size: metres.
      depth: f32[B, T, h, w] metric z-depth; K: f32[B, T, 3, 3]; cam_to_world: f32[B, T, 4, 4].
      frame_valid: bool[B, T] or None (all).
      band: (lo, hi) metres, the heights that block the agent.
      stride: every ``stride``-th pixel row and column.
      min_depth, max_depth: the valid depth range (``backproject``'s); depth beyond is no point.
      margin: metres short of the nearest band point at which a column's clearing stops.
    """
    from .backproject import _depth_valid, _ray_terms

    B, _, h, w = depth.shape
    c = cell_size
    u = torch.arange(0, w, stride, dtype=K.dtype, device=K.device)
    v = torch.arange(0, h, stride, dtype=K.dtype, device=K.device)
    col, row = _ray_terms(K, cam_to_world[..., :3, :3], u, v)  # [B, T, w', 3], [B, T, h', 3]
    centre = cam_to_world[..., :3, 3]  # [B, T, 3]
    z = torch.nan_to_num(depth[..., ::stride, ::stride], 0.0, 0.0, 0.0)  # [B, T, h', w']
    valid = _depth_valid(z, min_depth, max_depth)
    if frame_valid is not None:
        valid &= frame_valid[:, :, None, None]
    ray = [row[:, :, :, None, k] + col[:, :, None, :, k] for k in range(3)]  # [B, T, h', w']
    height = (ray[2] * z).add_(centre[..., 2, None, None])
    inside = valid & (height > band[0]) & (height < band[1])
    flat = torch.hypot(ray[0], ray[1])  # horizontal metres per metre of z-depth
    reach = flat.mul_(z).masked_fill_(~inside, max_depth).amin(2)  # [B, T, w']
    reach = reach.clamp_max_(max_depth).sub_(margin)
    near, spacing = _band_covered(ray, centre[..., 2], band)  # [B, T, w'] each
    if frame_valid is not None:
        near = near.masked_fill(~frame_valid[..., None], float("inf"))
    mid = h // (2 * stride)  # the middle row's rays give each column's horizontal heading
    heading = torch.stack([ray[0][:, :, mid], ray[1][:, :, mid]], -1)  # [B, T, w', 2]
    heading = heading / torch.linalg.vector_norm(heading, dim=-1, keepdim=True).clamp_min(1e-9)
    start = (centre[..., :2] - origin[:, None]) / c  # [B, T, 2], in cells from the grid corner
    # one episode at a time: its samples and its grid's bins stay in cache
    return torch.stack([_cleared(near[b], reach[b], heading[b], start[b], spacing[b], shape, c,
                                 band, max_depth) for b in range(B)])


def _cleared(near, reach, heading, start, spacing, shape, c, band, max_depth) -> torch.Tensor:
    """f32[H, W]: one episode's clearing rays; ``near``, ``reach`` and ``spacing`` [T, w'] per
    column, ``heading`` [T, w', 2] its unit direction, ``start`` [T, 2] the cameras in cells."""
    H, W = shape
    # a sample per cell's width from ``near`` to the free range (no column needs more than n)
    longest = float((reach - near).nan_to_num_(0.0, 0.0, 0.0).amax()) if reach.numel() else 0.0
    n = min(max(math.ceil(longest / c), 0), int(max_depth / c) + 1)
    d = near[..., None] + (torch.arange(n, dtype=near.dtype, device=near.device) + 0.5) * c
    keep = d < reach[..., None]  # [T, w', n]
    j = torch.addcmul(start[:, 0, None, None], heading[..., 0, None], d, value=1 / c).floor_()
    i = torch.addcmul(start[:, 1, None, None], heading[..., 1, None], d, value=1 / c).floor_()
    keep &= (j >= 0) & (j < W) & (i >= 0) & (i < H)
    cell = torch.add(j, i, alpha=W).long().masked_fill_(~keep, H * W)
    # a sample stands for the column's rays that cross the band there: as many as a point count
    rays = (band[1] - band[0]) / (d * spacing[..., None])
    counts = torch.bincount(cell.reshape(-1), rays.reshape(-1), minlength=H * W + 1)
    return counts[:-1].view(H, W)


def _band_covered(ray: list[torch.Tensor], eye: torch.Tensor, band: tuple[float, float]
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(f32[B, T, w'] the horizontal distance from which a column's rays cross every height of
    ``band``, f32[B, T, w'] the rise per horizontal metre between two of its kept rows);
    ``ray`` the x, y, z planes [B, T, h', w'] of the pixels' directions, ``eye`` f32[B, T] the
    cameras' heights. A column's rays form a plane fan, so the steepest rise and fall are at its
    first and last rows (and for a level camera its rows' rises are evenly spaced)."""
    ends = [r[:, :, [0, -1]] for r in ray]  # [B, T, 2, w']
    slope = ends[2] / torch.hypot(ends[0], ends[1]).clamp_min(1e-9)
    down, up = slope.amin(2), slope.amax(2)
    spacing = (up - down).clamp_min_(1e-9) / max(ray[0].shape[2] - 1, 1)
    eye = eye[..., None]
    inf = torch.full_like(down, float("inf"))
    # the lowest ray reaches the band's bottom; the highest its top (at once if the eye is above)
    below = torch.where(down < 0, (eye - band[0]) / (-down).clamp_min(1e-9), inf)
    above = torch.where(up > 0, (band[1] - eye) / up.clamp_min(1e-9), inf)
    above = torch.where(eye >= band[1], torch.zeros_like(above), above)
    return torch.maximum(below, above).clamp_min_(0.0), spacing
