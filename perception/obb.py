"""Upright oriented bounding boxes (OBB): fitting to point clusters and exact 3-D IoU (torch).

An upright box turns about the world z axis only. It is packed as ``f32[..., 7]``:
``(cx, cy, cz, sx, sy, sz, yaw)``, with the centre in metres, ``sx`` the side along the yaw
direction ``(cos yaw, sin yaw)``, ``sy`` the side across it, ``sz`` the height, and yaw in radians
counter-clockwise from world +x. A box is unchanged by a quarter turn that swaps ``sx`` and ``sy``;
the canonical form (:func:`canonical_yaw`) keeps yaw in ``[-pi/4, pi/4)``, so ``sx`` is the side
nearest world x.

Legend: ``...`` any leading batch shape, ``P`` points per cluster, ``K`` support directions,
``N, M`` boxes.
"""

from __future__ import annotations

import math

import torch

__all__ = ["pack_boxes", "canonical_yaw", "masked_quantile", "fit_upright_obb", "box_corners",
           "footprint_intersection", "iou_3d", "pairwise_iou_3d"]

_SUPPORT_DIRECTIONS = 32  # directions whose extreme points make the footprint's hull polygon


def pack_boxes(center: torch.Tensor, size: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """f32[..., 7] from ``center`` f32[..., 3], ``size`` f32[..., 3] and ``yaw`` f32[...]."""
    return torch.cat([center, size, yaw[..., None]], dim=-1)


def canonical_yaw(yaw: torch.Tensor, size: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The same boxes with yaw turned by quarter turns into ``[-pi/4, pi/4)``.

    Args:
      yaw: f32[...], any angle.
      size: f32[..., 3], sides along and across the yaw, and the height.

    Returns:
      (yaw f32[...] in ``[-pi/4, pi/4)``, size f32[..., 3] with ``sx, sy`` swapped after an odd
      number of quarter turns).
    """
    turns = torch.floor((yaw + math.pi / 4) / (math.pi / 2))
    odd = (turns.remainder(2) == 1)[..., None]
    swapped = size[..., [1, 0, 2]]
    return yaw - turns * (math.pi / 2), torch.where(odd, swapped, size)


def masked_quantile(values: torch.Tensor, mask: torch.Tensor, q: float) -> torch.Tensor:
    """The nearest-rank ``q`` quantile of the masked entries along the last axis.

    Args:
      values: f32[..., P].
      mask: bool[..., P], which entries count.
      q: in ``[0, 1]``.

    Returns:
      f32[...]; 0 where no entry is masked in.
    """
    ordered = torch.sort(torch.where(mask, values, torch.inf), dim=-1).values
    count = mask.sum(-1)
    rank = torch.round(q * (count - 1).clamp(min=0).to(values.dtype)).long()
    picked = ordered.gather(-1, rank[..., None]).squeeze(-1)
    return torch.where(count > 0, picked, torch.zeros_like(picked))


def _rotate_into(xy: torch.Tensor, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Coordinates of ``xy`` f32[..., P, 2] along ``(cos a, sin a)`` and across it, for ``angle``
    f32[...] broadcast over P: (u, v) f32[..., P] each."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    x, y = xy[..., 0], xy[..., 1]
    return x * c + y * s, y * c - x * s


def _masked_range(values: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(min, max) f32[...] of the masked entries of ``values`` f32[..., P]."""
    lo = torch.where(mask, values, torch.inf).amin(-1)
    hi = torch.where(mask, values, -torch.inf).amax(-1)
    return lo, hi


def _min_area_angle(xy: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The footprint angle in ``[0, pi/2)`` of the minimum-area rectangle around masked points.

    The extreme points along ``_SUPPORT_DIRECTIONS`` directions, in the order of their directions,
    are vertices of the convex hull in order around it, so they form a convex polygon inside the
    hull (the whole hull wherever every hull vertex is extreme in one of those directions, as each
    corner of a box-like footprint is). A minimum-area rectangle has a side along an edge of the
    polygon (Freeman and Shapira, 1975), so the edges' angles modulo pi/2 are all the candidates;
    each is scored by the polygon's rectangle area.

    Args:
      xy: f32[..., P, 2].
      mask: bool[..., P].

    Returns:
      f32[...].
    """
    phi = torch.arange(_SUPPORT_DIRECTIONS, dtype=xy.dtype) * (2 * math.pi / _SUPPORT_DIRECTIONS)
    directions = torch.stack([torch.cos(phi), torch.sin(phi)], dim=-1)  # [K, 2]
    excluded = torch.where(mask, 0.0, -1e30)[..., None, :]  # added: cheaper than a select
    reach = torch.einsum("kc,...pc->...kp", directions, xy) + excluded  # [..., K, P]
    extreme = reach.argmax(-1)  # [..., K]
    support = xy.gather(-2, extreme[..., None].expand(*extreme.shape, 2))  # [..., K, 2]
    edge = support.roll(-1, dims=-2) - support
    candidates = torch.atan2(edge[..., 1], edge[..., 0]).remainder(math.pi / 2)  # [..., K]
    u, v = _rotate_into(support[..., None, :, :], candidates)  # [..., K cand, K pts]
    area = (u.amax(-1) - u.amin(-1)) * (v.amax(-1) - v.amin(-1))
    return candidates.gather(-1, area.argmin(-1, keepdim=True)).squeeze(-1)


def fit_upright_obb(points: torch.Tensor, mask: torch.Tensor, z_quantile: float = 0.01
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fit an upright box to each masked point cluster.

    The footprint is the minimum-area rectangle of the points' (x, y) (see ``_min_area_angle``),
    exact on the footprint's extreme points; the height spans the ``z_quantile`` and
    ``1 - z_quantile`` quantiles of z, so a few stray points above or below do not stretch it.

    Args:
      points: f32[..., P, 3], world points.
      mask: bool[..., P], the cluster's points.
      z_quantile: trimmed fraction at each end of the z range.

    Returns:
      (center f32[..., 3], size f32[..., 3], yaw f32[...]) in canonical form; zeros for an empty
      cluster.
    """
    xy = points[..., :2]
    angle = _min_area_angle(xy, mask)
    u, v = _rotate_into(xy, angle)
    u_lo, u_hi = _masked_range(u, mask)
    v_lo, v_hi = _masked_range(v, mask)
    z_lo = masked_quantile(points[..., 2], mask, z_quantile)
    z_hi = masked_quantile(points[..., 2], mask, 1.0 - z_quantile)
    cu, cv = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    c, s = torch.cos(angle), torch.sin(angle)
    center = torch.stack([cu * c - cv * s, cu * s + cv * c, 0.5 * (z_lo + z_hi)], dim=-1)
    size = torch.stack([u_hi - u_lo, v_hi - v_lo, z_hi - z_lo], dim=-1)
    yaw, size = canonical_yaw(angle, size)
    empty = ~mask.any(-1)
    zero = torch.zeros((), dtype=points.dtype)
    return (torch.where(empty[..., None], zero, center), torch.where(empty[..., None], zero, size),
            torch.where(empty, zero, yaw))


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """f32[..., 4, 2]: the footprint corners of ``boxes`` f32[..., 7], counter-clockwise."""
    signs = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=boxes.dtype)
    local = signs * (0.5 * boxes[..., None, 3:5])  # [..., 4, 2]
    c, s = torch.cos(boxes[..., 6])[..., None], torch.sin(boxes[..., 6])[..., None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[..., None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[..., None, 1]
    return torch.stack([x, y], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """z of the 2-D cross product of ``a`` and ``b`` f32[..., 2]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: torch.Tensor, boxes: torch.Tensor, tol: float) -> torch.Tensor:
    """bool[..., K]: which of ``points`` f32[..., K, 2] lie in the footprint of ``boxes``
    f32[..., 7], boundary included (within ``tol`` metres)."""
    u, v = _rotate_into(points - boxes[..., None, :2], boxes[..., 6])
    return ((u.abs() <= 0.5 * boxes[..., None, 3] + tol)
            & (v.abs() <= 0.5 * boxes[..., None, 4] + tol))


def footprint_intersection(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Exact area of the intersection of two boxes' footprints (rotated rectangles).

    The intersection of two convex polygons is the convex polygon whose vertices are the corners
    of each inside the other and the crossings of their edges; those 24 candidates (4 + 4 + 16,
    the absent ones masked) are ordered by angle about their mean and summed by the shoelace
    formula. Computed in float64: near-parallel edges make the crossings ill-conditioned.

    Args:
      box_a, box_b: f32[..., 7], broadcast against each other.

    Returns:
      f32[...], square metres.
    """
    a, b = torch.broadcast_tensors(box_a.double(), box_b.double())
    tol = 1e-9 * (1.0 + a[..., 3:5].abs().amax(-1) + b[..., 3:5].abs().amax(-1))[..., None]
    ca, cb = box_corners(a), box_corners(b)  # [..., 4, 2]
    p, r = ca[..., :, None, :], (ca.roll(-1, dims=-2) - ca)[..., :, None, :]  # edges of a
    q, s = cb[..., None, :, :], (cb.roll(-1, dims=-2) - cb)[..., None, :, :]  # edges of b
    denom = _cross(r, s)  # [..., 4, 4]
    parallel = denom.abs() <= 1e-12 * (1.0 + r.square().sum(-1) * s.square().sum(-1))
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t, w = _cross(q - p, s) / safe, _cross(q - p, r) / safe
    crossing = ~parallel & (t >= -1e-12) & (t <= 1 + 1e-12) & (w >= -1e-12) & (w <= 1 + 1e-12)
    meet = p + t[..., None] * r  # [..., 4, 4, 2]
    cand = torch.cat([ca, cb, meet.flatten(-3, -2)], dim=-2)  # [..., 24, 2]
    keep = torch.cat([_inside(ca, b, tol), _inside(cb, a, tol), crossing.flatten(-2)], dim=-1)
    count = keep.sum(-1, keepdim=True)
    mean = (cand * keep[..., None]).sum(-2) / count.clamp(min=1)
    angle = torch.atan2(cand[..., 1] - mean[..., None, 1], cand[..., 0] - mean[..., None, 0])
    order = torch.where(keep, angle, torch.inf).argsort(-1)
    ring = cand.gather(-2, order[..., None].expand_as(cand))
    # absent candidates sort last; repeating the first vertex there adds only zero-area edges
    filled = torch.arange(cand.shape[-2]) < count
    ring = torch.where(filled[..., None], ring, ring[..., :1, :])
    area = 0.5 * _cross(ring, ring.roll(-1, dims=-2)).sum(-1)
    return torch.where(count[..., 0] >= 3, area, torch.zeros_like(area)).to(box_a.dtype)


def iou_3d(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Exact intersection over union of upright boxes: footprint intersection times height overlap,
    over the union volume.

    Args:
      box_a, box_b: f32[..., 7], broadcast against each other.

    Returns:
      f32[...] in ``[0, 1]``; 0 where both boxes have no volume.
    """
    area = footprint_intersection(box_a, box_b)
    top = torch.minimum(box_a[..., 2] + 0.5 * box_a[..., 5], box_b[..., 2] + 0.5 * box_b[..., 5])
    bottom = torch.maximum(box_a[..., 2] - 0.5 * box_a[..., 5],
                           box_b[..., 2] - 0.5 * box_b[..., 5])
    inter = area * (top - bottom).clamp(min=0)
    union = box_a[..., 3:6].prod(-1) + box_b[..., 3:6].prod(-1) - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def pairwise_iou_3d(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """f32[..., N, M]: IoU of every box of ``boxes_a`` f32[..., N, 7] with every box of
    ``boxes_b`` f32[..., M, 7].

    Only pairs whose footprints' circumcircles and height ranges overlap are computed exactly; the
    others, most pairs in a house, are 0.
    """
    a, b = torch.broadcast_tensors(boxes_a[..., :, None, :], boxes_b[..., None, :, :])
    reach = 0.5 * (a[..., 3:5].norm(dim=-1) + b[..., 3:5].norm(dim=-1))
    near = (((a[..., :2] - b[..., :2]).norm(dim=-1) < reach)
            & ((a[..., 2] - b[..., 2]).abs() < 0.5 * (a[..., 5] + b[..., 5])))
    iou = torch.zeros(a.shape[:-1], dtype=a.dtype)
    iou[near] = iou_3d(a[near], b[near])
    return iou
