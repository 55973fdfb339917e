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

import numpy as np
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

    Found by selection rather than sorting: the masked-out entries are set to -inf (as many as
    put the wanted rank at one position ``K`` shared by every row) or +inf, so one ``kthvalue``
    (or, for a rank near either end, a ``topk``) picks the same entry a sort would (a sort is the
    fallback where no shared ``K`` exists).

    Args:
      values: f32[..., P].
      mask: bool[..., P], which entries count; it may broadcast against ``values`` (one mask for
        several rows of values is read once).
      q: in ``[0, 1]``.

    Returns:
      f32[...]; 0 where no entry is masked in.
    """
    P = values.shape[-1]
    count = mask.sum(-1)
    rank = torch.round(q * (count - 1).clamp(min=0).to(values.dtype)).long()
    shared = round(q * (P - 1))  # K: the rank of the pick among all P entries
    below = shared - rank  # masked-out entries to put before the masked-in ones
    if P > 0 and bool(((below >= 0) & (below <= P - count)).all()):
        low = (~mask).cumsum(-1) <= below[..., None]
        inf = torch.full((), torch.inf, dtype=values.dtype, device=values.device)
        filled = torch.where(mask, values, torch.where(low, -inf, inf))
        if shared < P // 16:  # an extreme rank: a partial sort of the few smallest is cheaper
            picked = filled.topk(shared + 1, dim=-1, largest=False).values[..., -1]
        elif P - 1 - shared < P // 16:  # ... or of the few largest
            picked = filled.topk(P - shared, dim=-1, largest=True).values[..., -1]
        else:
            picked = filled.kthvalue(shared + 1, dim=-1).values
    else:
        ordered = torch.sort(torch.where(mask, values, torch.inf), dim=-1).values
        picked = ordered.gather(-1, rank.expand(ordered.shape[:-1])[..., None]).squeeze(-1)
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
    lead, P = xy.shape[:-2], xy.shape[-2]
    flat = xy.reshape(-1, P, 2)
    reach = torch.baddbmm(excluded.reshape(-1, 1, P).to(xy.dtype),
                          directions.expand(flat.shape[0], -1, -1),
                          flat.transpose(1, 2).contiguous())
    extreme = reach.max(-1).indices.reshape(*lead, _SUPPORT_DIRECTIONS)  # [..., K]: first maxima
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


_CORNER_SIGNS = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]],
                             dtype=torch.float64)


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """f32[..., 4, 2]: the footprint corners of ``boxes`` f32[..., 7], counter-clockwise."""
    signs = _CORNER_SIGNS.to(device=boxes.device, dtype=boxes.dtype)
    local = signs * (0.5 * boxes[..., None, 3:5])  # [..., 4, 2]
    c, s = torch.cos(boxes[..., 6])[..., None], torch.sin(boxes[..., 6])[..., None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[..., None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[..., None, 1]
    return torch.stack([x, y], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """z of the 2-D cross product of ``a`` and ``b`` f32[..., 2]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


# What the footprint intersection reads of each box, computed once per box (not per pair), packed
# in one float64 row: the box, its corners, its edges, their squared lengths, its larger side,
# and the cosine and sine of its yaw.
_BOX, _CORNERS, _EDGES, _LENGTHS, _SIDE, _COS, _SIN, _PARTS = 0, 7, 15, 23, 27, 28, 29, 30


def _footprint_parts(boxes: torch.Tensor) -> torch.Tensor:
    """f64[..., 30]: the per-box terms of ``footprint_intersection`` for ``boxes`` f[..., 7]."""
    b = boxes.double()
    corners = box_corners(b)  # [..., 4, 2]
    edges = corners.roll(-1, dims=-2) - corners
    return torch.cat([b, corners.flatten(-2), edges.flatten(-2), edges.square().sum(-1),
                      b[..., 3:5].abs().amax(-1, keepdim=True), torch.cos(b[..., 6:7]),
                      torch.sin(b[..., 6:7])], dim=-1)


