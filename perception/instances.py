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

from .backproject import _depth_valid, backproject_pixels
from .obb import fit_upright_obb, masked_quantile, pack_boxes
from .types import FLOOR_GROUP, Detections

__all__ = ["DetectionBoxes", "gather_instance_points", "remove_outliers", "detection_boxes",
           "detection_boxes_from_depth"]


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


def _pixel_groups(segment: torch.Tensor, group: torch.Tensor, usable, max_points: int,
                  min_count: int = 1, floor: torch.Tensor | None = None):
    """Each detection's evenly spread pixels (``gather_instance_points``' choice), found by one
    sort of the labelled pixels rather than of every pixel.

    The labelled pixels (in raster order) are keyed by frame and detection; floor-group pixels and
    those ``usable`` rejects get a key past the last, and a stable sort groups the rest by
    detection, each in raster order.

    Args:
      segment: i64[B, T, h, w], detection id per pixel (0 none).
      group: i64[B, T, D + 1], each detection's group.
      usable: a function of (flat pixel index ``f h w + p`` i64[M], frame ``f`` i32[M])
        returning bool[M], which labelled pixels have a point.
      max_points: P.
      min_count: detections with fewer usable pixels are left out.
      floor: bool[B, T, h, w], the floor group's pixels (``Detections.floor``), or None: what
        it holds is skipped before anything else is read (the group is still checked).

    Returns:
      (detection i64[E], the flat ``f (D + 1) + d`` of the detections kept; frame i64[E, P] and
      pixel i64[E, P], each chosen pixel's frame and flat pixel index (padding repeats a chosen
      pixel); mask bool[E, P]; counts i64[B T (D + 1)], usable pixels per detection).
    """
    b, t, h, w = segment.shape
    slots = group.shape[-1]
    area, keys = h * w, b * t * slots
    labelled = segment.bool()  # ids are 1..D, 0 none
    if floor is not None:
        labelled &= ~floor
    index = torch.nonzero(labelled.reshape(-1)).squeeze(1)  # raster order
    # int32 arithmetic where the sizes allow: half the bytes, and integer division is cheaper
    narrow = torch.int32 if max(segment.numel(), keys + 1) < 2 ** 31 else torch.int64
    frame = torch.div(index.to(narrow), area, rounding_mode="floor")
    key = frame * slots + segment.reshape(-1).index_select(0, index).to(narrow)
    keep = (group.reshape(-1).index_select(0, key) != FLOOR_GROUP) & usable(index, frame)
    key = torch.where(keep, key, keys)
    counts = torch.bincount(key, minlength=keys + 1)[:keys]
    detection = torch.nonzero(counts >= max(min_count, 1)).squeeze(1)
    k = torch.arange(max_points, device=segment.device)
    if detection.numel() == 0:
        empty = torch.zeros((0, max_points), dtype=torch.long, device=segment.device)
        return detection, empty, empty, empty.bool(), counts
    # a radix sort on the narrowest key type: the keys are small
    sort_type = next(d for d, bits in ((torch.int16, 15), (torch.int32, 31), (torch.int64, 63))
                     if keys < 2 ** bits)
    order = torch.sort(key.to(sort_type), stable=True).indices
    start = (counts.cumsum(0) - counts)[detection, None]
    n = counts[detection, None]
    offset = torch.where(n > max_points, k * n // max_points, k)
    chosen = order[(start + offset).clamp(max=order.numel() - 1)]
    mask = k < n
    chosen = index[torch.where(mask, chosen, chosen[:, :1])]  # padding: a pixel of the mask
    frame = torch.div(chosen, area, rounding_mode="floor")
    return detection, frame, chosen - frame * area, mask, counts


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
      1..D, ``pixels`` counting each mask's valid pixels before subsampling; points past a mask's
      count repeat its first point (zeros for an empty mask).
    """
    b, t, h, w = segment.shape
    slots = group.shape[-1]
    flat_valid = valid.reshape(-1)
    detection, frame, pixel, mask, counts = _pixel_groups(
        segment, group, lambda index, frame: flat_valid.index_select(0, index), max_points)
    out = points.new_zeros(b * t * slots, max_points, 3)
    out[detection] = points.reshape(-1, 3)[frame * (h * w) + pixel]
    full = torch.zeros(b * t * slots, max_points, dtype=torch.bool, device=mask.device)
    full[detection] = mask
    shape = (b, t, slots, max_points)
    return (out.reshape(*shape, 3)[:, :, 1:], full.reshape(shape)[:, :, 1:],
            counts.reshape(b, t, slots)[:, :, 1:])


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
    # the three coordinates' medians in one selection, their mask read once
    median = masked_quantile(points.movedim(-1, -2), mask[..., None, :], 0.5)  # [..., 3]
    dist = (points - median[..., None, :]).norm(dim=-1)
    radius = (radius_factor * masked_quantile(dist, mask, 0.5)).clamp(min=min_radius)
    return mask & (dist <= radius[..., None])


_FIT_CHUNK = 256  # detections fitted together: their [256, 32, P] support scores stay in cache


def _boxes(pts: torch.Tensor, mask: torch.Tensor, detection: torch.Tensor, counts: torch.Tensor,
           detections: Detections, min_points: int, radius_factor: float, min_radius: float,
           z_quantile: float) -> DetectionBoxes:
    """The fitted boxes of the kept detections (``pts`` f32[E, P, 3], ``mask`` bool[E, P], their
    flat slots ``detection`` i64[E]) scattered into ``DetectionBoxes``."""
    shape = detections.group.shape  # [B, T, D + 1]
    slots = counts.numel()
    fits = []
    for part in range(0, len(pts), _FIT_CHUNK):  # each fit on its own: chunks stay in cache
        p, m = pts[part:part + _FIT_CHUNK], mask[part:part + _FIT_CHUNK]
        m = remove_outliers(p, m, radius_factor, min_radius)
        fits.append((m, *fit_upright_obb(p, m, z_quantile)))
    mask, center, size, yaw = (torch.cat(x) for x in zip(*fits)) if fits else (
        mask, *fit_upright_obb(pts, mask, z_quantile))
    ok = mask.sum(-1) >= min_points
    detection = detection[ok]
    full = lambda x, *rest: pts.new_zeros(slots, *rest).index_put_(  # noqa: E731
        (detection,), x[ok]).reshape(*shape, *rest)
    valid = torch.zeros(slots, dtype=torch.bool, device=pts.device)
    valid[detection] = True
    valid = valid.reshape(shape)
    valid[..., 0] = False  # slot 0 is no detection
    return DetectionBoxes(
        center=full(center, 3), size=full(size, 3), yaw=full(yaw),
        category=detections.category, group=detections.group, score=detections.score,
        pixels=torch.where(valid, counts.reshape(shape), 0), valid=valid,
    )


def detection_boxes(points: torch.Tensor, valid: torch.Tensor, detections: Detections, *,
                    max_points: int = 256, min_points: int = 20, radius_factor: float = 3.0,
                    min_radius: float = 0.1, z_quantile: float = 0.01) -> DetectionBoxes:
    """One upright box per target- or object-group detection of every frame.

    Only detections with at least ``min_points`` valid pixels are fitted (the others cannot keep
    that many points), each on its own ``max_points``.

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
    h, w = valid.shape[-2:]
    flat_valid = valid.reshape(-1)
    detection, frame, pixel, mask, counts = _pixel_groups(
        detections.segment, detections.group, lambda index, frame: flat_valid.index_select(0, index), max_points,
        min_points, detections.floor)
    pts = points.reshape(-1, 3)[frame * (h * w) + pixel]
    return _boxes(pts, mask, detection, counts, detections, min_points, radius_factor,
                  min_radius, z_quantile)


def detection_boxes_from_depth(depth: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor,
                               detections: Detections, *, frame_valid: torch.Tensor | None = None,
                               min_depth: float = 0.1, max_depth: float = 10.0,
                               max_points: int = 256, min_points: int = 20,
                               radius_factor: float = 3.0, min_radius: float = 0.1,
                               z_quantile: float = 0.01) -> DetectionBoxes:
    """``detection_boxes`` of ``backproject(depth, K, cam_to_world)``'s points (valid in frames
    ``frame_valid``), the same boxes, without back-projecting every pixel: only the labelled
    pixels' depths are checked and only the chosen pixels are back-projected.

    Args:
      depth: f32[B, T, h, w], metric z-depth; K: f32[B, T, 3, 3]; cam_to_world: f32[B, T, 4, 4].
      detections: as ``detection_boxes``.
      frame_valid: bool[B, T], frames present (default all).
      min_depth, max_depth: ``backproject``'s valid depth range.
      max_points, min_points, radius_factor, min_radius, z_quantile: as ``detection_boxes``.
    """
    flat_depth = depth.reshape(-1)
    frames_ok = None if frame_valid is None or frame_valid.all() else frame_valid.reshape(-1)

    def usable(index, frame):
        ok = _depth_valid(flat_depth.index_select(0, index), min_depth, max_depth)
        return ok if frames_ok is None else ok & frames_ok.index_select(0, frame)

    detection, frame, pixel, mask, counts = _pixel_groups(
        detections.segment, detections.group, usable, max_points, min_points, detections.floor)
    # a detection's pixels share its frame: one camera per detection, broadcast over its pixels
    pts, _ = backproject_pixels(depth, K, cam_to_world, frame[:, :1], pixel, min_depth=min_depth,
                                max_depth=max_depth)
    return _boxes(pts, mask, detection, counts, detections, min_points, radius_factor,
                  min_radius, z_quantile)
