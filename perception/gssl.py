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

Category counts and names come from the caller (``eval.world.scenes.vocabulary``): importing that
package loads the planner, and with it JAX, which perception leaves to its DLPack export.

Legend: ``B`` episodes, ``N`` entity slots, ``C`` categories, ``T`` frames, ``D`` detections per
frame (slot 0 unused).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import torch

from eval.world.scenes.vocabulary import CATEGORIES

from .instances import DetectionBoxes
from .obb import _footprint_parts, _footprint_parts_np, _iou_of_parts_np, canonical_yaw, pack_boxes

__all__ = ["MAIN", "SUB", "NODE", "CLS_TYPES", "MIN_FRAMES", "GSSL", "empty", "goal_kinds",
           "greedy_match", "update", "confirmed", "prune", "mark_explored", "set_scores",
           "suppress", "to_entities"]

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

    Computed by rounds: every pair that is the best of both its row and its column (ties going to
    the lower index, as a first-maximum scan over the flattened matrix takes them) is one the
    highest-first scan would take, so each round takes all of them at once, and the rounds end
    where that scan ends. A frame's detections mostly overlap one entity each: one or two rounds.

    Args:
      iou: f32[B, D, N], 0 (or below the threshold) for pairs that may not match.

    Returns:
      i64[B, D], each row's matched column, -1 for none.
    """
    b, d, n = iou.shape
    match = torch.full((b, d), -1, dtype=torch.long, device=iou.device)
    if d == 0 or n == 0:
        return match
    free = torch.where(iou > threshold, iou, -1.0)
    rows = torch.arange(d, device=iou.device)
    cols = torch.arange(n, device=iou.device)
    while True:
        best, col = free.max(2)  # each row's best column
        row = free.max(1).indices  # each column's best row (faster than argmax over dim 1)
        mutual = (best > threshold) & (row.gather(1, col) == rows)
        if not mutual.any():
            return match
        match = torch.where(mutual, col, match)
        taken = (col.gather(1, row) == cols) & mutual.gather(1, row)  # the columns matched
        free = free.masked_fill(mutual[:, :, None] | taken[:, None, :], -1.0)


def _align(yaw: torch.Tensor, size: torch.Tensor, reference: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes turned by quarter turns to within pi/4 of ``reference`` f32[...]: (yaw f32[...] in
    ``[reference - pi/4, reference + pi/4)``, size f32[..., 3], sides swapped to match)."""
    offset, size = canonical_yaw(yaw - reference, size)
    return reference + offset, size


# ---- the frame loop, in numpy: a frame's work is a few hundred operations on arrays of a few
# hundred elements, where a numpy call costs about a microsecond and a torch call several. The
# helpers are twins of ``perception.obb.canonical_yaw`` and of ``greedy_match``.