def _intersection_of_parts(ab: torch.Tensor) -> torch.Tensor:
    """f64[...]: the footprint intersection area of the box pairs ``ab`` f64[2, ..., 30] (index 0
    the first box of each pair, 1 the second; ``_footprint_parts`` rows): see
    ``footprint_intersection``. Both boxes' steps run together, on the leading axis."""
    corners = ab[..., _CORNERS:_EDGES].unflatten(-1, (4, 2))
    edges = ab[..., _EDGES:_LENGTHS].unflatten(-1, (4, 2))
    length = ab[..., _LENGTHS:_SIDE]
    side = ab[..., _SIDE]
    tol = 1e-9 * (1.0 + side[0] + side[1])[..., None]
    ca, cb = corners[0], corners[1]
    p, r = ca[..., :, None, :], edges[0][..., :, None, :]  # edges of a
    q, s = cb[..., None, :, :], edges[1][..., None, :, :]  # edges of b
    denom = _cross(r, s)  # [..., 4, 4]
    parallel = denom.abs() <= 1e-12 * (1.0 + length[0][..., :, None] * length[1][..., None, :])
    safe = torch.where(parallel, 1.0, denom)
    tw = _cross(q - p, torch.stack(torch.broadcast_tensors(s, r))) / safe  # [2, ..., 4, 4]
    crossing = ~parallel & ((tw >= -1e-12) & (tw <= 1 + 1e-12)).all(0)
    meet = p + tw[0][..., None] * r  # [..., 4, 4, 2]
    cand = torch.cat([ca, cb, meet.flatten(-3, -2)], dim=-2)  # [..., 24, 2]
    # a's corners in b and b's in a, boundary included (within ``tol`` metres), each point in the
    # other box's frame (its centre, cosine and sine read from its parts)
    other = ab.flip(0)
    offset = corners - other[..., None, :2]
    c, s_ = other[..., _COS, None], other[..., _SIN, None]
    u = offset[..., 0] * c + offset[..., 1] * s_
    v = offset[..., 1] * c - offset[..., 0] * s_
    inside = ((u.abs() <= 0.5 * other[..., None, 3] + tol)
              & (v.abs() <= 0.5 * other[..., None, 4] + tol))  # [2, ..., 4]
    keep = torch.cat([inside[0], inside[1], crossing.flatten(-2)], dim=-1)
    count = keep.sum(-1, keepdim=True)
    mean = (cand * keep[..., None]).sum(-2) / count.clamp(min=1)
    angle = torch.atan2(cand[..., 1] - mean[..., None, 1], cand[..., 0] - mean[..., None, 0])
    order = torch.where(keep, angle, torch.inf).argsort(-1)
    ring = cand.gather(-2, order[..., None].expand_as(cand))
    # absent candidates sort last; repeating the first vertex there adds only zero-area edges
    filled = torch.arange(cand.shape[-2], device=cand.device) < count
    ring = torch.where(filled[..., None], ring, ring[..., :1, :])
    area = 0.5 * _cross(ring, ring.roll(-1, dims=-2)).sum(-1)
    return torch.where(count[..., 0] >= 3, area, 0.0)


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
    ab = torch.stack(torch.broadcast_tensors(_footprint_parts(box_a), _footprint_parts(box_b)))
    return _intersection_of_parts(ab).to(box_a.dtype)


def _iou_of_parts(ab: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``iou_3d`` of the box pairs ``ab`` f64[2, ..., 30] (``_intersection_of_parts``), the
    height and volume terms in ``dtype``, the boxes' own."""
    area = _intersection_of_parts(ab).to(dtype)
    box = ab[..., :7].to(dtype)  # exact: the parts hold the boxes widened to float64
    half = 0.5 * box[..., 5]
    top, bottom = box[..., 2] + half, box[..., 2] - half
    inter = area * (torch.minimum(top[0], top[1]) - torch.maximum(bottom[0], bottom[1])).clamp(
        min=0)
    volume = box[..., 3:6].prod(-1)
    union = volume[0] + volume[1] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), 0.0)


