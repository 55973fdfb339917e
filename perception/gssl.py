"""The Global Spatial Semantic List (GSSL): the episode's persistent list of 3-D entities (torch).

The paper (Sec. Physical Perception): detections are associated with entities by 3-D IoU above a
threshold when their semantics agree, then fused by a weighted average; an entity's label is the
majority vote over its detections, and it counts only after it was seen in at least three
independent frames. Here the state is padded per episode (``[B, N]`` slots, filled in order and
never freed) and every step is vectorised over the episodes; frames run one after another.

Choices the paper leaves open:

- Association needs the same group (TARGET / OBJECT, the segmentation run that found it) and the
  same kind (main target, sub-target or node, from the goal's categories), not the same category,
  so that label noise within a kind is voted away instead of splitting the entity.
- IoU above 0.15, on boxes whose sides are floored at 0.2 m for the test (the fused boxes keep
  their sides): a single view sees part of an object (a cabinet face seen head-on gives a box a
  few centimetres deep, hence the floor), so one object's boxes from different views can overlap
  well below IoU 0.5; distinct objects of one kind rarely intersect at all (chairs round a
  table), and a small one on a large one stays far below the threshold (a pillow on a bed: about
  0.01).
- Matching is greedy by IoU, highest first, one detection per entity per frame.
- A detection's fusion weight is its score times its valid pixels: near views have more pixels
  and less depth noise.
- Yaw: a box is unchanged by a quarter turn with its sides swapped, so a detection is first turned
  by quarter turns to within pi/4 of the entity's yaw (sides swapped to match), then yaw and sides
  are averaged; the result is put back into canonical form (yaw in ``[-pi/4, pi/4)``).
- Distinct frames: an association counts a new frame only when its frame id is past the entity's
  last one, so a frame re-processed in a later stage's overlap is not counted twice.

Category counts and names come from the caller (``eval.scenes.vocabulary``): importing that
package loads the planner, and with it JAX, which perception leaves to its DLPack export.

Legend: ``B`` episodes, ``N`` entity slots, ``C`` categories, ``T`` frames, ``D`` detections per
frame (slot 0 unused).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import torch

from eval.scenes.vocabulary import CATEGORIES

from .instances import DetectionBoxes
from .obb import canonical_yaw, pack_boxes, pairwise_iou_3d

__all__ = ["MAIN", "SUB", "NODE", "CLS_TYPES", "MIN_FRAMES", "GSSL", "empty", "goal_kinds",
           "greedy_match", "update", "confirmed", "mark_explored", "set_scores", "suppress",
           "to_entities"]

MAIN, SUB, NODE = 0, 1, 2  # entity kinds: the goal's main target, a sub-target, any other object
CLS_TYPES = ("main", "sub", "node")  # the kinds' names in the GSSL JSON
MIN_FRAMES = 3  # the paper: an entity counts after at least three independent frames


@dataclasses.dataclass(frozen=True)
class GSSL:
    """Entity slots per episode; slot ``n`` is entity ``n`` for the whole episode.

    Attributes:
      center: f32[B, N, 3], fused box centre, world metres.
      size: f32[B, N, 3], fused sides along and across the yaw, and height.
      yaw: f32[B, N], fused yaw, canonical (``[-pi/4, pi/4)``).
      votes: i32[B, N, C], associated detections per category.
      frames_seen: i32[B, N], distinct frames the entity was detected in.
      last_frame: i64[B, N], the latest such frame id (-1 none).
      weight: f32[B, N], total fusion weight so far.
      explored: bool[B, N], visited (set by the caller).
      score: f32[B, N], the reasoning backend's alpha; NaN while not yet scored.
      kind: i64[B, N], MAIN, SUB or NODE.
      group: i64[B, N], TARGET or OBJECT, as its detections were.
      suppressed: bool[B, N], a misdetection: kept so it is not added again, exported low.
      valid: bool[B, N], occupied slot.
      count: i64[B], slots used (the next new entity's slot).
      dropped: i64[B], new entities not added because the list was full.
    """

    center: torch.Tensor
    size: torch.Tensor
    yaw: torch.Tensor
    votes: torch.Tensor
    frames_seen: torch.Tensor
    last_frame: torch.Tensor
    weight: torch.Tensor
    explored: torch.Tensor
    score: torch.Tensor
    kind: torch.Tensor
    group: torch.Tensor
    suppressed: torch.Tensor
    valid: torch.Tensor
    count: torch.Tensor
    dropped: torch.Tensor

    @property
    def label(self) -> torch.Tensor:
        """i64[B, N]: the majority label (the lowest category id on a tie)."""
        return self.votes.argmax(-1)


def empty(batch: int, capacity: int, num_categories: int = len(CATEGORIES)) -> GSSL:
    """A GSSL of ``batch`` episodes with ``capacity`` free slots each, voting over
    ``num_categories`` categories (the vocabulary's by default)."""
    b, n = batch, capacity
    return GSSL(
        center=torch.zeros(b, n, 3), size=torch.zeros(b, n, 3), yaw=torch.zeros(b, n),
        votes=torch.zeros(b, n, num_categories, dtype=torch.int32),
        frames_seen=torch.zeros(b, n, dtype=torch.int32),
        last_frame=torch.full((b, n), -1, dtype=torch.long), weight=torch.zeros(b, n),
        explored=torch.zeros(b, n, dtype=torch.bool), score=torch.full((b, n), math.nan),
        kind=torch.full((b, n), NODE, dtype=torch.long), group=torch.zeros(b, n, dtype=torch.long),
        suppressed=torch.zeros(b, n, dtype=torch.bool), valid=torch.zeros(b, n, dtype=torch.bool),
        count=torch.zeros(b, dtype=torch.long), dropped=torch.zeros(b, dtype=torch.long),
    )


def goal_kinds(main: Sequence[Sequence[int]], sub: Sequence[Sequence[int]],
               num_categories: int = len(CATEGORIES)) -> torch.Tensor:
    """i64[B, C]: each category's kind per episode, from the goal's main target categories
    ``main[b]`` and sub-target categories ``sub[b]`` (a category in both counts as MAIN)."""
    kinds = torch.full((len(main), num_categories), NODE, dtype=torch.long)
    for b, (main_b, sub_b) in enumerate(zip(main, sub, strict=True)):
        kinds[b, list(sub_b)] = SUB
        kinds[b, list(main_b)] = MAIN
    return kinds


def greedy_match(iou: torch.Tensor, threshold: float) -> torch.Tensor:
    """One-to-one matching, highest IoU first, of pairs with IoU above ``threshold``.

    Args:
      iou: f32[B, D, N], 0 (or below the threshold) for pairs that may not match.

    Returns:
      i64[B, D], each row's matched column, -1 for none.
    """
    b, d, n = iou.shape
    free = torch.where(iou > threshold, iou, -1.0)
    match = torch.full((b, d), -1, dtype=torch.long)
    rows = torch.arange(b)
    for _ in range(min(d, n)):
        best, flat = free.reshape(b, -1).max(1)
        hit = best > threshold
        if not hit.any():
            break
        r, i, j = rows[hit], flat[hit] // n, flat[hit] % n
        match[r, i] = j
        free[r, i, :] = -1.0
        free[r, :, j] = -1.0
    return match


class _Frame(NamedTuple):
    """One frame's detections, each field [B, D + 1, ...]."""

    center: torch.Tensor  # f32[B, D + 1, 3]
    size: torch.Tensor  # f32[B, D + 1, 3]
    yaw: torch.Tensor  # f32[B, D + 1]
    category: torch.Tensor  # i64[B, D + 1]
    group: torch.Tensor  # i64[B, D + 1]
    kind: torch.Tensor  # i64[B, D + 1]
    weight: torch.Tensor  # f32[B, D + 1], fusion weight: score times valid pixels
    valid: torch.Tensor  # bool[B, D + 1]


def _frame(boxes: DetectionBoxes, t: int, kinds: torch.Tensor, frame_valid: torch.Tensor
           ) -> _Frame:
    """Frame ``t``'s detections with their kinds (``kinds`` i64[B, C]) and fusion weights."""
    category = boxes.category[:, t]
    return _Frame(
        center=boxes.center[:, t], size=boxes.size[:, t], yaw=boxes.yaw[:, t], category=category,
        group=boxes.group[:, t], kind=kinds.gather(1, category),
        weight=(boxes.score[:, t] * boxes.pixels[:, t]).clamp(min=1e-6),
        valid=boxes.valid[:, t] & frame_valid[:, t, None],
    )


def _align(yaw: torch.Tensor, size: torch.Tensor, reference: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes turned by quarter turns to within pi/4 of ``reference`` f32[K]: (yaw f32[K] in
    ``[reference - pi/4, reference + pi/4)``, size f32[K, 3], sides swapped to match)."""
    offset, size = canonical_yaw(yaw - reference, size)
    return reference + offset, size


def _fuse(g: GSSL, det: _Frame, match: torch.Tensor, frame: torch.Tensor) -> GSSL:
    """Fold each matched detection into its entity (``match`` i64[B, D], ``frame`` i64[B])."""
    bi, di = torch.nonzero(match >= 0, as_tuple=True)
    if bi.numel() == 0:
        return g
    ni = match[bi, di]
    weight = det.weight[bi, di]
    total = g.weight[bi, ni] + weight
    share = (weight / total)[:, None]
    yaw_d, size_d = _align(det.yaw[bi, di], det.size[bi, di], g.yaw[bi, ni])
    yaw = g.yaw[bi, ni] + share[:, 0] * (yaw_d - g.yaw[bi, ni])
    size = g.size[bi, ni] + share * (size_d - g.size[bi, ni])
    yaw, size = canonical_yaw(yaw, size)
    new_frame = frame[bi] > g.last_frame[bi, ni]
    fields = {name: getattr(g, name).clone() for name in
              ("center", "size", "yaw", "votes", "frames_seen", "last_frame", "weight")}
    fields["center"][bi, ni] += share * (det.center[bi, di] - g.center[bi, ni])
    fields["size"][bi, ni] = size
    fields["yaw"][bi, ni] = yaw
    fields["votes"][bi, ni, det.category[bi, di]] += 1
    fields["frames_seen"][bi, ni] += new_frame.int()
    fields["last_frame"][bi, ni] = torch.maximum(g.last_frame[bi, ni], frame[bi])
    fields["weight"][bi, ni] = total
    return dataclasses.replace(g, **fields)


def _add(g: GSSL, det: _Frame, new: torch.Tensor, frame: torch.Tensor) -> GSSL:
    """New entities in the next free slots for the ``new`` bool[B, D] detections; those past the
    capacity are counted in ``dropped``."""
    capacity = g.valid.shape[1]
    slot = g.count[:, None] + new.long().cumsum(1) - 1
    fits = new & (slot < capacity)
    bi, di = torch.nonzero(fits, as_tuple=True)
    si = slot[bi, di]
    fields = {f.name: getattr(g, f.name).clone() for f in dataclasses.fields(g)}
    fields["center"][bi, si] = det.center[bi, di]
    fields["size"][bi, si] = det.size[bi, di]
    fields["yaw"][bi, si] = det.yaw[bi, di]
    fields["votes"][bi, si, det.category[bi, di]] = 1
    fields["frames_seen"][bi, si] = 1
    fields["last_frame"][bi, si] = frame[bi]
    fields["weight"][bi, si] = det.weight[bi, di]
    fields["kind"][bi, si] = det.kind[bi, di]
    fields["group"][bi, si] = det.group[bi, di]
    fields["valid"][bi, si] = True
    fields["count"] = g.count + fits.sum(1)
    fields["dropped"] = g.dropped + (new & ~fits).sum(1)
    return GSSL(**fields)


def update(gssl: GSSL, boxes: DetectionBoxes, frame_ids: torch.Tensor, kinds: torch.Tensor, *,
           frame_valid: torch.Tensor | None = None, iou_threshold: float = 0.15,
           min_side: float = 0.2) -> GSSL:
    """Associate a stage's detections with the entities, frame by frame, and fuse or add them.

    Args:
      gssl: the list so far (B episodes).
      boxes: the stage's detection boxes (``perception.instances.detection_boxes``), [B, T, D + 1].
      frame_ids: i64[B, T], each frame's id in its episode (increasing over the episode).
      kinds: i64[B, C], each category's kind per episode (``goal_kinds``).
      frame_valid: bool[B, T], frames present (default all).
      iou_threshold: a detection joins an entity only above this 3-D IoU.
      min_side: metres; sides are floored at this for the IoU only, so that flat views match.

    Returns:
      The updated list.
    """
    if frame_valid is None:
        frame_valid = torch.ones(frame_ids.shape, dtype=torch.bool)
    for t in range(frame_ids.shape[1]):
        det = _frame(boxes, t, kinds, frame_valid)
        iou = pairwise_iou_3d(pack_boxes(det.center, det.size.clamp(min=min_side), det.yaw),
                              pack_boxes(gssl.center, gssl.size.clamp(min=min_side), gssl.yaw))
        allowed = (det.valid[:, :, None] & gssl.valid[:, None, :]
                   & (det.kind[:, :, None] == gssl.kind[:, None, :])
                   & (det.group[:, :, None] == gssl.group[:, None, :]))
        match = greedy_match(torch.where(allowed, iou, 0.0), iou_threshold)
        gssl = _fuse(gssl, det, match, frame_ids[:, t])
        gssl = _add(gssl, det, det.valid & (match < 0), frame_ids[:, t])
    return gssl


def confirmed(gssl: GSSL, min_frames: int = MIN_FRAMES) -> torch.Tensor:
    """bool[B, N]: entities seen in at least ``min_frames`` distinct frames."""
    return gssl.valid & (gssl.frames_seen >= min_frames)


def mark_explored(gssl: GSSL, mask: torch.Tensor) -> GSSL:
    """The list with the entities of ``mask`` bool[B, N] marked explored (others unchanged)."""
    return dataclasses.replace(gssl, explored=gssl.explored | (mask & gssl.valid))


def set_scores(gssl: GSSL, scores: torch.Tensor, mask: torch.Tensor) -> GSSL:
    """The list with alpha set to ``scores`` f32[B, N] where ``mask`` bool[B, N]."""
    return dataclasses.replace(gssl, score=torch.where(mask & gssl.valid, scores.float(),
                                                       gssl.score))


def suppress(gssl: GSSL, mask: torch.Tensor) -> GSSL:
    """The list with the entities of ``mask`` bool[B, N] flagged as misdetections: they keep
    absorbing their detections (so they are not added again) and export with a low score."""
    return dataclasses.replace(gssl, suppressed=gssl.suppressed | (mask & gssl.valid))


def _export_rows(gssl: GSSL, capacity: int, min_frames: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The confirmed entities' slots in slot order, padded: (slot i64[B, capacity], taken
    bool[B, capacity]); entities past ``capacity`` are left out."""
    keep = confirmed(gssl, min_frames)
    n = keep.shape[1]
    slot = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
    taken = keep.gather(1, slot)
    if capacity > n:
        slot = torch.nn.functional.pad(slot, (0, capacity - n))
        taken = torch.nn.functional.pad(taken, (0, capacity - n))
    return slot[:, :capacity], taken[:, :capacity]


def to_entities(gssl: GSSL, capacity: int, *, min_frames: int = MIN_FRAMES,
                unscored: float = 0.0, suppressed_score: float = 0.0):
    """The confirmed entities as the planner's ``mvpnav_jax.Entities``, leaves ``[B, capacity]``.

    Rows are the confirmed entities in slot order, then invalid padding; entities past
    ``capacity`` are left out. ``extent`` is the box's sides (along and across its canonical yaw,
    the first the side nearest world x), so its diagonal, all the planner reads, is the box's.
    The rows are gathered into fresh contiguous tensors, which JAX then shares through DLPack
    (no second copy).

    Args:
      gssl: the list.
      capacity: entity rows per episode.
      min_frames: distinct frames that confirm an entity.
      unscored: the score of entities the reasoning backend has not scored yet.
      suppressed_score: the score of suppressed entities.

    Returns:
      ``Entities`` with center f32[B, capacity, 2], extent f32[B, capacity, 2], score
      f32[B, capacity], explored bool[B, capacity], valid bool[B, capacity].
    """
    import jax.dlpack

    from mvpnav_jax import Entities

    slot, taken = _export_rows(gssl, capacity, min_frames)
    rows = lambda x: x[torch.arange(slot.shape[0])[:, None], slot]  # noqa: E731
    score = torch.where(gssl.score.isnan(), unscored, gssl.score)
    score = torch.where(gssl.suppressed, suppressed_score, score)
    fields = {
        "center": rows(gssl.center[..., :2]) * taken[..., None],
        "extent": rows(gssl.size[..., :2]) * taken[..., None],
        "score": rows(score) * taken,
        "explored": rows(gssl.explored) & taken,
        "valid": taken,
    }
    return Entities(**{k: jax.dlpack.from_dlpack(v.contiguous()) for k, v in fields.items()})
