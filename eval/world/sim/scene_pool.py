"""Resident scenes: a fixed pool of scene slots that the jitted simulator and renderer read.

A run of thousands of houses keeps only the houses of the episodes in flight on the device. The
pool has ``capacity`` slots, each holding one house's rasters padded (at the high end, as void:
no floor, not navigable) to the pool's shape. The pool's arrays are arguments of the jitted step,
never constants it closes over, so loading or evicting a house never recompiles; the step
compiles again only when a house larger than every house before it grows the pool to a new
shape bucket (sides in steps of ``step`` cells), so a run compiles once per bucket it reaches.

Houses are reference counted: ``acquire`` loads a house into a free slot (or finds it resident)
and counts a holder, ``release`` drops one; a slot without holders is free for the next house
(its rasters stay until overwritten, which costs nothing: the pool's memory is fixed).

Legend: ``P`` slots, ``H, W`` the pool's grid, ``L`` height bands, ``M`` instance ids.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import numpy as np

from eval.world.scenes import Scene
from mvpnav_jax import replicate

from .scene_arrays import SceneArrays, stack_host

__all__ = ["ScenePool", "PoolFullError", "bucket", "SHAPE_STEP"]

SHAPE_STEP = 64  # cells: pool sides are multiples of this (3.2 m at 5 cm)
_INSTANCE_STEP = 64  # instance ids per slot, in steps of this


class PoolFullError(RuntimeError):
    """Every slot holds a house that is still needed."""


def bucket(n: int, step: int = SHAPE_STEP) -> int:
    """``n`` rounded up to a multiple of ``step`` (at least ``step``)."""
    return max(-(-int(n) // step) * step, step)


@dataclasses.dataclass
class _Resident:
    scene: Scene
    holders: int = 0
    cache: dict = dataclasses.field(default_factory=dict)  # per-house derived data (goal fields)


def _write_slot(arrays: SceneArrays, index, one: SceneArrays) -> SceneArrays:
    return jax.tree_util.tree_map(lambda a, x: a.at[index].set(x[0]), arrays, one)


class ScenePool:
    """``capacity`` resident scene slots for a batch of ``batch_size`` episodes.

    Args:
      capacity: slots (the batch size and a spare or two: a house per running episode at most,
        and the next house to open).
      batch_size: the episodes a step runs (places the arrays as ``mvpnav_jax.batched`` reads
        them).
      cell_size: metres per cell, shared by every house.
      step: the shape bucket, cells.
    """

    def __init__(self, capacity: int, batch_size: int, cell_size: float = 0.05,
                 step: int = SHAPE_STEP):
        if capacity < 1:
            raise ValueError(f"ScenePool: capacity must be at least 1, got {capacity}")
        self.capacity, self.batch_size, self.cell_size, self.step = (
            capacity, batch_size, float(cell_size), step)
        self.residents: list[_Resident | None] = [None] * capacity
        self._by_name: dict[str, int] = {}
        self.shape: tuple[int, int] | None = None
        self.bands = self.instances = 0
        self.arrays: SceneArrays | None = None
        self.shapes: list[tuple[int, int]] = []  # every shape the pool took, in order
        self.loads = 0
        self._write = jax.jit(_write_slot, donate_argnums=0)

    # ------------------------------------------------------------------ residency

    def acquire(self, name: str, load: Callable[[], Scene]) -> int:
        """The slot holding house ``name``, loading it with ``load()`` into a free slot when it
        is not resident; counts one holder.

        Raises:
          PoolFullError: no free slot.
          ValueError: the house's cell size is not the pool's.
          whatever ``load`` raises (the pool is unchanged then).
        """
        if name in self._by_name:
            k = self._by_name[name]
            self.residents[k].holders += 1
            return k
        free = [k for k, r in enumerate(self.residents) if r is None or r.holders == 0]
        if not free:
            raise PoolFullError(f"all {self.capacity} scene slots hold houses still needed")
        scene = load()
        if abs(scene.grid.cell_size - self.cell_size) > 1e-9:
            raise ValueError(f"scene {scene.name!r} has cell size {scene.grid.cell_size}, not "
                             f"{self.cell_size}")
        k = free[0]
        old = self.residents[k]
        if old is not None:
            del self._by_name[old.scene.name]
        self.residents[k] = _Resident(scene, holders=1)
        self._by_name[name] = k
        self._place(k, scene)
        self.loads += 1
        return k

    def release(self, index: int) -> None:
        """Drop one holder of slot ``index``; at none the slot is free for another house."""
        r = self.residents[index]
        if r is None or r.holders < 1:
            raise ValueError(f"ScenePool.release: slot {index} has no holder")
        r.holders -= 1

    def scene(self, index: int) -> Scene:
        """The house in slot ``index``."""
        return self.residents[index].scene

    def cache(self, index: int) -> dict:
        """A dict that lives as long as slot ``index``'s house stays resident."""
        return self.residents[index].cache

    @property
    def resident(self) -> int:
        """Slots holding a house that is still needed."""
        return sum(r is not None and r.holders > 0 for r in self.residents)

    # ------------------------------------------------------------------ arrays

    def _place(self, k: int, scene: Scene) -> None:
        """Write ``scene`` into slot ``k``, growing the pool's shape first if it does not fit."""
        need = (bucket(scene.grid.shape[0], self.step), bucket(scene.grid.shape[1], self.step))
        bands = scene.band_instance.shape[0]
        instances = bucket(len(scene.objects) + 1, _INSTANCE_STEP)
        if (self.shape is None or need[0] > self.shape[0] or need[1] > self.shape[1]
                or bands > self.bands or instances > self.instances):
            old = self.shape or (0, 0)
            self.shape = (max(need[0], old[0]), max(need[1], old[1]))
            self.bands, self.instances = max(bands, self.bands), max(instances, self.instances)
            self.shapes.append(self.shape)
            self._rebuild()
            return
        one = stack_host([scene], self.shape, bands=self.bands, instances=self.instances)
        self.arrays = self._write(self.arrays, np.int32(k), one)

    def _rebuild(self) -> None:
        """All slots at the pool's (new) shape: resident houses padded, free slots void."""
        scenes = [r.scene if r is not None else None for r in self.residents]
        stacked = stack_host(scenes, self.shape, bands=self.bands, instances=self.instances,
                             cell_size=self.cell_size)
        self.arrays = replicate(stacked, self.batch_size)