def iou_3d(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Exact intersection over union of upright boxes: footprint intersection times height overlap,
    over the union volume.

    Args:
      box_a, box_b: f32[..., 7], broadcast against each other.

    Returns:
      f32[...] in ``[0, 1]``; 0 where both boxes have no volume.
    """
    ab = torch.stack(torch.broadcast_tensors(_footprint_parts(box_a), _footprint_parts(box_b)))
    return _iou_of_parts(ab, torch.promote_types(box_a.dtype, box_b.dtype))


# ---- numpy twins, for the few pairs per frame of a sequential loop (``perception.gssl``) ----
#
# The same steps, in the same order and precision, as ``_footprint_parts``,
# ``_intersection_of_parts`` and ``_iou_of_parts``: on a handful of boxes a torch call costs
# several microseconds of dispatch, a numpy call about one, and those loops are made of such
# calls. Only the transcendental functions and the order of some sums may differ in the last bit
# between the two libraries.

_CORNER_SIGNS_NP = _CORNER_SIGNS.numpy()
_RING = np.arange(24)  # the intersection's 24 candidate vertices, and each one's successor
_RING_NEXT = np.roll(_RING, -1)


def _footprint_parts_np(boxes: np.ndarray) -> np.ndarray:
    """``_footprint_parts`` of ``boxes`` f[K, 7] (numpy): f64[K, 30]."""
    b = boxes.astype(np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    local = _CORNER_SIGNS_NP * (0.5 * b[:, None, 3:5])  # [K, 4, 2]
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None] + b[:, None, 0]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None] + b[:, None, 1]
    corners = np.stack([x, y], axis=-1)
    edges = np.roll(corners, -1, axis=-2) - corners
    K = len(b)
    return np.concatenate([b, corners.reshape(K, 8), edges.reshape(K, 8), (edges ** 2).sum(-1),
                           np.abs(b[:, 3:5]).max(-1, keepdims=True), c[:, None], s[:, None]], -1)


def _cross_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _iou_of_parts_np(pa: np.ndarray, pb: np.ndarray, dtype) -> np.ndarray:
    """``_iou_of_parts`` of the pairs (``pa[k]``, ``pb[k]``), f64[K, 30] each (numpy): f[K] in
    ``dtype``, the boxes' own."""
    ab = np.stack([pa, pb])  # [2, K, 30]
    K = ab.shape[1]
    corners = ab[..., _CORNERS:_EDGES].reshape(2, K, 4, 2)
    edges = ab[..., _EDGES:_LENGTHS].reshape(2, K, 4, 2)
    length = ab[..., _LENGTHS:_SIDE]
    side = ab[..., _SIDE]
    tol = 1e-9 * (1.0 + side[0] + side[1])[:, None]
    ca, cb = corners[0], corners[1]
    p, r = ca[:, :, None, :], edges[0][:, :, None, :]
    q, s = cb[:, None, :, :], edges[1][:, None, :, :]
    denom = _cross_np(r, s)  # [K, 4, 4]
    parallel = np.abs(denom) <= 1e-12 * (1.0 + length[0][:, :, None] * length[1][:, None, :])
    safe = np.where(parallel, 1.0, denom)
    qp = q - p
    t, w = _cross_np(qp, s) / safe, _cross_np(qp, r) / safe
    crossing = (~parallel & (t >= -1e-12) & (t <= 1 + 1e-12) & (w >= -1e-12)
                & (w <= 1 + 1e-12))
    meet = p + t[..., None] * r  # [K, 4, 4, 2]
    cand = np.concatenate([ca, cb, meet.reshape(K, 16, 2)], axis=-2)  # [K, 24, 2]
    other = ab[::-1]
    offset = corners - other[:, :, None, :2]
    c, s_ = other[:, :, _COS, None], other[:, :, _SIN, None]
    u = offset[..., 0] * c + offset[..., 1] * s_
    v = offset[..., 1] * c - offset[..., 0] * s_
    inside = ((np.abs(u) <= 0.5 * other[:, :, None, 3] + tol)
              & (np.abs(v) <= 0.5 * other[:, :, None, 4] + tol))  # [2, K, 4]
    keep = np.concatenate([inside[0], inside[1], crossing.reshape(K, 16)], axis=-1)
    count = keep.sum(-1, keepdims=True)
    mean = (cand * keep[..., None]).sum(-2) / np.maximum(count, 1)
    angle = np.arctan2(cand[..., 1] - mean[:, None, 1], cand[..., 0] - mean[:, None, 0])
    order = np.argsort(np.where(keep, angle, np.inf), axis=-1)
    ring = cand[np.arange(K)[:, None], order]
    ring = np.where((_RING < count)[..., None], ring, ring[:, :1, :])
    area = 0.5 * _cross_np(ring, ring[:, _RING_NEXT]).sum(-1)
    area = np.where(count[:, 0] >= 3, area, 0.0).astype(dtype)
    box = ab[..., :7].astype(dtype)
    half = 0.5 * box[..., 5]
    top, bottom = box[..., 2] + half, box[..., 2] - half
    inter = area * np.maximum(np.minimum(top[0], top[1]) - np.maximum(bottom[0], bottom[1]), 0)
    volume = box[..., 3:6].prod(-1)
    union = volume[0] + volume[1] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0).astype(dtype)


def pairwise_iou_3d(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *,
                    mask: torch.Tensor | None = None) -> torch.Tensor:
    """f32[..., N, M]: IoU of every box of ``boxes_a`` f32[..., N, 7] with every box of
    ``boxes_b`` f32[..., M, 7].

    Only pairs whose footprints' circumcircles and height ranges overlap are computed exactly; the
    others, most pairs in a house, are 0. ``mask`` bool[..., N, M], when given, limits the exact
    computation further to the pairs it holds (the others are 0).
    """
    a, b = boxes_a[..., :, None, :], boxes_b[..., None, :, :]
    reach = 0.5 * (a[..., 3:5].norm(dim=-1) + b[..., 3:5].norm(dim=-1))
    near = (((a[..., :2] - b[..., :2]).norm(dim=-1) < reach)
            & ((a[..., 2] - b[..., 2]).abs() < 0.5 * (a[..., 5] + b[..., 5])))
    if mask is not None:
        near &= mask
    shape = near.shape[:-2]
    iou = torch.zeros(near.shape, dtype=boxes_a.dtype, device=near.device)
    pairs = torch.nonzero(near)
    if len(pairs):
        # the per-box terms once per box, then gathered for each pair
        index = pairs.unbind(-1)
        parts_a = _footprint_parts(boxes_a).expand(*shape, boxes_a.shape[-2], _PARTS)
        parts_b = _footprint_parts(boxes_b).expand(*shape, boxes_b.shape[-2], _PARTS)
        ab = torch.stack([parts_a[index[:-1]], parts_b[index[:-2] + index[-1:]]])
        iou[index] = _iou_of_parts(ab, boxes_a.dtype)
    return iou
