"""The GSSL as the JSON list of the paper's Fig. GSSL, for language reasoning backends.

One record per confirmed entity of an episode, in slot order::

    {"id": "node_12", "caption": "cabinet", "position": "to the back-left, 2.99m away",
     "explore": false, "exploration_score": 0.4, "cls_type": "node"}

``id`` is the kind's name and the entity's slot (what a backend's reply names, read back with
:func:`parse_id`); ``caption`` the majority label; ``position`` the direction and distance of the
box centre from the agent, in one of eight 45-degree sectors about the agent's heading (as the
authors' release words them: "directly in front", "to the front-left", ..., "directly behind");
``explore`` whether the entity was visited; ``exploration_score`` the alpha, 2 decimals, null while
not yet scored; ``cls_type`` "main", "sub" or "node" (suppressed misdetections: "rejected", with
the suppressed score).
"""

from __future__ import annotations

import math
from typing import Sequence

from eval.world.scenes.vocabulary import CATEGORIES

from .gssl import CLS_TYPES, GSSL, MIN_FRAMES, confirmed

__all__ = ["SECTORS", "position_phrase", "gssl_json", "parse_id"]

# counter-clockwise from the heading, each 45 degrees wide and centred on its direction
SECTORS = ("directly in front", "to the front-left", "to the left", "to the back-left",
           "directly behind", "to the back-right", "to the right", "to the front-right")


def position_phrase(dx: float, dy: float, heading: float) -> str:
    """Where the world offset ``(dx, dy)`` (metres) lies for an agent facing ``heading`` (radians
    counter-clockwise from +x), e.g. "to the back-left, 2.99m away"."""
    bearing = math.atan2(dy, dx) - heading
    sector = math.floor((bearing + math.pi / 8) / (math.pi / 4)) % 8
    return f"{SECTORS[sector]}, {math.hypot(dx, dy):.2f}m away"


def gssl_json(gssl: GSSL, episode: int, pose, names: Sequence[str] = CATEGORIES, *,
              min_frames: int = MIN_FRAMES, suppressed_score: float = 0.0) -> list[dict]:
    """The confirmed entities of one episode as the paper's GSSL records.

    Args:
      gssl: the list (B episodes).
      episode: which episode.
      pose: the agent's ``(x, y, yaw)``, metres and radians counter-clockwise from +x.
      names: the category names by id (the vocabulary's by default).
      min_frames: distinct frames that confirm an entity.
      suppressed_score: the exploration score shown for suppressed entities.

    Returns:
      A list of dicts, ready for ``json.dumps``.
    """
    x, y, heading = (float(v) for v in pose)
    keep = confirmed(gssl, min_frames)[episode]
    label = gssl.label[episode]
    records = []
    for n in keep.nonzero().flatten().tolist():
        suppressed = bool(gssl.suppressed[episode, n])
        score = suppressed_score if suppressed else float(gssl.score[episode, n])
        kind = CLS_TYPES[int(gssl.kind[episode, n])]
        cx, cy = (float(v) for v in gssl.center[episode, n, :2])
        records.append({
            "id": f"{kind}_{n}",
            "caption": names[int(label[n])],
            "position": position_phrase(cx - x, cy - y, heading),
            "explore": bool(gssl.explored[episode, n]),
            "exploration_score": None if math.isnan(score) else round(score, 2),
            "cls_type": "rejected" if suppressed else kind,
        })
    return records


def parse_id(entity_id: str) -> int:
    """The slot named by a record's ``id`` ("node_12" -> 12).

    Raises:
      ValueError: the id is not ``<kind>_<slot>``.
    """
    kind, _, slot = entity_id.rpartition("_")
    if kind not in CLS_TYPES or not slot.isdigit():
        raise ValueError(f"not a GSSL id: {entity_id!r} (expected e.g. 'node_12', kinds "
                         f"{', '.join(CLS_TYPES)})")
    return int(slot)
