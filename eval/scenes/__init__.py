"""Scenes: the houses episodes run in.

A ``Scene`` holds a house as vectors (rooms, walls, doors, upright object boxes) and as the 2.5D
rasters the renderer, simulator and episode sampler read. ``vocabulary`` names the categories.
"""

from . import vocabulary
from ._scene import Door, Room, Scene, SceneObject, Wall, centred_grid, fit_grid

__all__ = ["Door", "Room", "Scene", "SceneObject", "Wall", "centred_grid", "fit_grid", "vocabulary"]