def _canonical_yaw_np(yaw: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    turns = np.floor((yaw + math.pi / 4) / (math.pi / 2))
    odd = (np.remainder(turns, 2) == 1)[..., None]
    return yaw - turns * (math.pi / 2), np.where(odd, size[..., [1, 0, 2]], size)


def _greedy_match_pairs(bi: np.ndarray, di: np.ndarray, ni: np.ndarray, iou: np.ndarray,
                        threshold: float, shape: tuple[int, int, int]) -> np.ndarray:
    """``greedy_match`` of a sparse IoU matrix (the listed pairs; every other pair 0): i64[B, D].

    A frame holds a few dozen candidate pairs, so the highest-first scan runs over them in Python:
    ordered by IoU, then (ties) by their place in the flattened matrix, as ``greedy_match``'s
    first-maximum scan takes them; episodes do not interact. A threshold below 0 would let the
    unlisted pairs match: that case takes the dense ``greedy_match``."""
    b, d, n = shape
    if threshold < 0:
        dense = np.zeros(shape, dtype=iou.dtype)
        dense[bi, di, ni] = iou
        return greedy_match(torch.from_numpy(dense), threshold).numpy()
    match = np.full((b, d), -1, dtype=np.int64)
    keep = iou > threshold
    bi, di, ni, iou = bi[keep], di[keep], ni[keep], iou[keep]
    rows, cols = set(), set()
    for k in np.lexsort((di * n + ni, -iou)).tolist():
        row, col = (bi[k], di[k]), (bi[k], ni[k])
        if row not in rows and col not in cols:
            rows.add(row)
            cols.add(col)
            match[row] = ni[k]
    return match


def update(gssl: GSSL, boxes: DetectionBoxes, frame_ids: torch.Tensor, kinds: torch.Tensor, *,
           frame_valid: torch.Tensor | None = None, iou_threshold: float = 0.15,
           min_side: float = 0.2) -> GSSL:
    """Associate a stage's detections with the entities, frame by frame, and fuse or add them.

    Frames run in order (an entity added or moved by one frame is what the next is matched
    against); within a frame every step is over all episodes and slots at once. What is per
    detection (kinds, fusion weights, the boxes the IoU reads) is computed for the whole stage
    first, frames without a valid detection are skipped, and the IoU is computed exactly only for
    the pairs that may match (same group and kind, both valid) and whose boxes are near (as
    ``perception.obb.pairwise_iou_3d``). The frame loop runs in numpy, on the CPU.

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
    device = gssl.center.device
    B, T, slots = boxes.valid.shape
    N = gssl.valid.shape[1]
    if frame_valid is None:
        frame_valid = torch.ones(frame_ids.shape, dtype=torch.bool)
    # the stage's detections, every frame at once
    det_valid = boxes.valid & frame_valid.to(boxes.valid.device)[:, :, None]
    det_kind = kinds.gather(1, boxes.category.reshape(B, -1)).reshape(B, T, slots)
    det_code = torch.where(det_valid, det_kind * 4 + boxes.group, -1)  # association key
    det_weight = (boxes.score * boxes.pixels).clamp(min=1e-6)
    # the fields an entity slot takes from its detection: centre, size, yaw, weight; and
    # category, kind, group
    det_float = torch.cat([boxes.center, boxes.size, boxes.yaw[..., None], det_weight[..., None]],
                          dim=-1)
    det_int = torch.stack([boxes.category, det_kind, boxes.group], dim=-1)
    det_box = pack_boxes(boxes.center, boxes.size.clamp(min=min_side), boxes.yaw)
    det_parts = _footprint_parts(det_box)  # [B, T, D + 1, 30], the IoU's terms per box
    det_reach = 0.5 * det_box[..., 3:5].norm(dim=-1)
    numpy = lambda x: x.detach().cpu().numpy()  # noqa: E731
    det_valid, det_code, det_float, det_int, det_box, det_parts, det_reach, frame_ids = map(
        numpy, (det_valid, det_code, det_float, det_int, det_box, det_parts, det_reach,
                frame_ids))
    active = det_valid.any(2).any(0)
    dtype = det_float.dtype

    state = numpy(torch.cat([gssl.center, gssl.size, gssl.yaw[..., None], gssl.weight[..., None]],
                            -1))
    votes, frames_seen, last_frame = (numpy(x).copy() for x in (gssl.votes, gssl.frames_seen,
                                                                 gssl.last_frame))
    kind, group, valid = numpy(gssl.kind), numpy(gssl.group), numpy(gssl.valid)
    count, dropped = numpy(gssl.count), numpy(gssl.dropped)
    code = np.where(valid, kind * 4 + group, -2)
    spare = np.full((B, 1), N)  # the slot that takes what is not kept
    columns = np.broadcast_to(np.arange(slots), (B, slots))
    rows, slot_index = np.arange(B)[:, None], np.arange(N)[None, :]
    for t in np.flatnonzero(active):
        dv = det_valid[:, t]
        frame = frame_ids[:, t, None]
        match = np.full((B, slots), -1, dtype=np.int64)
        if count.max() > 0:
            # the pairs that may match (same key), then those whose boxes are near: their
            # circumcircles and height ranges meet (``perception.obb.pairwise_iou_3d``'s test)
            bi, di, ni = np.nonzero(det_code[:, t, :, None] == code[:, None, :])
            if len(bi):
                size = np.maximum(state[bi, ni, 3:6], min_side)
                box = det_box[bi, t, di]
                gap = box[:, :3] - state[bi, ni, :3]
                near = ((np.sqrt((gap[:, :2] ** 2).sum(-1))
                         < det_reach[bi, t, di] + 0.5 * np.sqrt((size[:, :2] ** 2).sum(-1)))
                        & (np.abs(gap[:, 2]) < 0.5 * box[:, 5] + 0.5 * size[:, 2]))
                bi, di, ni, size = bi[near], di[near], ni[near], size[near]
            if len(bi):
                entity = np.concatenate([state[bi, ni, :3], size, state[bi, ni, 6:7]], -1)
                iou = _iou_of_parts_np(det_parts[bi, t, di], _footprint_parts_np(entity), dtype)
                match = _greedy_match_pairs(bi, di, ni, iou, iou_threshold, (B, slots, N))
        # new entities in the next free slots; those past the capacity are dropped
        new = dv & (match < 0)
        slot = count[:, None] + np.cumsum(new, 1) - 1
        fits = new & (slot < N)
        # each entity slot's detection (matched or new), -1 for none
        target = np.where(match >= 0, match, np.where(fits, slot, spare))
        source = np.full((B, N + 1), -1, dtype=np.int64)
        source[rows, target] = columns  # only the spare column is written twice
        source = source[:, :N]
        has = source >= 0
        fused = has & valid
        added = has & ~valid
        pick = np.maximum(source, 0)
        d_float = det_float[rows, t, pick]  # [B, N, 8]
        d_int = det_int[rows, t, pick]  # [B, N, 3]
        # fusion: the weighted mean, yaw after turning the detection onto the entity's
        total = state[..., 7] + d_float[..., 7]
        share = d_float[..., 7] / total
        offset, size_d = _canonical_yaw_np(d_float[..., 6] - state[..., 6], d_float[..., 3:6])
        yaw_d = state[..., 6] + offset
        yaw = state[..., 6] + share * (yaw_d - state[..., 6])
        size = state[..., 3:6] + share[..., None] * (size_d - state[..., 3:6])
        yaw, size = _canonical_yaw_np(yaw, size)
        center = state[..., :3] + share[..., None] * (d_float[..., :3] - state[..., :3])
        merged = np.concatenate([center, size, yaw[..., None], total[..., None]], -1)
        state = np.where(fused[..., None], merged, np.where(added[..., None], d_float, state))
        vote = (rows, slot_index, d_int[..., 0])  # each slot's vote for its detection's label
        votes[vote] = np.where(added, 1, votes[vote] + fused)
        frames_seen = np.where(added, 1, frames_seen + (fused & (frame > last_frame)))
        last_frame = np.where(fused, np.maximum(last_frame, frame),
                              np.where(added, frame, last_frame))
        kind = np.where(added, d_int[..., 1], kind)
        group = np.where(added, d_int[..., 2], group)
        code = np.where(added, kind * 4 + group, code)
        valid = valid | added
        count = count + fits.sum(1)
        dropped = dropped + (new & ~fits).sum(1)
    tensor = lambda x, like: torch.from_numpy(np.ascontiguousarray(x)).to(  # noqa: E731
        device=device, dtype=like.dtype)
    return dataclasses.replace(
        gssl, center=tensor(state[..., :3], gssl.center), size=tensor(state[..., 3:6], gssl.size),
        yaw=tensor(state[..., 6], gssl.yaw), weight=tensor(state[..., 7], gssl.weight),
        votes=tensor(votes, gssl.votes), frames_seen=tensor(frames_seen, gssl.frames_seen),
        last_frame=tensor(last_frame, gssl.last_frame), kind=tensor(kind, gssl.kind),
        group=tensor(group, gssl.group), valid=tensor(valid, gssl.valid),
        count=tensor(count, gssl.count), dropped=tensor(dropped, gssl.dropped))


def confirmed(gssl: GSSL, min_frames: int = MIN_FRAMES) -> torch.Tensor:
    """bool[B, N]: entities seen in at least ``min_frames`` distinct frames."""
    return gssl.valid & (gssl.frames_seen >= min_frames)


def prune(gssl: GSSL, frame_now: torch.Tensor, max_age: int, min_frames: int = MIN_FRAMES
          ) -> tuple[GSSL, torch.Tensor]:
    """Free the slots of candidates that were never confirmed and not seen for ``max_age`` frames
    (partial views and noise that would otherwise fill the list), keeping the order of the rest.

    Args:
      gssl: the list.
      frame_now: i64[B], each episode's next frame id.
      max_age: frames after its last detection an unconfirmed candidate is kept.
      min_frames: distinct frames that confirm an entity.

    Returns:
      (the compacted list, i64[B, N] each old slot's new slot, -1 for a freed one).
    """
    keep = gssl.valid & (confirmed(gssl, min_frames)
                         | (gssl.last_frame >= frame_now[:, None] - max_age))
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)  # kept slots first
    new_slot = torch.where(keep, keep.long().cumsum(1) - 1, -1)
    changes = {}
    for field in dataclasses.fields(gssl):
        value = getattr(gssl, field.name)
        if field.name in ("count", "dropped"):
            continue
        index = order.reshape(order.shape + (1,) * (value.dim() - 2)).expand_as(value)
        changes[field.name] = value.gather(1, index)
    kept = keep.gather(1, order)
    changes["valid"] = kept
    pruned = dataclasses.replace(gssl, **changes, count=keep.sum(1))
    empty_rows = empty(gssl.valid.shape[0], gssl.valid.shape[1], gssl.votes.shape[2])
    # freed slots back to their empty values, so a new entity starts clean there
    for name in changes:
        if name != "valid":
            fresh = getattr(empty_rows, name).to(changes[name].device)
            mask = kept.reshape(kept.shape + (1,) * (changes[name].dim() - 2))
            changes[name] = torch.where(mask, changes[name], fresh)
    return dataclasses.replace(pruned, **changes), new_slot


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
