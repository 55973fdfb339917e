"""One perception stage end to end: geometry and masks in, the episode's map and GSSL updated.

``stage_update`` runs the paper's Physical Perception step for ``B`` episodes at once: align the
geometry model's stage to the odometry (Umeyama, or the camera height on a rotation-only stage),
back-project the metric depth, add the points to the BEV occupancy, fit a box to every target and
object detection, and associate them into the GSSL. What comes in is what a robot has: images,
its own odometry, the camera height, and the backends' predictions; never the scene.

Legend as ``perception.types``: ``B`` episodes, ``T`` frames, ``h, w`` image, ``H, W`` map,
``N`` entities, ``C`` categories.
"""

from __future__ import annotations

import dataclasses

import torch

from . import free_space as free_space_lib
from . import gssl as gssl_lib
from . import occupancy
from .alignment import Alignment, align_stage, to_world
from .instances import detection_boxes_from_depth
from .types import Detections, GeometryPrediction, StageFrames

__all__ = ["OCCUPANCY_STRIDE", "PerceptionState", "init", "stage_update", "select_rows",
           "write_rows", "reset_rows"]

# Pixel subsampling of the map's points. At 5 cm cells a 160 x 120 frame puts many points in each
# nearby cell, so every other row and column (a quarter of the points, and of the map's cost)
# keeps the near map; the far floor, which pixel rows meet sparsely even at full resolution,
# loses cells: on the rendered test houses one scan-and-walk stage explored 20-35 % fewer cells
# than at stride 1, with the same agreement with the navigable map over them (oracle
# perception). ``stage_update(..., occupancy_stride=1)`` bins every pixel.
OCCUPANCY_STRIDE = 2


@dataclasses.dataclass
class PerceptionState:
    """What perception has built for each episode so far.

    Attributes:
      occupancy: the BEV evidence (``perception.occupancy.OccupancyMap``, [B, H, W]).
      gssl: the Global Spatial Semantic List ([B, N]).
      frames_seen: i64[B], frames processed per episode (the next frame's id).
    """

    occupancy: occupancy.OccupancyMap
    gssl: gssl_lib.GSSL
    frames_seen: torch.Tensor


def init(batch: int, grid_shape: tuple[int, int], origin, cell_size: float,
         capacity: int = 64) -> PerceptionState:
    """Nothing seen yet: ``origin`` f32[B, 2] is each episode's map corner (x0, y0)."""
    return PerceptionState(
        occupancy=occupancy.empty(batch, grid_shape, origin, cell_size),
        gssl=gssl_lib.empty(batch, capacity),
        frames_seen=torch.zeros(batch, dtype=torch.long),
    )


