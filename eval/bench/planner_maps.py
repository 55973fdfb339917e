"""Mid-episode planner inputs built from a map: what an agent has seen so far, and where it is.

Used as realistic inputs by the kernel tests and ``mvpnav bench kernels``. The agent stands on a
free cell; it has seen the floor plan within ``seen_radius`` metres (no line of sight, a simple
stand-in for a partial map); everything else is unknown.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from mvpnav_jax import Entities, GridSpec

from eval.world.scenes import Scene


class PlannerMap(NamedTuple):
    name: str
    grid: GridSpec
    obstacle: np.ndarray  # bool[H, W] seen obstacles
    unknown: np.ndarray  # bool[H, W] not seen
    free: np.ndarray  # bool[H, W] the floor plan's free cells (ground truth, for making episodes)
    pose: np.ndarray  # f32[3] agent (x, y, yaw)


def free_cell_far_from_walls(free: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random free cell at least 0.3 of the way to the most open cell's clearance: ``(row, col)``."""
    clearance = ndimage.distance_transform_edt(free)
    ok = np.argwhere(clearance >= 0.3 * clearance.max())
    return ok[rng.integers(len(ok))]


def planner_map(fp: Scene, seen_radius: float = 4.0, seed: int = 0) -> PlannerMap:
    """A partial map of the scene ``fp`` around a random start (see the module docstring)."""
    rng = np.random.default_rng(seed)
    grid = fp.grid
    c, (x0, y0) = grid.cell_size, grid.origin
    cell = free_cell_far_from_walls(fp.free, rng)
    yaw = rng.uniform(-np.pi, np.pi)
    pose = np.array([x0 + (cell[1] + 0.5) * c, y0 + (cell[0] + 0.5) * c, yaw], np.float32)
    ii, jj = np.indices(grid.shape)
    near = np.hypot(ii - cell[0], jj - cell[1]) * c <= seen_radius
    seen = near & (fp.floor | fp.obstacle)
    return PlannerMap(fp.name, grid, fp.obstacle & seen, ~seen, fp.free, pose)


def random_entities(m: PlannerMap, rng: np.random.Generator, n: int, capacity: int,
                    extent=(0.3, 2.0), score=(0.1, 1.0), explored=None) -> Entities:
    """``n`` entities centred on distinct seen free cells of ``m``, padded to ``capacity``.

    Footprint sides are uniform in ``extent`` (metres), scores uniform in ``score``; ``explored`` is
    a sequence of ``n`` flags (default all new).
    """
    cells = np.argwhere(m.free & ~m.unknown)
    picks = cells[rng.choice(len(cells), n, replace=False)]
    centers = np.asarray(m.grid.cell_to_world(picks))
    return Entities.from_lists(centers, rng.uniform(*extent, (n, 2)), rng.uniform(*score, n),
                               explored=explored, capacity=capacity)
