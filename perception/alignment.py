"""The per-stage similarity from the geometry model's frame to the world: ``x_w = s R x_m + t``.

A geometry model (VGGT, Depth Anything 3) returns depth and cameras up to an unknown similarity.
The paper recovers it with Umeyama's method between the predicted and the odometry trajectories,
minimising ``sum_i ||p_loc,i - (s R p_vggt,i + t)||^2``. Two ways, chosen per episode by the
baseline (the largest distance between two of the stage's odometry camera centres):

- ``"umeyama"`` (baseline >= ``min_baseline``): Umeyama between camera centres. Centres alone fix
  the rotation only when they span a plane; a robot's walk is often a straight line, which leaves
  the rotation about that line free (and near-straight walks make it ill-conditioned). So every
  frame also contributes the points ``axis_length`` metres along each of its camera's axes (right,
  down, forward): points whose positions in both frames are known once the scale is, which makes
  the problem well posed for any walk with two or more distinct centres (the optical axis alone
  would not do: walking straight ahead, it lies on the walk's line). The scale these points need
  in model units comes first from the ratio of the centres' spreads (rotation-free, exact without
  noise).
- ``"camera_height"`` (rotation-only sequences, such as the initial 360 degree scan, where all
  centres coincide and Umeyama is degenerate; what the paper's public release does): the rotation
  is the mean of the per-frame rotations that take the predicted camera orientations to the
  odometry ones; the scale is the known camera height over the camera's height above the floor
  plane fitted (robustly) to the predicted floor points, of the floor mask or, without one, the
  lowest points; the translation matches the mean camera centre.

Legend as in ``perception.types``; ``N`` point pairs, ``P`` points per episode.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from .backproject import backproject
from .types import GeometryPrediction, StageFrames

__all__ = ["Alignment", "umeyama", "mean_rotation", "fit_plane", "align_stage", "to_world"]


@dataclasses.dataclass
class Alignment:
    """The similarity ``x_w = scale R x_m + t`` found for each episode's stage.

    Attributes:
      scale: f32[B], metres per model unit (NaN where it could not be found).
      R: f32[B, 3, 3], world-from-model rotation.
      t: f32[B, 3], metres.
      method: per episode, ``"umeyama"`` or ``"camera_height"``.
      baseline: f32[B], the odometry camera centres' largest pairwise distance, metres.
    """

    scale: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    method: tuple[str, ...]
    baseline: torch.Tensor


def _rotation_of(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotation nearest ``M`` f[B, 3, 3] (maximising trace(R^T M)), and that trace f[B].

    Forcing det R = +1 flips the least singular direction when the SVD's orthogonal factor would
    be a reflection (Umeyama's correction)."""
    U, D, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    S = torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1)
    return U @ (S[..., None] * Vh), (D * S).sum(-1)


def _normalised(weights: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """f[B, N] weights summing to 1 over N, from bool or float ``weights`` (None: all equal)."""
    w = torch.ones(like.shape[:2], dtype=like.dtype, device=like.device) if weights is None \
        else weights.to(like.dtype)
    return w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(like.dtype).tiny)


