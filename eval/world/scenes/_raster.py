"""Rasterisation primitives on a top-down grid, evaluated at cell centres (pure numpy).

Grid convention: a grid has shape ``(H, W)``, cell size ``c`` metres and origin ``(x0, y0)``. Cell
``(i, j)`` covers ``x in [x0 + j*c, x0 + (j+1)*c)`` and ``y in [y0 + i*c, y0 + (i+1)*c)``: rows
index y, columns index x, as ``mvpnav_jax.GridSpec``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cell_centres", "polygon_mask", "segment_mask", "box_corners"]

_EPS = 1e-9
_NUDGE = 1e-5


def cell_centres(shape, cell_size, origin) -> tuple[np.ndarray, np.ndarray]:
    """World coordinates of cell centres.

    Returns:
        (xs, ys): float[W] and float[H]; cell (i, j) has centre (xs[j], ys[i]).
    """
    H, W = shape
    x0, y0 = origin
    xs = x0 + (np.arange(W) + 0.5) * cell_size
    ys = y0 + (np.arange(H) + 0.5) * cell_size
    return xs, ys


def _window(lo, hi, shape, cell_size, origin):
    """Index window covering every cell whose centre may lie in the box [lo, hi].

    Args:
        lo, hi: (x, y) corners of an axis-aligned box in world coordinates.

    Returns:
        (rows, cols, X, Y): slices into the grid and float[h, w] centre coordinates of the
        window's cells; ``None`` if the box misses the grid.
    """
    H, W = shape
    x0, y0 = origin
    j0 = max(0, int(np.floor((lo[0] - x0) / cell_size - 0.5)))
    j1 = min(W, int(np.ceil((hi[0] - x0) / cell_size - 0.5)) + 1)
    i0 = max(0, int(np.floor((lo[1] - y0) / cell_size - 0.5)))
    i1 = min(H, int(np.ceil((hi[1] - y0) / cell_size - 0.5)) + 1)
    if j0 >= j1 or i0 >= i1:
        return None
    xs = x0 + (np.arange(j0, j1) + 0.5) * cell_size
    ys = y0 + (np.arange(i0, i1) + 0.5) * cell_size
    # Sample 10 um off the centre: geometry lying exactly on cell centres (lattice-aligned houses)
    # then rasterises the same after a float32 round trip (a GLB), whose error is far smaller.
    X, Y = np.meshgrid(xs + _NUDGE, ys + _NUDGE)
    return slice(i0, i1), slice(j0, j1), X, Y


def _inside_even_odd(poly: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test.

    Args:
        poly: float[N, 2] polygon vertices (x, y), open or closed, any orientation.
        X, Y: float[...] query points.

    Returns:
        bool[...] with X's shape.
    """
    inside = np.zeros(X.shape, dtype=bool)
    xa, ya = poly[:, 0], poly[:, 1]
    xb, yb = np.roll(xa, -1), np.roll(ya, -1)
    for x1, y1, x2, y2 in zip(xa, ya, xb, yb):
        if y1 == y2:
            continue  # horizontal edges never cross the +x ray under the half-open rule
        straddles = (y1 > Y) != (y2 > Y)
        x_cross = x1 + (Y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= straddles & (X < x_cross)
    return inside


def polygon_mask(poly, shape, cell_size, origin) -> np.ndarray:
    """Cells whose centre lies inside a polygon (even-odd rule).

    Args:
        poly: float[N, 2] vertices (x, y) in world coordinates.

    Returns:
        bool[H, W].
    """
    poly = np.asarray(poly, dtype=float)
    out = np.zeros(shape, dtype=bool)
    win = _window(poly.min(0), poly.max(0), shape, cell_size, origin)
    if win is not None and len(poly) >= 3:
        rows, cols, X, Y = win
        out[rows, cols] = _inside_even_odd(poly, X, Y)
    return out


def _segment_coords(a, b, X, Y):
    """Along-segment coordinate s (metres from a) and signed perpendicular offset of points
    (positive to the right of a -> b).

    Returns:
        (s, perp, length): float[...], float[...], float.
    """
    a = np.asarray(a, float)
    d = np.asarray(b, float) - a
    length = float(np.hypot(*d))
    u = d / max(length, _EPS)
    dx, dy = X - a[0], Y - a[1]
    s = dx * u[0] + dy * u[1]
    perp = dx * u[1] - dy * u[0]
    return s, perp, length


def segment_mask(a, b, radius, shape, cell_size, origin, round_caps=True) -> np.ndarray:
    """Cells whose centre is within ``radius`` of the segment a-b: a thick segment with round caps,
    or with ``round_caps=False`` only the cells that project onto the segment (flat ends, used to
    cut door openings).

    Args:
        a, b: (x, y) end points in world coordinates.
        radius: half the thickness, metres.

    Returns:
        bool[H, W].
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    out = np.zeros(shape, dtype=bool)
    win = _window(np.minimum(a, b) - radius, np.maximum(a, b) + radius, shape, cell_size, origin)
    if win is not None:
        rows, cols, X, Y = win
        s, perp, length = _segment_coords(a, b, X, Y)
        if round_caps:
            # distance to the segment: perpendicular inside [0, L], else to the nearest end point
            # Across the segment the band is half-open, (-radius, radius], so a wall whose faces
            # fall on cell centres covers exactly its thickness in cells.
            over = np.where(s < 0, -s, np.where(s > length, s - length, 0.0))
            across = (perp > -radius + _EPS) & (perp <= radius + _EPS)
            out[rows, cols] = np.where(over > 0, np.hypot(over, perp) <= radius + _EPS, across)
        else:
            out[rows, cols] = (s >= -_EPS) & (s <= length + _EPS) & (np.abs(perp) <= radius + 1e-6)
    return out


def box_corners(center_xy, size_xy, yaw) -> np.ndarray:
    """Footprint of an upright box: float[4, 2] corners, counter-clockwise.

    Args:
        center_xy: (x, y) of the box centre.
        size_xy: (sx, sy), the box's extent along its own x and y axes.
        yaw: radians, counter-clockwise from the world +x axis to the box's +x axis.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = 0.5 * np.asarray(size_xy, float)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.asarray(center_xy, float)
