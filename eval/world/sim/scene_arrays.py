"""Scenes as device arrays for the renderer, the simulator and the metrics, stacked over scenes.

``stack_scenes`` pads every scene's rasters to one grid shape (rows and columns added at the high
end, as void: no floor, not navigable) so a batch of episodes in different houses runs in one
``vmap``. Each scene keeps its own origin; the cell size must be shared.

Legend: ``S`` scenes, ``L`` height bands per cell, ``H, W`` grid, ``M`` object instances + 1.
Kernels index these arrays element-wise (``arrays.navigable[s, i, j]``) rather than slicing a
scene out per episode, so a vmapped batch gathers only the cells it reads.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eval.world.scenes import Scene

__all__ = ["SceneArrays", "stack_host", "stack_scenes"]


@dataclasses.dataclass(frozen=True)
class SceneArrays:
    """Stacked scene rasters; a pytree whose array fields are leaves and ``cell_size`` is static.

    Attributes:
      floor: bool[S, H, W], floor cells (the floor plane z = 0 is there).
      wall: bool[S, H, W], wall cells: a band from 0 to ``wall_height``.
      door_top: f32[S, H, W], in door openings the lintel's bottom (wall from there to
        ``wall_height``); 0 elsewhere.
      wall_height: f32[S].
      band_instance: i32[S, L, H, W], object instance per band (0 none).
      band_lo, band_hi: f32[S, L, H, W], the bands' bottom and top heights.
      solid_top: f32[S], the highest band top of each scene (0 without objects).
      instance_category: i32[S, M], category id per instance id (0 for none and padding).
      navigable: bool[S, H, W], where the agent's centre may be.
      origin: f32[S, 2], each scene's grid origin (x0, y0).
      cell_size: metres per cell, shared by all scenes (static).
    """

    floor: jax.Array
    wall: jax.Array
    door_top: jax.Array
    wall_height: jax.Array
    band_instance: jax.Array
    band_lo: jax.Array
    band_hi: jax.Array
    solid_top: jax.Array
    instance_category: jax.Array
    navigable: jax.Array
    origin: jax.Array
    cell_size: float = dataclasses.field(metadata=dict(static=True), default=0.05)

    @property
    def shape(self) -> tuple[int, int]:
        """The common grid shape ``(H, W)``."""
        return tuple(self.floor.shape[1:])

    @property
    def num_scenes(self) -> int:
        return int(self.floor.shape[0])


jax.tree_util.register_dataclass(
    SceneArrays,
    data_fields=[f.name for f in dataclasses.fields(SceneArrays) if f.name != "cell_size"],
    meta_fields=["cell_size"],
)


def _pad(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-pad ``a`` at the high end of every axis up to ``shape``."""
    return np.pad(a, [(0, t - s) for s, t in zip(a.shape, shape)])


def stack_scenes(scenes: list[Scene | None], shape: tuple[int, int] | None = None, *,
                 bands: int | None = None, instances: int | None = None,
                 cell_size: float | None = None) -> SceneArrays:
    """``stack_host`` as device arrays."""
    return jax.tree_util.tree_map(jnp.asarray, stack_host(
        scenes, shape, bands=bands, instances=instances, cell_size=cell_size))


def stack_host(scenes: list[Scene | None], shape: tuple[int, int] | None = None, *,
               bands: int | None = None, instances: int | None = None,
               cell_size: float | None = None) -> SceneArrays:
    """Stack scenes into one ``SceneArrays`` of host (numpy) arrays.

    Args:
      scenes: scenes with the same cell size; None stands for an empty slot (void: no floor,
        nothing navigable, origin 0).
      shape: the common ``(H, W)``; by default the largest of the scenes' grids.
      bands, instances: ``L`` and ``M`` at least (default: the scenes' largest).
      cell_size: the shared cell size (default: the first scene's).

    Raises:
      ValueError: no scene, differing cell sizes, or a scene larger than ``shape`` (named).
    """
    real = [s for s in scenes if s is not None]
    if not scenes or (not real and (shape is None or cell_size is None)):
        raise ValueError("stack_scenes needs at least one scene (or a shape and a cell size)")
    cell = real[0].grid.cell_size if cell_size is None else cell_size
    for s in real:
        if abs(s.grid.cell_size - cell) > 1e-9:
            raise ValueError(f"scene {s.name!r} has cell size {s.grid.cell_size}, not {cell}")
    H = max(s.grid.shape[0] for s in real) if shape is None else shape[0]
    W = max(s.grid.shape[1] for s in real) if shape is None else shape[1]
    for s in real:
        if s.grid.shape[0] > H or s.grid.shape[1] > W:
            raise ValueError(f"scene {s.name!r} of shape {s.grid.shape} exceeds {(H, W)}")
    L = max([s.band_instance.shape[0] for s in real] + [bands or 1])
    M = max([len(s.objects) + 1 for s in real] + [instances or 1])

    def stack(get, dtype, tail=(H, W)):
        return np.stack([np.zeros(tail, dtype) if s is None
                         else _pad(np.asarray(get(s), dtype), tail) for s in scenes])

    def per_scene(get):
        return np.asarray([0.0 if s is None else get(s) for s in scenes], np.float32)

    return SceneArrays(
        floor=stack(lambda s: s.floor, bool),
        wall=stack(lambda s: s.wall, bool),
        door_top=stack(lambda s: np.where(s.door, s.door_top, 0.0), np.float32),
        wall_height=per_scene(lambda s: s.wall_height),
        band_instance=stack(lambda s: s.band_instance, np.int32, (L, H, W)),
        band_lo=stack(lambda s: s.band_lo, np.float32, (L, H, W)),
        band_hi=stack(lambda s: s.band_hi, np.float32, (L, H, W)),
        solid_top=per_scene(lambda s: float(np.max(s.band_hi, initial=0.0))),
        instance_category=stack(lambda s: s.object_categories(), np.int32, (M,)),
        navigable=stack(lambda s: s.navigable, bool),
        origin=np.asarray([(0.0, 0.0) if s is None else s.grid.origin for s in scenes],
                          np.float32).reshape(len(scenes), 2),
        cell_size=float(cell),
    )
