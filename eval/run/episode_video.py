"""An episode as a video: per step, what the agent saw, what it believed and where it meant to go.

Each frame (``compose``) sets side by side, ``PANEL`` pixels high: the first-person RGB frame
with the GSSL's boxes (the agent's belief, not the scene's truth: yellow, the goal's categories
red) and the short-term goal projected onto the floor; the agent's own map (unknown grey,
obstacles black, seen free space white) with its path, pose and g_mid; the fused value map of
the current stage (the square root of its share of the maximum) with g_mid; and a caption line
below. The frame where a new stage was planned
has a coloured border, so stage changes show. ``write_video`` encodes the frames with opencv
(MPEG-4), or writes a GIF (Pillow) or a PNG strip where no encoder opens.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from eval.world.drawing import map_pixel


__all__ = ["PANEL", "compose", "write_video", "ACTION_NAMES"]

PANEL = 240  # pixels, every panel's height
ACTION_NAMES = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
_CAPTION = 22
_BOX, _GOAL_BOX, _SHORT, _GMID, _PATH, _STAGE = ((255, 210, 0), (230, 40, 40), (0, 200, 255),
                                                  (255, 0, 255), (220, 30, 30), (255, 140, 0))


def _project(points: np.ndarray, K: np.ndarray, camera_pose: np.ndarray):
    """Pixels f32[n, 2] of world ``points`` f32[n, 3] and whether each is in front of the
    camera (OpenCV axes; ``camera_pose`` world-from-camera)."""
    R, t = camera_pose[:3, :3], camera_pose[:3, 3]
    cam = (points - t) @ R  # R^T (p - t), row-wise
    z = cam[:, 2]
    uv = (cam @ K.T)[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None]
    return uv, z > 0.05


def _box_corners(center, size, yaw) -> np.ndarray:
    """f32[8, 3]: an oriented box's corners (``size``: along yaw, across, height; ``center``
    mid-height)."""
    c, s = math.cos(yaw), math.sin(yaw)
    corners = []
    for dz in (-0.5, 0.5):
        for da, dc in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)):
            a, b = da * size[0], dc * size[1]
            corners.append((center[0] + a * c - b * s, center[1] + a * s + b * c,
                            center[2] + dz * size[2]))
    return np.asarray(corners, np.float32)


_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5),
          (2, 6), (3, 7)]


def _first_person(view: dict, goal_labels) -> np.ndarray:
    """The RGB frame with the GSSL's boxes and the short-term goal, ``PANEL`` high."""
    rgb = np.ascontiguousarray(view["rgb"])
    scale = PANEL / rgb.shape[0]
    img = cv2.resize(rgb, (round(rgb.shape[1] * scale), PANEL), interpolation=cv2.INTER_NEAREST)
    K = view["K"].astype(np.float64).copy()
    K[:2] *= scale
    pose = view["camera_pose"].astype(np.float64)
    e = view["entities"]
    for center, size, yaw, label in zip(e["center"], e["size"], e["yaw"], e["label"]):
        uv, front = _project(_box_corners(center, size, float(yaw)), K, pose)
        colour = _GOAL_BOX if int(label) in goal_labels else _BOX
        for i, j in _EDGES:
            if front[i] and front[j]:
                cv2.line(img, tuple(np.round(uv[i]).astype(int)), tuple(np.round(uv[j]).astype(int)),
                         colour, 1, cv2.LINE_AA)
    if view["short_term_goal"] is not None:
        uv, front = _project(np.array([[*view["short_term_goal"], 0.0]], np.float32), K, pose)
        if front[0]:
            cv2.circle(img, tuple(np.round(uv[0]).astype(int)), 5, _SHORT, 2, cv2.LINE_AA)
    return img


