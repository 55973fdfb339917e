"""Scenes: the houses episodes run in.

A ``Scene`` holds a house as vectors (rooms, walls, doors, upright object boxes) and as the 2.5D
rasters the renderer, simulator and episode sampler read. ``vocabulary`` names the categories.

The Scene names load on first use, so ``eval.world.scenes.vocabulary`` can be read by code that does not
want JAX imported (the torch perception front-end).
"""

import importlib

from . import vocabulary

__all__ = ["Door", "Room", "Scene", "SceneObject", "Wall", "centred_grid", "fit_grid", "vocabulary"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("._scene", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
