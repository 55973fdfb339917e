"""Depth images to world points: ``p = z K^-1 [u, v, 1]^T`` moved to the world by the camera pose.

Pixel (u, v) is (column, row) with pixel centres at integer coordinates, as ``eval.sim.render``
draws them; depth is z-depth along the optical axis (OpenCV camera axes). Legend as in
``perception.types``; ``h', w'`` are the image rows and columns kept by ``stride``.
"""

from __future__ import annotations

import torch

__all__ = ["pixel_rays", "backproject"]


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


def backproject(depth: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor, *,
                min_depth: float = 0.1, max_depth: float = 10.0,
                stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of every (kept) pixel.

    Args:
      depth: f32[B, T, h, w], z-depth; NaN, not positive, or outside [min_depth, max_depth] is
        invalid.
      K: f32[B, T, 3, 3], intrinsics.
      cam_to_world: f32[B, T, 4, 4], world-from-camera poses.
      min_depth, max_depth: the valid depth range, in the depth's units.
      stride: keep every ``stride``-th row and column (masks of the same pixels:
        ``mask[..., ::stride, ::stride]``).

    Returns:
      (points f32[B, T, h', w', 3], valid bool[B, T, h', w']); invalid points are set to 0 so that
      they cannot spread NaN into sums that mask them out.
    """
    h, w = depth.shape[-2:]
    z = depth[..., ::stride, ::stride]
    valid = torch.isfinite(z) & (z > 0) & (z >= min_depth) & (z <= max_depth)
    z = torch.where(valid, z, torch.zeros_like(z))
    cam = pixel_rays(K, h, w, stride) * z[..., None]
    rot, trans = cam_to_world[..., :3, :3], cam_to_world[..., :3, 3]
    world = torch.einsum("btij,bthwj->bthwi", rot, cam) + trans[:, :, None, None, :]
    return torch.where(valid[..., None], world, torch.zeros_like(world)), valid
