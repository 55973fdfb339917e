"""Pictures of scenes and observations (numpy + OpenCV): top-down maps and first-person views.

Images are uint8[h, w, 3] in RGB order; ``save_png`` writes one. Top-down images put +y up, so a
house looks as its floor plan does on paper.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from eval.world.scenes import Scene
from eval.world.scenes.vocabulary import CATEGORIES, DOOR, FLOOR, VOID, WALL, palette

__all__ = ["topdown_image", "first_person_image", "save_png", "map_pixel"]

_START = (20, 120, 255)
_GOAL = (230, 40, 40)


def map_pixel(xy, origin, cell: float, rows: int, scale: float) -> tuple[int, int]:
    """World (x, y) to the (column, row) pixel of a map of ``rows`` cells of ``cell`` metres
    whose lower-left corner is ``origin``, flipped (row 0 at the top: y grows upwards) and
    enlarged ``scale`` times."""
    col = (xy[0] - origin[0]) / cell * scale
    row = (rows - (xy[1] - origin[1]) / cell) * scale
    return int(round(col)), int(round(row))


def _to_pixel(scene: Scene, xy: np.ndarray, scale: int) -> tuple[int, int]:
    return map_pixel(xy, scene.grid.origin, scene.grid.cell_size, scene.grid.shape[0], scale)


def _legend(categories: list[int], colours: np.ndarray, height: int) -> np.ndarray:
    """A white panel listing ``categories`` with their colour swatches: uint8[height, 170, 3]."""
    panel = np.full((max(height, 18 * len(categories) + 10), 170, 3), 255, np.uint8)
    for k, cat in enumerate(categories):
        y = 10 + 18 * k
        cv2.rectangle(panel, (8, y), (22, y + 12), tuple(int(v) for v in colours[cat]), -1)
        cv2.putText(panel, CATEGORIES[cat], (28, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return panel


def topdown_image(scene: Scene, *, starts=(), goals=(), max_width: int = 900,
                  legend: bool = True) -> np.ndarray:
    """The house seen from above: categories, doors, the navigable floor, and episodes.

    Args:
      scene: the house.
      starts: (x, y, yaw) start poses, drawn as blue arrows.
      goals: f32[V, 2] view-point sets, drawn as red dots.
      max_width: the map is enlarged by the largest whole factor that keeps it this wide.
      legend: add a panel naming the categories shown.

    Returns:
      uint8[h, w, 3] RGB.
    """
    colours = palette()
    top = scene.top_category()
    rgb = colours[top].copy()
    floor_only = top == FLOOR
    rgb[floor_only & ~scene.navigable] = (120, 120, 120)  # floor the agent's body cannot reach
    rgb[floor_only & scene.navigable] = (185, 185, 185)
    rgb = rgb[::-1]
    scale = max(1, max_width // scene.grid.shape[1])
    img = np.ascontiguousarray(np.repeat(np.repeat(rgb, scale, 0), scale, 1))
    for vp in goals:
        for p in np.asarray(vp).reshape(-1, 2):
            cv2.circle(img, _to_pixel(scene, p, scale), max(1, scale // 2), _GOAL, -1)
    for x, y, yaw in starts:
        a = _to_pixel(scene, np.array([x, y]), scale)
        b = _to_pixel(scene, np.array([x + 0.5 * np.cos(yaw), y + 0.5 * np.sin(yaw)]), scale)
        cv2.arrowedLine(img, a, b, _START, max(1, scale // 2), cv2.LINE_AA, tipLength=0.4)
        cv2.circle(img, a, 2 * scale, _START, -1)
    if not legend:
        return img
    shown = [c for c in np.unique(top) if c not in (VOID,)]
    shown = [c for c in (FLOOR, WALL, DOOR) if c in shown] + [c for c in shown if c > DOOR]
    panel = _legend(shown, colours, img.shape[0])
    if panel.shape[0] > img.shape[0]:
        img = np.pad(img, ((0, panel.shape[0] - img.shape[0]), (0, 0), (0, 0)), constant_values=255)
    return np.concatenate([img, panel[: img.shape[0]]], axis=1)


def first_person_image(rgb: np.ndarray, depth: np.ndarray, max_depth: float = 10.0,
                       scale: int = 3) -> np.ndarray:
    """The RGB view and its depth (near bright, far dark; no hit black) side by side.

    Args:
      rgb: uint8[h, w, 3]; depth: f32[h, w] metres.

    Returns:
      uint8[scale h, 2 scale w, 3].
    """
    depth = np.asarray(depth, np.float32)
    shade = (255 * (1.0 - np.clip(depth / max_depth, 0.0, 1.0))).astype(np.uint8)
    depth_rgb = cv2.applyColorMap(shade, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    depth_rgb[depth <= 0] = 0
    both = np.concatenate([np.asarray(rgb, np.uint8), depth_rgb], axis=1)
    return np.repeat(np.repeat(both, scale, 0), scale, 1)


def save_png(path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1])):
        raise OSError(f"could not write {path}")
    return path
