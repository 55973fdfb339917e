"""Scoring a GSSL against the scene it was built in (evaluation only: perception never reads this).

An object counts as *seen* when it covers at least ``min_pixels`` pixels in at least ``min_frames``
frames of the stage; an entity *matches* an object of its label when their centres are within
half the object's longer side plus ``tolerance`` metres on the floor plane.

Legend: ``T`` frames, ``h, w`` image, ``E`` entities.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from eval.world.scenes import Scene
from eval.world.scenes.vocabulary import CATEGORIES

__all__ = ["seen_objects", "entity_matches", "precision_recall"]


def seen_objects(scene: Scene, instance: np.ndarray, min_pixels: int = 60,
                 min_frames: int = 3) -> list[int]:
    """Instance ids (1 + object index) seen in enough frames of ``instance`` i64[T, h, w]."""
    ids = np.unique(instance)
    flat = instance.reshape(len(instance), -1)
    return [int(k) for k in ids if k > 0 and ((flat == k).sum(1) >= min_pixels).sum() >= min_frames]


def _near(scene: Scene, centre: np.ndarray, k: int, tolerance: float) -> bool:
    obj = scene.objects[k - 1]
    return float(np.hypot(*(centre[:2] - np.asarray(obj.center[:2])))) < 0.5 * max(obj.size[:2]) + tolerance


def entity_matches(scene: Scene, centres: np.ndarray, labels: np.ndarray,
                   tolerance: float = 0.3) -> list[list[int]]:
    """For each entity (centre f32[E, 3], label i64[E]), the instance ids of its label it matches."""
    out = []
    for c, lab in zip(centres, labels):
        same = [k + 1 for k, o in enumerate(scene.objects) if o.category == CATEGORIES[int(lab)]]
        out.append([k for k in same if _near(scene, c, k, tolerance)])
    return out


def precision_recall(records: list[tuple[Scene, list[int], np.ndarray, np.ndarray]],
                     tolerance: float = 0.3) -> dict[str, dict[str, float]]:
    """Per-category precision and recall over episodes.

    Args:
      records: per episode (scene, seen instance ids, confirmed entity centres f32[E, 3], labels
        i64[E]).

    Returns:
      ``{category: {"precision", "recall", "entities", "objects"}}``; precision is NaN for a
      category with no entity, recall NaN for one with no seen object.
    """
    tp_entities, entities, found, objects = Counter(), Counter(), Counter(), Counter()
    for scene, seen, centres, labels in records:
        matches = entity_matches(scene, centres, labels, tolerance)
        for lab, m in zip(labels, matches):
            name = CATEGORIES[int(lab)]
            entities[name] += 1
            tp_entities[name] += bool(m)
        matched = {k for m in matches for k in m}
        for k in seen:
            name = scene.objects[k - 1].category
            objects[name] += 1
            found[name] += k in matched
    names = sorted(set(entities) | set(objects), key=CATEGORIES.index)
    return {n: {"precision": tp_entities[n] / entities[n] if entities[n] else float("nan"),
                "recall": found[n] / objects[n] if objects[n] else float("nan"),
                "entities": entities[n], "objects": objects[n]} for n in names}
