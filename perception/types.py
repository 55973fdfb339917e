"""The tensors that cross perception's module boundaries (torch; batched over episodes).

Legend: ``B`` episodes, ``T`` frames in a stage (at most ``MAX_STAGE_FRAMES``), ``h, w`` image,
``D`` detections per frame (padded), ``N`` GSSL entities (padded), ``C`` categories
(``eval.world.scenes.vocabulary.CATEGORIES``), ``H, W`` the map grid.

Frames: x, y on the floor and z up in the world; cameras use OpenCV axes (x right, y down,
z forward), and a pose is world-from-camera, as ``eval.world.sim.render`` writes them.
"""

from __future__ import annotations

import dataclasses

import torch

__all__ = ["MAX_STAGE_FRAMES", "TARGET", "OBJECT", "FLOOR_GROUP", "GeometryPrediction",
           "Detections", "StageFrames"]

MAX_STAGE_FRAMES = 30  # the paper: more than ~50 frames per stage risks running out of memory

# Mask groups (the paper's three): the main target and its sub-targets, general objects, floor.
TARGET, OBJECT, FLOOR_GROUP = 0, 1, 2


@dataclasses.dataclass
class GeometryPrediction:
    """What a geometry model (VGGT, Depth Anything 3, or the simulated one) returns for a stage.

    Its depth and cameras are in the model's own frame, which differs from the world by an unknown
    similarity per stage (scale ``s``, rotation, translation); ``perception.alignment`` recovers it.

    Attributes:
      depth: f32[B, T, h, w], pseudo-depth in model units; 0 or NaN where invalid.
      K: f32[B, T, 3, 3], intrinsics (pixels).
      cam_to_model: f32[B, T, 4, 4], each frame's camera in the model frame.
    """

    depth: torch.Tensor
    K: torch.Tensor
    cam_to_model: torch.Tensor


@dataclasses.dataclass
class Detections:
    """Instance masks for a stage, as an open-vocabulary detector + segmenter returns them.

    Attributes:
      segment: i64[B, T, h, w], per pixel the detection index 1..D in its frame, 0 for none.
      category: i64[B, T, D + 1], category id of each detection (index 0 unused, 0 = void).
      group: i64[B, T, D + 1], TARGET, OBJECT or FLOOR_GROUP per detection.
      score: f32[B, T, D + 1], detector confidence in [0, 1].
      floor: bool[B, T, h, w], the floor mask (union of the floor group's masks).
    """

    segment: torch.Tensor
    category: torch.Tensor
    group: torch.Tensor
    score: torch.Tensor
    floor: torch.Tensor


@dataclasses.dataclass
class StageFrames:
    """One stage of frames per episode, with what the robot knows of its own motion.

    Attributes:
      rgb: u8[B, T, h, w, 3], the images (what real models consume).
      cam_to_world: f32[B, T, 4, 4], the camera poses from odometry (world frame); the agent's
        own pose is known to a real robot, its map is not.
      valid: bool[B, T], which frames are present (stages may be shorter than T).
      camera_height: f32[B], the camera's known height above the floor, metres.
    """

    rgb: torch.Tensor
    cam_to_world: torch.Tensor
    valid: torch.Tensor
    camera_height: torch.Tensor
