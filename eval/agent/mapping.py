"""Host-side reads of an episode's own map and GSSL that the reasoning step needs: the confirmed
entities as a ``perception.reasoning.EntityView``, the frontier seen in each explore direction,
the distance to an entity's box and a find-mode approach point beside it.

Everything here reads what the agent built (its occupancy and its GSSL), never the scene.
Coordinates are the map frame (``eval.agent.planning``); ``H, W`` the map.
"""
from __future__ import annotations

import numpy as np
import torch

from perception import gssl as G
from perception.reasoning import EntityView

__all__ = ["entity_view", "frontier_sectors", "box_distance", "approach_point", "wrap"]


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


def approach_point(obstacle: np.ndarray, pose: np.ndarray, center: np.ndarray, size: np.ndarray,
                   yaw: float, reach: float, cell_size: float) -> np.ndarray | None:
    """The free map cell within ``reach`` of the box footprint nearest to the agent, as its
    centre (x, y); None when no free cell is that close."""
    H, W = obstacle.shape
    r = int(np.ceil((np.hypot(*size[:2]) / 2 + reach) / cell_size)) + 1
    ci, cj = int(center[1] / cell_size), int(center[0] / cell_size)
    i0, i1, j0, j1 = max(ci - r, 0), min(ci + r + 1, H), max(cj - r, 0), min(cj + r + 1, W)
    if i0 >= i1 or j0 >= j1:
        return None
    ii, jj = np.mgrid[i0:i1, j0:j1]
    x, y = (jj + 0.5) * cell_size, (ii + 0.5) * cell_size
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x - center[0], y - center[1]
    along, across = np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy)
    gap = np.hypot(np.maximum(along - size[0] / 2, 0), np.maximum(across - size[1] / 2, 0))
    ok = (gap <= reach) & ~obstacle[i0:i1, j0:j1]
    if not ok.any():
        return None
    dist = np.where(ok, np.hypot(x - pose[0], y - pose[1]), np.inf)
    k = np.unravel_index(np.argmin(dist), dist.shape)
    return np.array([x[k], y[k]], np.float32)


def to_numpy(t: torch.Tensor) -> np.ndarray:
    """A tensor as numpy (shared memory on CPU)."""
    return t.detach().cpu().numpy()
