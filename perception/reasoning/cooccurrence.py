"""A category co-occurrence prior from scene statistics, and the shipped one.

``P[a, b]`` is how strongly an object of category ``b`` indicates that the goal ``a`` is near: the
fraction of rooms containing ``b`` that also contain ``a``, smoothed towards ``a``'s base rate (the
fraction of all rooms containing ``a``) with ``smoothing`` pseudo-rooms::

    P[a, b] = (n[a, b] + smoothing * n[a] / R) / (n[b] + smoothing)

with ``n[a, b]`` the rooms holding both, ``n[b]`` those holding ``b`` and ``R`` all rooms. A
category never seen gives its column the base rates. The diagonal is 1 and the structure
categories (void, floor, wall, door) have zero rows and columns.

The shipped prior (``data/cooccurrence_procedural.json``, written by ``python -m eval.run.build_prior``)
comes from procedural houses with seeds from 1_000_000_000 on. Evaluation uses procedural seeds
0..999_999 and ProcTHOR houses, so the prior never sees an evaluation scene. The file keys the
matrix by category name, so it survives a reordering of the vocabulary; loading maps it by name.

Legend: ``C`` categories.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from eval.world.scenes.vocabulary import CATEGORIES, STRUCTURE

__all__ = ["PRIOR_PATH", "cooccurrence_matrix", "prior_json", "load_prior"]

PRIOR_PATH = Path(__file__).with_name("data") / "cooccurrence_procedural.json"


def cooccurrence_matrix(houses: Iterable[Sequence[tuple[str, int]]], smoothing: float = 1.0,
                        names: Sequence[str] = CATEGORIES) -> np.ndarray:
    """The smoothed room co-occurrence matrix (see the module docstring).

    Args:
      houses: per house, the ``(category name, room index)`` of each object; objects with a
        negative room index (not in a room) are left out.
      smoothing: pseudo-rooms towards the base rate, >= 0.
      names: the category vocabulary (rows and columns in this order).

    Returns:
      f32[C, C], values in [0, 1].

    Raises:
      ValueError: a category not in ``names``, negative ``smoothing`` or no room at all.
    """
    if smoothing < 0:
        raise ValueError(f"smoothing must be >= 0, got {smoothing}")
    index = {name: i for i, name in enumerate(names)}
    rooms = []
    for house in houses:
        per_room: dict[int, set[int]] = {}
        for name, room in house:
            if name not in index:
                raise ValueError(f"category {name!r} is not in the vocabulary")
            if room >= 0:
                per_room.setdefault(int(room), set()).add(index[name])
        rooms.extend(per_room.values())
    if not rooms:
        raise ValueError("no objects in a room: cannot count co-occurrences")
    present = np.zeros((len(rooms), len(names)), np.float64)  # [R, C]
    for r, cats in enumerate(rooms):
        present[r, list(cats)] = 1.0
    both = present.T @ present  # [C, C] n[a, b]
    count = present.sum(0)  # [C] n[b]
    base = count / len(rooms)  # [C] base rate of a
    denom = count[None, :] + smoothing
    matrix = np.divide(both + smoothing * base[:, None], denom,
                       out=np.zeros_like(both), where=denom > 0)
    np.fill_diagonal(matrix, 1.0)
    structure = [index[s] for s in STRUCTURE if s in index]
    matrix[structure, :] = 0.0
    matrix[:, structure] = 0.0
    return np.clip(matrix, 0.0, 1.0).astype(np.float32)


def prior_json(matrix: np.ndarray, metadata: dict, names: Sequence[str] = CATEGORIES,
               decimals: int = 4) -> dict:
    """The file form of a prior: ``metadata`` plus ``categories`` (names) and ``matrix`` (rows
    of ``decimals``-rounded values in that order, row = goal category)."""
    rows = np.round(np.asarray(matrix, np.float64), decimals).tolist()
    return {**metadata, "categories": list(names), "matrix": rows}


def load_prior(path: str | Path | None = None, names: Sequence[str] = CATEGORIES
               ) -> tuple[np.ndarray, dict]:
    """A prior file mapped by category name onto ``names``.

    Args:
      path: the JSON file; the shipped ``PRIOR_PATH`` by default.
      names: the vocabulary to map onto.

    Returns:
      ``(matrix f32[C, C], metadata)``: metadata is every key of the file but the matrix and
      its category list (``source``, ``seeds``, ``num_houses``, ...) plus ``path``.

    Raises:
      ValueError: the file's categories and ``names`` differ (the message names the missing and
        extra ones) or the matrix is not square over its categories.
    """
    path = Path(PRIOR_PATH if path is None else path)
    data = json.loads(path.read_text())
    stored = list(data["categories"])
    table = np.asarray(data["matrix"], np.float32)
    if table.shape != (len(stored), len(stored)):
        raise ValueError(f"{path}: matrix is {table.shape}, expected {len(stored)} x {len(stored)}")
    missing = [n for n in names if n not in stored]
    extra = [n for n in stored if n not in names]
    if missing or extra:
        raise ValueError(f"{path}: categories differ from the vocabulary; missing "
                         f"{missing or 'none'}, extra {extra or 'none'} (rebuild it with "
                         f"`python -m eval.run.build_prior`)")
    order = np.array([stored.index(n) for n in names])
    metadata = {k: v for k, v in data.items() if k not in ("categories", "matrix")}
    return table[np.ix_(order, order)], {**metadata, "path": str(path)}
