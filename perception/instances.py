"""Per-detection 3-D boxes: each mask's world points, outliers removed, fitted with an upright OBB.

Every pixel belongs to at most one detection (``Detections.segment``), so the target group's and
the object group's point clusters are disjoint by construction and each detection gets its own box;
the GSSL keeps them apart after (it associates only within a group). Floor-group masks get no box:
they feed the free-space map, not the entity list.

Legend: ``B`` episodes, ``T`` frames, ``h, w`` image, ``D`` detections per frame (slot 0 unused),
``P`` points kept per detection.
"""

from __future__ import annotations

import dataclasses

import torch

from .obb import fit_upright_obb, masked_quantile, pack_boxes
from .types import FLOOR_GROUP, Detections

__all__ = ["DetectionBoxes", "gather_instance_points", "remove_outliers", "detection_boxes"]


@dataclasses.dataclass(frozen=True)
class DetectionBoxes:
    """One upright box per detection and frame; slot 0 (no detection) is never valid.

    Attributes:
      center: f32[B, T, D + 1, 3], world metres.
      size: f32[B, T, D + 1, 3], sides along and across the yaw, and the height.
      yaw: f32[B, T, D + 1], canonical, in ``[-pi/4, pi/4)``.
      category: i64[B, T, D + 1], the detection's category id.
      group: i64[B, T, D + 1], TARGET or OBJECT (FLOOR_GROUP slots are invalid).
      score: f32[B, T, D + 1], detector confidence.
      pixels: i64[B, T, D + 1], the mask's pixels with a valid point (the evidence behind the box).
      valid: bool[B, T, D + 1], a box was fitted (enough points left after the outlier filter).
    """

    center: torch.Tensor
    size: torch.Tensor
    yaw: torch.Tensor
    category: torch.Tensor
    group: torch.Tensor
    score: torch.Tensor
    pixels: torch.Tensor
    valid: torch.Tensor

    def packed(self) -> torch.Tensor:
        """f32[B, T, D + 1, 7]: the boxes as ``perception.obb`` packs them."""
        return pack_boxes(self.center, self.size, self.yaw)


def gather_instance_points(points: torch.Tensor, valid: torch.Tensor, segment: torch.Tensor,
                           group: torch.Tensor, max_points: int
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each detection's valid world points, at most ``max_points`` spread evenly over its mask.

    Pixels are sorted by detection id (stably, so each mask's pixels stay in raster order); a mask
    with more than ``max_points`` pixels is subsampled at even strides through that order.

    Args:
      points: f32[B, T, h, w, 3], world points per pixel.
      valid: bool[B, T, h, w], pixels with a usable point.
      segment: i64[B, T, h, w], detection id per pixel (0 none).
      group: i64[B, T, D + 1], each detection's group; FLOOR_GROUP masks are skipped.
      max_points: P.

    Returns:
      (points f32[B, T, D, P, 3], mask bool[B, T, D, P], pixels i64[B, T, D]) for detections
      1..D, ``pixels`` counting each mask's valid pixels before subsampling.
    """
    b, t, h, w = segment.shape
    slots = group.shape[-1]
    frames, area = b * t, h * w
    seg = segment.reshape(frames, area)
    pixel_group = group.reshape(frames, slots).gather(1, seg)
    seg = torch.where(valid.reshape(frames, area) & (pixel_group != FLOOR_GROUP), seg, 0)
    counts = torch.zeros(frames, slots, dtype=torch.long).scatter_add_(1, seg, torch.ones_like(seg))
    order = torch.argsort(seg, dim=1, stable=True)
    start = (counts.cumsum(1) - counts)[:, 1:, None]  # [F, D, 1]
    n = counts[:, 1:, None]
    k = torch.arange(max_points)
    offset = torch.where(n > max_points, k * n // max_points, k)  # [F, D, P]
    index = (start + offset).clamp(max=area - 1).reshape(frames, -1)
    pixel = order.gather(1, index)
    flat = points.reshape(frames, area, 3)
    gathered = flat.gather(1, pixel[..., None].expand(-1, -1, 3))
    shape = (b, t, slots - 1, max_points)
    return (gathered.reshape(*shape, 3), (k < n).reshape(shape),
            counts[:, 1:].reshape(b, t, slots - 1))


def remove_outliers(points: torch.Tensor, mask: torch.Tensor, radius_factor: float = 3.0,
                    min_radius: float = 0.1) -> torch.Tensor:
    """Drop points far from their cluster: flying pixels at depth edges and mask bleed onto the
    background lie well off the object, along the viewing rays.

    A point is kept within ``max(radius_factor * r50, min_radius)`` of the cluster's coordinate-wise
    median, ``r50`` being the median distance to it. Points spread evenly along a segment reach
    twice ``r50``, so the default factor 3 keeps elongated objects whole.

    Args:
      points: f32[..., P, 3].
      mask: bool[..., P].
      radius_factor: the kept radius in units of the median distance.
      min_radius: metres; the kept radius is never smaller (small, dense clusters).

    Returns:
      bool[..., P], the mask less the outliers.
    """
    median = torch.stack([masked_quantile(points[..., i], mask, 0.5) for i in range(3)], dim=-1)
    dist = (points - median[..., None, :]).norm(dim=-1)
    radius = (radius_factor * masked_quantile(dist, mask, 0.5)).clamp(min=min_radius)
    return mask & (dist <= radius[..., None])


def detection_boxes(points: torch.Tensor, valid: torch.Tensor, detections: Detections, *,
                    max_points: int = 256, min_points: int = 20, radius_factor: float = 3.0,
                    min_radius: float = 0.1, z_quantile: float = 0.01) -> DetectionBoxes:
    """One upright box per target- or object-group detection of every frame.

    Args:
      points: f32[B, T, h, w, 3], world points (``perception.backproject``).
      valid: bool[B, T, h, w], pixels with a usable point.
      detections: the frames' masks, categories, groups and scores (``D + 1`` slots).
      max_points: points kept per detection for the fit.
      min_points: fewer points left after the outlier filter leave the box invalid.
      radius_factor, min_radius: the outlier filter's (``remove_outliers``).
      z_quantile: trimmed fraction at each end of the height (``fit_upright_obb``).

    Returns:
      The boxes; invalid slots hold zero geometry.
    """
    pts, mask, pixels = gather_instance_points(points, valid, detections.segment, detections.group,
                                               max_points)
    mask = remove_outliers(pts, mask, radius_factor, min_radius)
    center, size, yaw = fit_upright_obb(pts, mask, z_quantile)
    ok = mask.sum(-1) >= min_points
    pad = lambda x: torch.cat([torch.zeros_like(x[:, :, :1]), x], dim=2)  # noqa: E731  slot 0
    ok = pad(ok)
    return DetectionBoxes(
        center=pad(center) * ok[..., None], size=pad(size) * ok[..., None], yaw=pad(yaw) * ok,
        category=detections.category, group=detections.group, score=detections.score,
        pixels=pad(pixels) * ok, valid=ok,
    )
