"""A synthetic house-like occupancy map (``house_like_map``) and its container, ``Floorplan``.

These maps are test and benchmark inputs for planning kernels (Eikonal solvers, distance
transforms) where no real houses are at hand; real ProcTHOR houses load as ``Scene``s through
``eval.scenes.procthor``. Pure numpy (scipy.ndimage for connectivity checks).

Grid convention: as ``mvpnav_jax.GridSpec``: a grid has shape ``(H, W)``, cell size ``c`` metres
and origin ``(x0, y0)``; cell ``(i, j)`` covers ``x in [x0 + j*c, x0 + (j+1)*c)`` and
``y in [y0 + i*c, y0 + (i+1)*c)``: rows index y, columns index x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from mvpnav_jax import GridSpec

__all__ = ["Floorplan", "house_like_map"]


@dataclass(frozen=True, eq=False)
class Floorplan:
    """A rasterised floor plan.

    Attributes:
        floor: bool[H, W], True where the cell centre lies inside some room's floor polygon.
        obstacle: bool[H, W], True for walls (minus door openings) and furniture.
        cell_size: cell edge length in metres.
        origin: (x0, y0), world coordinates of the grid corner (lower x, lower y).
        name: a label, e.g. ``"house_like_3"``.
    """

    floor: np.ndarray
    obstacle: np.ndarray
    cell_size: float
    origin: tuple[float, float]
    name: str

    def __post_init__(self):
        if self.floor.shape != self.obstacle.shape or self.floor.ndim != 2:
            raise ValueError(
                f"{self.name}: floor {self.floor.shape} and obstacle {self.obstacle.shape} "
                "must be 2-D arrays of one shape"
            )
        if self.floor.dtype != bool or self.obstacle.dtype != bool:
            raise ValueError(f"{self.name}: floor and obstacle must be bool arrays")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.floor.shape

    @property
    def grid(self) -> GridSpec:
        """The grid the rasters lie on."""
        return GridSpec(self.shape, self.cell_size, self.origin)

    @property
    def free(self) -> np.ndarray:
        """bool[H, W]: traversable cells, ``floor & ~obstacle``."""
        return self.floor & ~self.obstacle


# --------------------------------------------------------------------------------------------
# Synthetic house-like map
# --------------------------------------------------------------------------------------------


def _split_rooms(rng, rect, min_room, doors, walls, door_cells, wall_cells, depth=0):
    """Recursively split ``rect`` = (r0, r1, c0, c1), half-open cell ranges of a wall-free room.

    Appends each splitting wall to ``walls`` and its door gap to ``doors``, both as cell boxes
    (r0, r1, c0, c1). A new wall never ends inside a door gap of the walls bounding ``rect``.
    The first two levels always split (where the room is big enough), the third splits with
    probability 0.6, so a house has about 4 to 8 rooms.

    Returns:
        the leaf rooms, as cell boxes.
    """
    r0, r1, c0, c1 = rect
    h, w = r1 - r0, c1 - c0
    t = int(rng.integers(wall_cells[0], wall_cells[1] + 1))
    can_rows, can_cols = h >= 2 * min_room + t, w >= 2 * min_room + t
    if not (can_rows or can_cols) or depth >= 3 or (depth == 2 and rng.random() < 0.4):
        return [rect]
    split_rows = can_rows and (not can_cols or rng.random() < h / (h + w))
    lo, hi = (r0, r1) if split_rows else (c0, c1)  # the axis being cut
    a0, a1 = (c0, c1) if split_rows else (r0, r1)  # the axis the new wall runs along
    # door gaps in the two walls the new wall will butt against, as ranges on the cut axis
    if split_rows:  # the new wall butts against the walls left and right of rect
        touching = [d for d in doors if (d[3] == c0 or d[2] == c1) and d[1] > r0 and d[0] < r1]
        blocked = [(d[0], d[1]) for d in touching]
    else:  # ... against the walls above and below rect
        touching = [d for d in doors if (d[1] == r0 or d[0] == r1) and d[3] > c0 and d[2] < c1]
        blocked = [(d[2], d[3]) for d in touching]
    margin = wall_cells[1]
    for _ in range(20):
        pos = int(rng.integers(lo + min_room, hi - min_room - t + 1))
        if all(g1 <= pos - margin or g0 >= pos + t + margin for g0, g1 in blocked):
            break
    else:
        return [rect]

    gap = int(rng.integers(door_cells[0], door_cells[1] + 1))
    g = int(rng.integers(a0 + margin, a1 - gap - margin + 1))  # not flush with a corner
    if split_rows:
        walls.append((pos, pos + t, c0, c1))
        doors.append((pos, pos + t, g, g + gap))
        kids = [(r0, pos, c0, c1), (pos + t, r1, c0, c1)]
    else:
        walls.append((r0, r1, pos, pos + t))
        doors.append((g, g + gap, pos, pos + t))
        kids = [(r0, r1, c0, pos), (r0, r1, pos + t, c1)]
    return [
        room
        for kid in kids
        for room in _split_rooms(
            rng, kid, min_room, doors, walls, door_cells, wall_cells, depth + 1
        )
    ]


def _one_component(free: np.ndarray) -> bool:
    return ndimage.label(free)[1] == 1


def house_like_map(seed: int, shape=(480, 480), cell_size=0.05) -> Floorplan:
    """A synthetic, plausible floor plan, deterministic from ``seed``.

    A rectangular house covering roughly 75-92% of each grid dimension (the rest is not
    floor), with 0.15 m outer walls, rooms from recursive axis-aligned splits with interior
    walls 0.10-0.15 m thick, a 0.8-1.0 m door gap in every splitting wall (so all rooms
    connect), and a few rectangular furniture blocks per room kept clear of the doors. Free
    space is one 4-connected component.

    Returns:
        Floorplan with floor and obstacle bool[H, W], origin (0, 0), name ``house_like_<seed>``.
    """
    rng = np.random.default_rng(seed)
    H, W = shape
    m = lambda metres: max(1, int(round(metres / cell_size)))  # noqa: E731  metres -> cells

    hh = int(round(H * rng.uniform(0.75, 0.92)))
    ww = int(round(W * rng.uniform(0.75, 0.92)))
    top = int(rng.integers(0, H - hh + 1))
    left = int(rng.integers(0, W - ww + 1))
    floor = np.zeros(shape, dtype=bool)
    floor[top : top + hh, left : left + ww] = True

    outer = m(0.15)
    obstacle = floor.copy()
    interior = (top + outer, top + hh - outer, left + outer, left + ww - outer)
    obstacle[interior[0] : interior[1], interior[2] : interior[3]] = False

    door_cells = (m(0.8), m(1.0))
    wall_cells = (m(0.10), m(0.15))
    shortest = min(interior[1] - interior[0], interior[3] - interior[2])
    min_room = max(m(2.0), door_cells[1] + 2 * wall_cells[1] + 2, shortest // 7)
    walls, doors = [], []
    rooms = _split_rooms(rng, interior, min_room, doors, walls, door_cells, wall_cells)
    for r0, r1, c0, c1 in walls:
        obstacle[r0:r1, c0:c1] = True
    for r0, r1, c0, c1 in doors:
        obstacle[r0:r1, c0:c1] = False

    # keep-out zones: door gaps grown by 1 m
    keep_out = np.zeros(shape, dtype=bool)
    pad = m(1.0)
    for r0, r1, c0, c1 in doors:
        keep_out[max(0, r0 - pad) : r1 + pad, max(0, c0 - pad) : c1 + pad] = True

    for r0, r1, c0, c1 in rooms:
        for _ in range(int(rng.integers(1, 4))):
            bh, bw = m(rng.uniform(0.4, 1.6)), m(rng.uniform(0.4, 1.0))
            if rng.random() < 0.5:
                bh, bw = bw, bh
            if bh >= (r1 - r0) - 2 or bw >= (c1 - c0) - 2:
                continue
            i = int(rng.integers(r0, r1 - bh + 1))
            j = int(rng.integers(c0, c1 - bw + 1))
            block = (slice(i, i + bh), slice(j, j + bw))
            if keep_out[block].any() or obstacle[block].any():
                continue
            trial = obstacle.copy()
            trial[block] = True
            if _one_component(floor & ~trial):
                obstacle = trial

    return Floorplan(
        floor=floor, obstacle=obstacle, cell_size=float(cell_size), origin=(0.0, 0.0),
        name=f"house_like_{seed}",
    )
