"""Depth images to world points: ``p = z K^-1 [u, v, 1]^T`` moved to the world by the camera pose.

Pixel (u, v) is (column, row) with pixel centres at integer coordinates, as ``eval.world.sim.render``
draws them; depth is z-depth along the optical axis (OpenCV camera axes). Legend as in
``perception.types``; ``h', w'`` are the image rows and columns kept by ``stride``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["pixel_rays", "backproject", "backproject_pixels"]


def pixel_rays(K: torch.Tensor, h: int, w: int, stride: int = 1) -> torch.Tensor:
    """Rays at unit z-depth in camera coordinates, ``K^-1 [u, v, 1]^T`` for every kept pixel.

    ``K`` is a pinhole matrix (upper triangular, last row (0, 0, 1)), inverted in closed form so
    that a padding frame's zero K gives non-finite rays rather than an error.

    Args:
      K: f32[..., 3, 3], intrinsics.
      h, w: the full image size.
      stride: keep every ``stride``-th row and column, from the first.

    Returns:
      f32[..., h', w', 3].
    """
    u = torch.arange(0, w, stride, dtype=K.dtype, device=K.device)
    v = torch.arange(0, h, stride, dtype=K.dtype, device=K.device)
    at = lambda r, c: K[..., r, c, None, None]  # noqa: E731
    y = (v[:, None] - at(1, 2)) / at(1, 1)
    x = (u[None, :] - at(0, 2) - at(0, 1) * y) / at(0, 0)
    y = y.expand_as(x)
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def _depth_valid(z: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Which depths are usable: finite, positive and within [min_depth, max_depth] (NaN fails
    every comparison, so two suffice when the range is positive and finite)."""
    low = (z >= min_depth) if min_depth > 0 else (z > 0) & (z >= min_depth)
    high = (z <= max_depth) if math.isfinite(max_depth) else torch.isfinite(z) & (z <= max_depth)
    return low & high


def _ray_terms(K: torch.Tensor, rot: torch.Tensor, u: torch.Tensor, v: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """The world-frame direction ``R K^-1 [u, v, 1]^T`` split into a column part and a row part.

    ``K^-1 [u, v, 1]^T = (u / fx + a(v), y(v), 1)`` with ``y = (v - cy) / fy`` and
    ``a = -(cx + skew y) / fx``, so the rotated ray is ``R[:, 0] u / fx`` (the column's term) plus
    ``R[:, 0] a + R[:, 1] y + R[:, 2]`` (the row's term): one add per pixel instead of a 3 x 3
    product.

    Args:
      K: f32[..., 3, 3]; rot: f32[..., 3, 3], world-from-camera rotations.
      u: f32[..., U] or f32[U], columns; v: f32[..., V] or f32[V], rows.

    Returns:
      (column term f32[..., U, 3], row term f32[..., V, 3]).
    """
    at = lambda r, c: K[..., r, c, None]  # noqa: E731
    y = (v - at(1, 2)) / at(1, 1)
    a = -(at(0, 2) + at(0, 1) * y) / at(0, 0)
    x = u / at(0, 0)
    col = lambda i: rot[..., None, :, i]  # noqa: E731  [..., 1, 3]
    return x[..., None] * col(0), a[..., None] * col(0) + y[..., None] * col(1) + col(2)


def backproject(depth: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor, *,
                min_depth: float = 0.1, max_depth: float = 10.0, stride: int = 1,
                planar: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of every (kept) pixel.

    Args:
      depth: f32[B, T, h, w], z-depth; NaN, not positive, or outside [min_depth, max_depth] is
        invalid.
      K: f32[B, T, 3, 3], intrinsics.
      cam_to_world: f32[B, T, 4, 4], world-from-camera poses.
      min_depth, max_depth: the valid depth range, in the depth's units.
      stride: keep every ``stride``-th row and column (masks of the same pixels:
        ``mask[..., ::stride, ::stride]``).
      planar: store the points as three coordinate planes (``points.movedim(-1, 0)`` is then
        contiguous; the shape and values are the same): what ``perception.occupancy`` reads
        fastest. By default the points are contiguous, (x, y, z) per pixel.

    Returns:
      (points f32[B, T, h', w', 3], valid bool[B, T, h', w']); invalid points are set to 0 so that
      they cannot spread NaN into sums that mask them out.
    """
    h, w = depth.shape[-2:]
    z = depth[..., ::stride, ::stride]
    valid = _depth_valid(z, min_depth, max_depth)
    z = torch.where(valid, z, torch.zeros((), dtype=z.dtype, device=z.device))
    u = torch.arange(0, w, stride, dtype=K.dtype, device=K.device)
    v = torch.arange(0, h, stride, dtype=K.dtype, device=K.device)
    col, row = _ray_terms(K, cam_to_world[..., :3, :3], u, v)  # [B, T, w', 3], [B, T, h', 3]
    col, row = col.movedim(-1, 0).contiguous(), row.movedim(-1, 0).contiguous()  # [3, B, T, .]
    centre = cam_to_world[..., :3, 3].movedim(-1, 0)[..., None, None]  # [3, B, T, 1, 1]
    world = row[..., :, None] + col[..., None, :]  # [3, B, T, h', w'], the rays' directions
    world = world.mul_(z).add_(centre).masked_fill_(~valid, 0.0)
    if planar:
        return world.movedim(0, -1), valid
    return world.movedim(0, -1).contiguous(), valid


def backproject_pixels(depth: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor,
                       frame: torch.Tensor, pixel: torch.Tensor, *, min_depth: float = 0.1,
                       max_depth: float = 10.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``backproject``'s points of chosen pixels only (the same values, to the last bit).

    Args:
      depth: f32[B, T, h, w]; K: f32[B, T, 3, 3]; cam_to_world: f32[B, T, 4, 4] (as
        ``backproject``).
      frame: i64[...], flat frame index ``b T + t`` of each chosen pixel (broadcast against
        ``pixel``: pixels of one frame can share one entry).
      pixel: i64[...], flat pixel index ``row w + column`` in its frame.
      min_depth, max_depth: the valid depth range.

    Returns:
      (points f32[..., 3], valid bool[...]), invalid points 0.
    """
    w = depth.shape[-1]
    z = depth.reshape(-1)[frame * (depth.shape[-2] * w) + pixel]
    valid = _depth_valid(z, min_depth, max_depth)
    K = K.reshape(-1, 3, 3)[frame]
    pose = cam_to_world.reshape(-1, 4, 4)[frame]
    u, v = (pixel % w).to(K.dtype)[..., None], (pixel // w).to(K.dtype)[..., None]
    col, row = _ray_terms(K, pose[..., :3, :3], u, v)
    z = torch.where(valid, z, torch.zeros((), dtype=z.dtype, device=z.device))
    world = (row[..., 0, :] + col[..., 0, :]).mul_(z[..., None]).add_(pose[..., :3, 3])
    return world.masked_fill_(~valid[..., None], 0.0), valid