def stage_update(state: PerceptionState, frames: StageFrames, pred: GeometryPrediction,
                 detections: Detections, kinds: torch.Tensor, *, min_baseline: float = 0.3,
                 iou_threshold: float = 0.15, occupancy_stride: int = OCCUPANCY_STRIDE,
                 map_range: float = 10.0, free_space: bool = True
                 ) -> tuple[PerceptionState, Alignment]:
    """Fold one stage of frames into each episode's map and GSSL.

    The map takes every ``occupancy_stride``-th pixel row and column (``OCCUPANCY_STRIDE``),
    binned straight from the depth (``perception.occupancy.update_from_depth``); the boxes read
    the full-resolution depth, at the pixels their fits use only
    (``perception.instances.detection_boxes_from_depth``). Neither forms every pixel's point.

    Args:
      state: the episodes' perception so far.
      frames: the stage's odometry and validity ([B, T]).
      pred: the geometry model's depth, intrinsics and cameras in its own frame.
      detections: the segmentation backend's masks for the same frames.
      kinds: i64[B, C], each category's kind (main target, sub-target, node) per episode
        (``perception.gssl.goal_kinds``).
      min_baseline: metres of odometry baseline below which the scale comes from the camera height.
      iou_threshold: the GSSL's association threshold.
      occupancy_stride: pixel subsampling of the points binned into the map (1: every pixel).
      map_range: metres of metric depth beyond which pixels stay out of the map (a geometry
        model's error grows with distance); the boxes use every depth.
      free_space: also count, per cell, the rays that cross it at the band's heights
        (``perception.free_space``), which ``occupancy.occupied_cells`` weighs against its
        obstacle points.

    Returns:
      (the new state, the stage's alignment: scale, rotation, translation and method per episode).
    """
    alignment = align_stage(pred, frames, min_baseline=min_baseline, floor_mask=detections.floor)
    depth, cam_to_world = to_world(pred, alignment)
    occ = occupancy.update_from_depth(state.occupancy, depth, pred.K, cam_to_world,
                                      frame_valid=frames.valid, floor_mask=detections.floor,
                                      stride=occupancy_stride, max_depth=map_range)
    if free_space:
        clear = free_space_lib.clear_counts(occ.shape, occ.origin, occ.cell_size, depth, pred.K,
                                            cam_to_world, frame_valid=frames.valid,
                                            band=occupancy.OBSTACLE_BAND, stride=occupancy_stride,
                                            max_depth=map_range)
        occ = dataclasses.replace(occ, clear=occ.clear + clear)
    boxes = detection_boxes_from_depth(depth, pred.K, cam_to_world, detections,
                                       frame_valid=frames.valid)
    frame_ids = state.frames_seen[:, None] + torch.arange(frames.valid.shape[1])
    gssl = gssl_lib.update(state.gssl, boxes, frame_ids, kinds, frame_valid=frames.valid,
                           iou_threshold=iou_threshold)
    seen = state.frames_seen + frames.valid.sum(1)
    return PerceptionState(occ, gssl, seen), alignment


def _map_rows(state, fn):
    """``state`` (a dataclass tree of [B, ...] tensors) with ``fn`` applied to every tensor."""
    changes = {}
    for field in dataclasses.fields(state):
        value = getattr(state, field.name)
        if isinstance(value, torch.Tensor):
            changes[field.name] = fn(value)
        elif dataclasses.is_dataclass(value):
            changes[field.name] = _map_rows(value, fn)
    return dataclasses.replace(state, **changes)


def select_rows(state, rows: torch.Tensor):
    """The episodes ``rows`` i64[E] of ``state``, as a new E-episode state (copies); ``state`` a
    ``PerceptionState`` or one of its parts (its ``OccupancyMap``, its ``GSSL``)."""
    return _map_rows(state, lambda t: t[rows])


def _tensors(state) -> list[torch.Tensor]:
    """Every tensor of ``state`` (a dataclass tree), in field order."""
    out = []
    for field in dataclasses.fields(state):
        value = getattr(state, field.name)
        if isinstance(value, torch.Tensor):
            out.append(value)
        elif dataclasses.is_dataclass(value):
            out.extend(_tensors(value))
    return out


def write_rows(state: PerceptionState, rows: torch.Tensor, part: PerceptionState) -> None:
    """Write the E-episode ``part`` into episodes ``rows`` i64[E] of ``state``, in place; maps of
    ``part`` smaller than ``state``'s go to their leading corner."""
    for whole, piece in zip(_tensors(state), _tensors(part), strict=True):
        # a part cut to a smaller map (``occupancy.crop``) fills the leading corner of the rows
        corner = tuple(slice(0, n) for n in piece.shape[1:])
        whole[(rows, *corner)] = piece.to(whole.dtype)


def reset_rows(state: PerceptionState, rows: torch.Tensor, origin) -> None:
    """Forget what episodes ``rows`` i64[E] have seen (new episodes take their slots), in place;
    ``origin`` f32[E, 2] is their maps' corners."""
    fresh = init(len(rows), state.occupancy.shape, origin, state.occupancy.cell_size,
                 capacity=state.gssl.valid.shape[1])
    write_rows(state, rows, fresh)
