"""The planning grid: a static description of how map cells relate to world metres."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A static 2-D grid over the floor plane.

    Cell ``(i, j)`` covers ``x in [x0 + j*c, x0 + (j+1)*c)`` and ``y in [y0 + i*c, y0 + (i+1)*c)``:
    rows index ``y``, columns index ``x``. Being hashable, a ``GridSpec`` is passed to ``jit`` as a
    static argument; a change of shape or cell size compiles anew.

    Attributes:
      shape: ``(H, W)``, the number of rows and columns.
      cell_size: ``c``, the side of a cell in metres.
      origin: ``(x0, y0)``, the world coordinates of the corner of cell ``(0, 0)``.
    """

    shape: tuple[int, int]
    cell_size: float = 0.05
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        h, w = self.shape
        if h < 1 or w < 1:
            raise ValueError(f"GridSpec.shape must be positive, got {self.shape}")
        if not self.cell_size > 0:
            raise ValueError(f"GridSpec.cell_size must be > 0, got {self.cell_size}")
        object.__setattr__(self, "shape", (int(h), int(w)))
        object.__setattr__(self, "cell_size", float(self.cell_size))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    def cell_centers(self) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Returns ``(xs f32[W], ys f32[H])``, the world coordinates of column and row centres."""
        h, w = self.shape
        c = self.cell_size
        xs = self.origin[0] + (np.arange(w, dtype=np.float32) + 0.5) * c
        ys = self.origin[1] + (np.arange(h, dtype=np.float32) + 0.5) * c
        return jnp.asarray(xs, jnp.float32), jnp.asarray(ys, jnp.float32)

    def world_to_cell(self, xy: jnp.ndarray) -> jnp.ndarray:
        """World ``f32[..., 2]`` (x, y) to the containing cell ``i32[..., 2]`` (row, col), unclipped."""
        xy = jnp.asarray(xy, jnp.float32)
        j = jnp.floor((xy[..., 0] - self.origin[0]) / self.cell_size)
        i = jnp.floor((xy[..., 1] - self.origin[1]) / self.cell_size)
        return jnp.stack([i, j], axis=-1).astype(jnp.int32)

    def cell_to_world(self, rc: jnp.ndarray) -> jnp.ndarray:
        """Cell ``[..., 2]`` (row, col) to the world ``f32[..., 2]`` (x, y) of its centre."""
        rc = jnp.asarray(rc, jnp.float32)
        x = self.origin[0] + (rc[..., 1] + 0.5) * self.cell_size
        y = self.origin[1] + (rc[..., 0] + 0.5) * self.cell_size
        return jnp.stack([x, y], axis=-1)

    def contains(self, rc: jnp.ndarray) -> jnp.ndarray:
        """``bool[...]``: whether cells ``[..., 2]`` (row, col) lie inside the grid."""
        h, w = self.shape
        return (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)

    def clip_cell(self, rc: jnp.ndarray) -> jnp.ndarray:
        """Cells ``i32[..., 2]`` clipped into the grid."""
        h, w = self.shape
        return jnp.stack(
            [jnp.clip(rc[..., 0], 0, h - 1), jnp.clip(rc[..., 1], 0, w - 1)], axis=-1
        ).astype(jnp.int32)