def _map_panel(view: dict, path: np.ndarray, value: bool) -> np.ndarray:
    """The agent's map (``value`` False) or the stage's fused value map, ``PANEL`` high, with
    the path, the pose and g_mid."""
    obstacle, unknown = view["obstacle"], view["unknown"]
    H, W = obstacle.shape
    if value:
        v = view["value"]
        if v is None:
            base = np.zeros((H, W, 3), np.uint8)
        else:
            # the square root of each cell's share of the maximum: the product of three layers
            # is small but at its peaks, and the root shows where it is not
            top = float(np.max(v)) or 1.0
            share = np.sqrt(np.clip(np.asarray(v, np.float32) / top, 0.0, 1.0))
            grey = (255.0 * share).astype(np.uint8)
            base = cv2.applyColorMap(grey, cv2.COLORMAP_VIRIDIS)[..., ::-1]
    else:
        base = np.full((H, W, 3), 255, np.uint8)
        base[unknown] = (150, 150, 150)
        base[obstacle] = (0, 0, 0)
    scale = PANEL / H
    width = max(1, round(W * scale))
    img = np.ascontiguousarray(cv2.resize(base[::-1], (width, PANEL),
                                          interpolation=cv2.INTER_NEAREST))
    corner, cell = view["corner"], view["cell"]
    px = lambda xy: map_pixel(xy, corner, cell, H, scale)  # noqa: E731
    if not value and len(path) > 1:
        cv2.polylines(img, [np.array([px(p) for p in path], np.int32)], False, _PATH, 1,
                      cv2.LINE_AA)
    x, y, yaw = view["pose"]
    tip = (x + 0.6 * math.cos(yaw), y + 0.6 * math.sin(yaw))
    cv2.arrowedLine(img, px((x, y)), px(tip), (0, 120, 255), 2, cv2.LINE_AA, tipLength=0.4)
    cv2.drawMarker(img, px(view["goal"]), _GMID, cv2.MARKER_STAR, 12, 2, cv2.LINE_AA)
    return img


def _caption(view: dict, category: str, width: int) -> np.ndarray:
    strip = np.full((_CAPTION, width, 3), 30, np.uint8)
    parts = [f"step {view['step']}", ACTION_NAMES[view["action"]], view["phase"],
             f"{view['mode']} ({category})" if view["mode"] == "find" else
             f"explore {view['direction']}".rstrip(), f"stage {view['stage']}",
             f"collisions {view['collisions']}"]
    scores = view["entities"]["score"]
    if np.isfinite(scores).any():
        parts.append(f"best score {float(np.nanmax(scores)):.2f}")
    if view["verdict"]:
        parts.append(f"judge: {view['verdict']}")
    if view["collided"]:
        parts.append("COLLIDED")
    cv2.putText(strip, " | ".join(parts), (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def compose(view: dict, path: np.ndarray, category: str, goal_labels, new_stage: bool
            ) -> np.ndarray:
    """One video frame, RGB u8: the panels of ``view`` (``BatchAgent._step_view``) side by
    side over a caption; ``path`` f32[T, 2] the world positions so far; ``goal_labels`` the
    goal's category ids; ``new_stage`` draws the stage border."""
    panels = [_first_person(view, goal_labels), _map_panel(view, path, value=False),
              _map_panel(view, path, value=True)]
    row = np.concatenate([np.pad(p, ((0, 0), (0, 4), (0, 0))) for p in panels], axis=1)
    frame = np.concatenate([row, _caption(view, category, row.shape[1])], axis=0)
    if new_stage:
        cv2.rectangle(frame, (0, 0), (frame.shape[1] - 1, frame.shape[0] - 1), _STAGE, 4)
    return frame


def write_video(frames: list[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Encode RGB ``frames`` (one size) at ``path``: an MPEG-4 ``.mp4`` with opencv; where no
    encoder opens, a GIF beside it (Pillow), else a PNG strip of every tenth frame. Returns the
    file written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError(f"{path}: no frame to write")
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if writer.isOpened():
        for f in frames:
            writer.write(np.ascontiguousarray(f[..., ::-1]))
        writer.release()
        return path
    try:
        from PIL import Image
    except ImportError:
        strip = path.with_suffix(".png")
        cv2.imwrite(str(strip), np.concatenate(frames[::10], axis=0)[..., ::-1])
        return strip
    gif = path.with_suffix(".gif")
    images = [Image.fromarray(f) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return gif