def umeyama(src: torch.Tensor, dst: torch.Tensor,
            weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity taking ``src`` onto ``dst`` (Umeyama 1991), batched.

    Minimises ``sum_n w_n ||dst_n - (s R src_n + t)||^2`` with R a rotation (never a reflection).
    Needs three non-collinear weighted points for a unique R; works in the inputs' dtype.

    Args:
      src, dst: f[B, N, 3].
      weights: bool or f[B, N] (a mask or weights), or None for all points.

    Returns:
      (s f[B], R f[B, 3, 3], t f[B, 3]).
    """
    w = _normalised(weights, src)
    mu_src = (w[..., None] * src).sum(1)
    mu_dst = (w[..., None] * dst).sum(1)
    xs, xd = src - mu_src[:, None], dst - mu_dst[:, None]
    cov = torch.einsum("bn,bni,bnj->bij", w, xd, xs)
    var = (w * (xs ** 2).sum(-1)).sum(-1)
    R, trace = _rotation_of(cov)
    s = trace / var.clamp_min(torch.finfo(src.dtype).tiny)
    t = mu_dst - s[:, None] * torch.einsum("bij,bj->bi", R, mu_src)
    return s, R, t


def mean_rotation(R: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """The chordal mean of rotations ``R`` f[B, T, 3, 3] over T: the rotation nearest their
    (weighted) sum. ``weights`` bool or f[B, T]; returns f[B, 3, 3]."""
    w = _normalised(weights, R)
    return _rotation_of((w[..., None, None] * R).sum(1))[0]


def _nan_outside(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``x`` with NaN where not ``mask``."""
    return torch.where(mask, x, torch.full_like(x, math.nan))


def _masked_median(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """f[B]: the median of ``x`` f[B, P] over ``mask`` bool[B, P] (NaN where empty)."""
    return torch.nanmedian(_nan_outside(x, mask), dim=-1).values


def _height_above(points: torch.Tensor, n: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """f[B, P]: signed distances of ``points`` f[B, P, 3] above the planes ``n . x = offset``."""
    return torch.einsum("bpi,bi->bp", points, n) - offset[:, None]


def fit_plane(points: torch.Tensor, mask: torch.Tensor, up: torch.Tensor, *,
              iterations: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """A robust plane ``n . x = offset`` through ``points`` f[B, P, 3] where ``mask`` bool[B, P].

    Starts from the plane of normal ``up`` f[B, 3] through the points' median height along it,
    then re-fits by weighted PCA ``iterations`` times with Tukey's biweight on the residuals
    (scale: 1.4826 MAD, at least 1e-3 of the points' median spread, so that exact data do not
    make the weights degenerate). Points off the plane (furniture bases, mask spill) get weight 0.

    Returns:
      (n f[B, 3], unit, on ``up``'s side; offset f[B]); NaN where ``mask`` is empty.
    """
    # only the masked points count: moved to the front (in order), the rest cut off
    kept = int(mask.sum(-1).max()) if mask.numel() else 0
    if kept < mask.shape[-1]:
        order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)[:, :max(kept, 1)]
        points = points.gather(1, order[..., None].expand(-1, -1, points.shape[-1]))
        mask = mask.gather(1, order)
    n = up / up.norm(dim=-1, keepdim=True)
    offset = _masked_median(torch.einsum("bpi,bi->bp", points, n), mask)
    centre = (_normalised(mask, points)[..., None] * points).sum(1, keepdim=True)
    spread = _masked_median((points - centre).norm(dim=-1), mask)
    for _ in range(iterations):
        r = _height_above(points, n, offset)
        mad = _masked_median((r - _masked_median(r, mask)[:, None]).abs(), mask)
        sigma = torch.maximum(1.4826 * mad, 1e-3 * spread)
        u = r / (4.685 * sigma[:, None])
        w = torch.where(mask & (u.abs() < 1), (1 - u ** 2) ** 2, torch.zeros_like(u))
        w = w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
        mean = (w[..., None] * points).sum(1)
        x = points - mean[:, None]
        cov = torch.einsum("bp,bpi,bpj->bij", w, x, x)
        n = torch.linalg.eigh(cov).eigenvectors[..., 0]
        n = n * torch.where((n * up).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        offset = (n * mean).sum(-1)
    return n, torch.where(mask.any(-1), offset, torch.full_like(offset, math.nan))


def _baseline(centres: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """f[B]: the largest distance between two valid centres f[B, T, 3] (0 with fewer than two)."""
    d = torch.cdist(centres, centres)
    both = valid[:, :, None] & valid[:, None, :]
    return torch.where(both, d, torch.zeros_like(d)).amax(dim=(1, 2))


def _spread(c: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """f[B]: the weighted mean squared distance of points ``c`` f[B, T, 3] from their weighted
    mean (``w`` f[B, T] sums to 1)."""
    mean = (w[..., None] * c).sum(1, keepdim=True)
    return (w * ((c - mean) ** 2).sum(-1)).sum(-1)


def _with_axes(c: torch.Tensor, rot: torch.Tensor, length) -> torch.Tensor:
    """f[B, T, 4, 3]: each centre ``c`` f[B, T, 3], then the points ``length`` (f[B] or a float)
    along each of its camera's axes, the columns of ``rot`` f[B, T, 3, 3]."""
    length = torch.as_tensor(length, dtype=c.dtype, device=c.device).reshape(-1, 1, 1, 1)
    return torch.cat([c[:, :, None], c[:, :, None] + length * rot.transpose(-1, -2)], dim=2)


def _umeyama_trajectory(c_m, rot_m, c_w, rot_w, valid, axis_length: float):
    """Umeyama between camera centres f[B, T, 3] and their camera axis points (``rot_m``,
    ``rot_w`` f[B, T, 3, 3] the cameras' orientations) over ``valid`` bool[B, T]."""
    w = _normalised(valid, c_m)
    s0 = (_spread(c_w, w) / _spread(c_m, w)).sqrt()
    # coincident centres (rotation-only episodes, discarded by the caller) get a finite stand-in
    s0 = torch.where(torch.isfinite(s0) & (s0 > 0), s0, torch.ones_like(s0))
    B, T = valid.shape
    src = _with_axes(c_m, rot_m, axis_length / s0).reshape(B, 4 * T, 3)
    dst = _with_axes(c_w, rot_w, axis_length).reshape(B, 4 * T, 3)
    return umeyama(src, dst, valid[:, :, None].expand(B, T, 4).reshape(B, 4 * T))


def _floor_points(pred: GeometryPrediction, valid_frames, floor_mask, up_m, stride: int,
                  lowest: float, min_floor_points: int):
    """Predicted points (model frame) f[B, P, 3], the floor candidates bool[B, P] (the floor
    mask's points where it has at least ``min_floor_points``, else every valid point) and the
    points of a first fit bool[B, P] (the masked points, else the ``lowest`` fraction along
    ``up_m``)."""
    pts, ok = backproject(pred.depth, pred.K, pred.cam_to_model, min_depth=0.0,
                          max_depth=math.inf, stride=stride)
    ok = ok & valid_frames[:, :, None, None]
    B = pts.shape[0]
    pts, ok = pts.reshape(B, -1, 3), ok.reshape(B, -1)

    def lowest_points():
        height = torch.einsum("bpi,bi->bp", pts, up_m)
        cut = torch.nanquantile(_nan_outside(height, ok), lowest, dim=-1)
        return ok & (height <= cut[:, None])

    if floor_mask is None:
        return pts, ok, lowest_points()
    masked = ok & floor_mask[..., ::stride, ::stride].reshape(B, -1)
    enough = masked.sum(-1, keepdim=True) >= min_floor_points
    if bool(enough.all()):  # the lowest points are not needed (their quantile is a sort)
        return pts, masked, masked
    return pts, torch.where(enough, masked, ok), torch.where(enough, masked, lowest_points())


def _camera_height_fit(pred: GeometryPrediction, frames: StageFrames, floor_mask, stride: int,
                       lowest: float, min_floor_points: int, floor_band: float):
    """(s, R, t) of the rotation-only fallback (see the module docstring).

    The floor is fitted twice: first to the masked (or lowest) points, then to the candidates
    within ``floor_band`` camera heights of that plane. Without a mask the second fit matters:
    the lowest points of noisy depth lie below the floor on average (on rendered scans with 10 %
    i.i.d. depth noise, the scale's error fell from 4-8 % to 1-2 %)."""
    valid = frames.valid
    rot_m = pred.cam_to_model[..., :3, :3]
    rot_w = frames.cam_to_world[..., :3, :3].to(rot_m.dtype)
    R = mean_rotation(rot_w @ rot_m.transpose(-1, -2), valid)
    up_m = R[:, 2, :]  # the world's z axis in model coordinates: R^T e_z
    pts, candidates, seed = _floor_points(pred, valid, floor_mask, up_m, stride, lowest,
                                          min_floor_points)
    c_m = pred.cam_to_model[..., :3, 3]
    w = _normalised(valid, c_m)
    n, offset = fit_plane(pts, seed, up_m)
    h_m = (w * _height_above(c_m, n, offset)).sum(-1)
    near = candidates & (_height_above(pts, n, offset).abs() < floor_band * h_m[:, None])
    n, offset = fit_plane(pts, near, up_m)
    h_m = (w * _height_above(c_m, n, offset)).sum(-1)
    height = frames.camera_height.to(h_m.dtype)
    s = torch.where(h_m > 0, height / h_m, torch.full_like(h_m, math.nan))
    c_w = frames.cam_to_world[..., :3, 3].to(c_m.dtype)
    t = (w[..., None] * (c_w - s[:, None, None] * torch.einsum("bij,btj->bti", R, c_m))).sum(1)
    return s, R, t


def _frames_only(pred: GeometryPrediction, frames: StageFrames):
    """``pred`` and ``frames`` with missing frames' K and poses set to the identity: padding may
    hold zeros or NaN, which no mask can keep out of an SVD."""
    keep = frames.valid[:, :, None, None]

    def eye(a):
        return torch.where(keep, a, torch.eye(a.shape[-1], dtype=a.dtype, device=a.device))

    pred = GeometryPrediction(pred.depth, eye(pred.K), eye(pred.cam_to_model))
    return pred, dataclasses.replace(frames, cam_to_world=eye(frames.cam_to_world))


def align_stage(pred: GeometryPrediction, frames: StageFrames, *, min_baseline: float = 0.3,
                floor_mask: torch.Tensor | None = None, axis_length: float = 1.0,
                stride: int = 4, lowest: float = 0.1, min_floor_points: int = 50,
                floor_band: float = 0.15) -> Alignment:
    """The similarity from each episode's model frame to the world, by the method its baseline
    allows (see the module docstring).

    Args:
      pred: the geometry model's output for the stage.
      frames: the stage's odometry (``cam_to_world``, ``valid`` and ``camera_height`` are used).
      min_baseline: metres; below it the camera-height fallback is used.
      floor_mask: bool[B, T, h, w], the floor segmentation, or None (fit the lowest points).
      axis_length: metres along each camera axis of the extra Umeyama points.
      stride: pixel subsampling of the floor fit.
      lowest: the fraction of lowest points (along the world's up) fitted without a floor mask
        (or where the mask has fewer than ``min_floor_points`` valid points).
      min_floor_points: see ``lowest``.
      floor_band: the floor's second fit takes the points within this many camera heights of the
        first plane.

    Returns:
      An ``Alignment``.
    """
    valid = frames.valid
    pred, frames = _frames_only(pred, frames)
    c_w = frames.cam_to_world[..., :3, 3].to(pred.cam_to_model.dtype)
    baseline = _baseline(c_w, valid)
    walked = baseline >= min_baseline
    s_u, R_u, t_u = _umeyama_trajectory(
        pred.cam_to_model[..., :3, 3], pred.cam_to_model[..., :3, :3],
        c_w, frames.cam_to_world[..., :3, :3].to(c_w.dtype), valid, axis_length)
    method = tuple("umeyama" if b else "camera_height" for b in walked.tolist())
    fallback = [b for b, m in enumerate(method) if m == "camera_height"]
    if not fallback:  # the floor fit is most of the cost: only the episodes that need it run it
        return Alignment(scale=s_u, R=R_u, t=t_u, method=method, baseline=baseline)
    if len(fallback) < len(method):
        index = torch.tensor(fallback, device=valid.device)
        pred = GeometryPrediction(pred.depth[index], pred.K[index], pred.cam_to_model[index])
        height = frames.camera_height
        frames = dataclasses.replace(  # the images are not read
            frames, cam_to_world=frames.cam_to_world[index], valid=frames.valid[index],
            camera_height=height[index] if height.ndim else height)
        floor_mask = None if floor_mask is None else floor_mask[index]
    else:
        index = slice(None)
    s_h, R_h, t_h = _camera_height_fit(pred, frames, floor_mask, stride, lowest, min_floor_points,
                                       floor_band)
    scale, R, t = s_u.clone(), R_u.clone(), t_u.clone()
    scale[index], R[index], t[index] = s_h.to(scale.dtype), R_h.to(R.dtype), t_h.to(t.dtype)
    return Alignment(scale=scale, R=R, t=t, method=method, baseline=baseline)


def to_world(pred: GeometryPrediction, alignment: Alignment) -> tuple[torch.Tensor, torch.Tensor]:
    """The prediction in metres in the world frame, for ``backproject`` with ``pred.K``.

    A model point ``x_m = R_c d K^-1 q + c`` maps to
    ``s R x_m + t = (R R_c)(s d K^-1 q) + (s R c + t)``: depth scales by s, and each camera is
    rotated and its centre moved by the similarity.

    Returns:
      (depth_m f32[B, T, h, w], cam_to_world f32[B, T, 4, 4]).
    """
    s, R, t = alignment.scale, alignment.R, alignment.t
    depth_m = pred.depth * s[:, None, None, None]
    rot = torch.einsum("bij,btjk->btik", R, pred.cam_to_model[..., :3, :3])
    centre = s[:, None, None] * torch.einsum("bij,btj->bti", R, pred.cam_to_model[..., :3, 3]) \
        + t[:, None]
    pose = pred.cam_to_model.clone()
    pose[..., :3, :3] = rot
    pose[..., :3, 3] = centre
    return depth_m, pose
