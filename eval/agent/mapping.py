"""Host-side reads of an episode's own map and GSSL that the reasoning step needs: the confirmed
entities as a ``perception.reasoning.EntityView``, the frontier seen in each explore direction,
the distance to an entity's box and a find-mode approach point beside it.

Everything here reads what the agent built (its occupancy and its GSSL), never the scene.
Coordinates are the map frame (``eval.agent.planning``); ``H, W`` the map.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from perception import gssl as G
from perception.reasoning import EntityView

__all__ = ["entity_view", "frontier_sectors", "box_distance", "target_surface", "target_gap",
           "approach_point", "wrap"]


def wrap(angle):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def entity_view(gssl: G.GSSL, row: int, corner: np.ndarray) -> EntityView:
    """The confirmed entities of episode ``row``, centres moved to the map frame by ``corner``."""
    keep = G.confirmed(gssl)[row].nonzero().flatten()
    if keep.numel() == 0:
        return EntityView.empty()
    pick = lambda t: t[row, keep].numpy()  # noqa: E731
    center = pick(gssl.center).astype(np.float32).copy()
    center[:, :2] -= corner
    return EntityView(slot=keep.numpy().astype(np.int64), label=pick(gssl.label).astype(np.int64),
                      center=center, size=pick(gssl.size).astype(np.float32),
                      kind=pick(gssl.kind).astype(np.int64), explored=pick(gssl.explored),
                      suppressed=pick(gssl.suppressed), score=pick(gssl.score).astype(np.float32))


def frontier_sectors(obstacle: np.ndarray, unknown: np.ndarray, pose: np.ndarray,
                     offsets: np.ndarray, cell_size: float, half_width: float = np.pi / 6
                     ) -> np.ndarray:
    """f32[len(offsets)]: metres of frontier (known free cells beside unknown ones) whose bearing
    from ``pose`` (x, y, yaw) lies within ``half_width`` of ``yaw + offset``."""
    free = ~obstacle & ~unknown
    beside = np.zeros_like(unknown)
    beside[1:] |= unknown[:-1]
    beside[:-1] |= unknown[1:]
    beside[:, 1:] |= unknown[:, :-1]
    beside[:, :-1] |= unknown[:, 1:]
    i, j = np.nonzero(free & beside)
    if i.size == 0:
        return np.zeros(len(offsets), np.float32)
    bearing = np.arctan2((i + 0.5) * cell_size - pose[1], (j + 0.5) * cell_size - pose[0])
    out = [np.count_nonzero(np.abs(wrap(bearing - pose[2] - o)) <= half_width) for o in offsets]
    return np.asarray(out, np.float32) * cell_size


def box_distance(point: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float) -> float:
    """Metres from ``point`` (x, y) to the footprint of an upright box (0 inside)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(point[:2], np.float64) - center[:2]
    along, across = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    return float(np.hypot(max(abs(along) - size[0] / 2, 0.0), max(abs(across) - size[1] / 2, 0.0)))


def _window(shape, center, size, pad: float, cell_size: float):
    """The map window (row and column slices) around a box footprint plus ``pad`` metres."""
    H, W = shape
    r = int(np.ceil((np.hypot(*size[:2]) / 2 + pad) / cell_size)) + 1
    ci, cj = int(center[1] / cell_size), int(center[0] / cell_size)
    return slice(max(ci - r, 0), min(ci + r + 1, H)), slice(max(cj - r, 0), min(cj + r + 1, W))


def _box_gap(rows: slice, cols: slice, center, size, yaw, cell_size: float):
    """Metres from each window cell centre to the box footprint, and the centres' (x, y)."""
    ii, jj = np.mgrid[rows, cols]
    x, y = (jj + 0.5) * cell_size, (ii + 0.5) * cell_size
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x - center[0], y - center[1]
    along, across = np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy)
    gap = np.hypot(np.maximum(along - size[0] / 2, 0), np.maximum(across - size[1] / 2, 0))
    return gap, x, y


def target_surface(occupied: np.ndarray, center, size, yaw, cell_size: float,
                   margin: float = 0.15) -> tuple[np.ndarray, np.ndarray] | None:
    """(x f32[K], y f32[K]) of the occupied map cells within ``margin`` of an entity's box: the
    surfaces the agent saw of it. A box fitted to a partial view can overhang the object; these
    cells cannot. None when no occupied cell is that close."""
    rows, cols = _window(occupied.shape, center, size, margin, cell_size)
    if rows.start >= rows.stop or cols.start >= cols.stop:
        return None
    gap, x, y = _box_gap(rows, cols, center, size, yaw, cell_size)
    hit = (gap <= margin) & occupied[rows, cols]
    return (x[hit], y[hit]) if hit.any() else None


def target_gap(occupied: np.ndarray, point: np.ndarray, center, size, yaw,
               cell_size: float) -> float:
    """Metres from ``point`` to the nearest seen surface of the entity (``target_surface``), or
    to its box when none was seen."""
    surface = target_surface(occupied, center, size, yaw, cell_size)
    if surface is None:
        return box_distance(point, center, size, yaw)
    return float(np.min(np.hypot(surface[0] - point[0], surface[1] - point[1])))


def approach_point(obstacle: np.ndarray, occupied: np.ndarray, pose: np.ndarray, center,
                   size, yaw: float, reach: float, cell_size: float) -> np.ndarray | None:
    """The free map cell within ``reach`` of the entity's seen surface (its box when none was
    seen) nearest to the agent, as its centre (x, y); None when no free cell is that close."""
    rows, cols = _window(obstacle.shape, center, size, reach + 0.2, cell_size)
    if rows.start >= rows.stop or cols.start >= cols.stop:
        return None
    gap, x, y = _box_gap(rows, cols, center, size, yaw, cell_size)
    surface = target_surface(occupied, center, size, yaw, cell_size)
    if surface is not None:
        on = np.zeros(gap.shape, bool)
        on[((surface[1] / cell_size).astype(int) - rows.start),
           ((surface[0] / cell_size).astype(int) - cols.start)] = True
        gap = ndimage.distance_transform_edt(~on) * cell_size
    ok = (gap <= reach) & ~obstacle[rows, cols]
    if not ok.any():
        return None
    dist = np.where(ok, np.hypot(x - pose[0], y - pose[1]), np.inf)
    k = np.unravel_index(np.argmin(dist), dist.shape)
    return np.array([x[k], y[k]], np.float32)
