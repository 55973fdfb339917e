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

from . import gssl as gssl_lib
from . import occupancy
from .alignment import Alignment, align_stage, to_world
from .backproject import backproject
from .instances import detection_boxes
from .types import Detections, GeometryPrediction, StageFrames

__all__ = ["PerceptionState", "init", "stage_update"]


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
                 iou_threshold: float = 0.15) -> tuple[PerceptionState, Alignment]:
    """Fold one stage of frames into each episode's map and GSSL.

    Args:
      state: the episodes' perception so far.
      frames: the stage's odometry and validity ([B, T]).
      pred: the geometry model's depth, intrinsics and cameras in its own frame.
      detections: the segmentation backend's masks for the same frames.
      kinds: i64[B, C], each category's kind (main target, sub-target, node) per episode
        (``perception.gssl.goal_kinds``).
      min_baseline: metres of odometry baseline below which the scale comes from the camera height.
      iou_threshold: the GSSL's association threshold.

    Returns:
      (the new state, the stage's alignment: scale, rotation, translation and method per episode).
    """
    alignment = align_stage(pred, frames, min_baseline=min_baseline, floor_mask=detections.floor)
    depth, cam_to_world = to_world(pred, alignment)
    points, valid = backproject(depth, pred.K, cam_to_world)
    valid = valid & frames.valid[:, :, None, None]
    eye = cam_to_world[:, :, None, None, :3, 3]
    occ = occupancy.update(state.occupancy, points, valid, detections.floor, eye=eye)
    boxes = detection_boxes(points, valid, detections)
    frame_ids = state.frames_seen[:, None] + torch.arange(frames.valid.shape[1])
    gssl = gssl_lib.update(state.gssl, boxes, frame_ids, kinds, frame_valid=frames.valid,
                           iou_threshold=iou_threshold)
    seen = state.frames_seen + frames.valid.sum(1)
    return PerceptionState(occ, gssl, seen), alignment
