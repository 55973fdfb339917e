"""Habitat ObjectNav episode files (habitat-lab's ``ObjectNav-v1`` dataset schema, ``*.json.gz``).

Schema written and read: a top-level ``episodes`` list, each with ``episode_id``, ``scene_id``,
``start_position`` [x, y, z], ``start_rotation`` quaternion [x, y, z, w], ``object_category`` and
``info`` {``geodesic_distance``, ``euclidean_distance``, ``closest_goal_object_id``}; and
``goals_by_category`` mapping ``"<basename(scene_id)>_<category>"`` to goals, each with
``object_id``, ``object_category``, ``position`` and ``view_points``: [{``agent_state``:
{``position``, ``rotation``}, ``iou``}]. The writer adds ``category_to_task_category_id`` and
``category_to_scene_annotation_category_id``, which habitat-lab's loader requires.

Frames. Habitat is y-up and an agent faces its local -z. The project frame has x, y on the floor
and z up: ``x = hx``, ``y = -hz``, ``z = hy`` (right-handed both; Habitat's +y is the project's
+z, so a rotation about one is the same rotation about the other).

Yaw. A rotation by ``theta`` about +y is the quaternion ``[0, sin(theta/2), 0, cos(theta/2)]`` and
turns the forward vector (0, 0, -1) into (-sin theta, 0, -cos theta): in the project frame
(x, y) = (-sin theta, cos theta) = (cos(theta + pi/2), sin(theta + pi/2)). Hence
``yaw = theta + pi/2``: theta = 0 faces project +y (yaw pi/2), theta = pi/2 faces -x (yaw pi).
Reading takes the heading of the rotated forward vector, so any unit quaternion works, tilted or
not.

Not written: view point ``iou`` (no visibility is computed; written as null), shortest paths,
rooms. Floor heights: start and view point heights are ``floor_height`` (Habitat's y), object
centres ``floor_height + z``.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from eval.world.episodes import Episode, GoalSet
from eval.world.scenes.vocabulary import CATEGORIES, category_id

__all__ = [
    "to_habitat_position",
    "from_habitat_position",
    "yaw_to_quaternion",
    "quaternion_to_yaw",
    "goals_key",
    "write_objectnav",
    "read_objectnav",
    "read_episodes",
]


def to_habitat_position(xy: Sequence[float], z: float = 0.0) -> list[float]:
    """Project (x, y) at height ``z`` to Habitat [x, y, z] = [x, z, -y]."""
    return [float(xy[0]), float(z), -float(xy[1])]


def from_habitat_position(p: Sequence[float]) -> tuple[float, float, float]:
    """Habitat [x, y, z] to project (x, y, z) = (x, -z, y)."""
    return float(p[0]), -float(p[2]), float(p[1])


def _wrap(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def yaw_to_quaternion(yaw: float) -> list[float]:
    """Project yaw (CCW from +x) to Habitat's [x, y, z, w] rotation about +y by ``yaw - pi/2``."""
    theta = yaw - 0.5 * math.pi
    return [0.0, math.sin(0.5 * theta), 0.0, math.cos(0.5 * theta)]


def quaternion_to_yaw(q: Sequence[float]) -> float:
    """Habitat [x, y, z, w] to the project yaw in [-pi, pi) of the agent's forward direction.

    Raises:
      ValueError: ``q`` is not four finite numbers of non-zero norm, or it points the forward
        vector straight up or down (no heading).
    """
    x, y, z, w = (float(v) for v in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not (math.isfinite(norm) and norm > 0):
        raise ValueError(f"not a rotation quaternion: {list(q)}")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    # forward = -(third column of the rotation matrix), in Habitat axes
    fx = -2.0 * (x * z + w * y)
    fz = -(1.0 - 2.0 * (x * x + y * y))
    if math.hypot(fx, fz) < 1e-9:
        raise ValueError(f"quaternion {list(q)} points the agent straight up or down")
    return _wrap(math.atan2(-fz, fx))  # project (x, y) = (fx, -fz)


def goals_key(scene_id: str, category: str) -> str:
    """habitat-lab's ``ObjectGoalNavEpisode.goals_key``: ``"<basename(scene_id)>_<category>"``."""
    return f"{os.path.basename(scene_id)}_{category}"


# ---------------------------------------------------------------------------------- writing


def _goal_entries(goals: GoalSet, floor_height: float) -> list[dict]:
    """The Habitat goal dicts of ``goals``, one per instance, view points facing its centre."""
    out = []
    for k, gid in enumerate(goals.instance_ids):
        cx, cy, cz = (float(v) for v in goals.centers[k])
        views = []
        for vx, vy in goals.view_points[goals.view_instance == gid].astype(float):
            yaw = math.atan2(cy - vy, cx - vx)
            views.append({"agent_state": {"position": to_habitat_position((vx, vy), floor_height),
                                          "rotation": yaw_to_quaternion(yaw)},
                          "iou": None})
        out.append({
            "object_id": int(gid),
            "object_name": f"{goals.category}_{int(gid)}",
            "object_category": goals.category,
            "position": to_habitat_position((cx, cy), floor_height + cz),
            "radius": None,
            "room_id": None,
            "room_name": None,
            "view_points": views,
        })
    return out


def write_objectnav(path, episodes: Sequence[Episode], goals: Iterable[GoalSet], *,
                    floor_height: float = 0.0) -> Path:
    """Write ``episodes`` and their ``goals`` as a Habitat ObjectNav dataset file.

    The file is gzipped when ``path`` ends in ``.gz`` (with a zero timestamp, so equal inputs give
    equal bytes). Goals are written per instance in ``instance_ids`` order, each with its view
    points (``view_instance``) in their order, so reading gives ``GoalSet`` arrays back as they were
    for goal sets made by ``eval.world.episodes.goal_set``.

    Raises:
      ValueError: an episode whose (scene, category) has no goal set; two goal sets with one key.
    """
    by_key: dict[str, GoalSet] = {}
    for g in goals:
        key = goals_key(g.scene_id, g.category)
        if key in by_key:
            raise ValueError(f"two goal sets for {key!r}")
        by_key[key] = g
    cats = {e.object_category for e in episodes} | {g.category for g in by_key.values()}
    for k, e in enumerate(episodes):
        if goals_key(e.scene_id, e.object_category) not in by_key:
            raise ValueError(f"episode {k} ({e.episode_id!r}): no goal set for scene "
                             f"{e.scene_id!r}, category {e.object_category!r}")
    ordered = [c for c in CATEGORIES if c in cats]
    data = {
        "episodes": [{
            "episode_id": e.episode_id,
            "scene_id": e.scene_id,
            "start_position": to_habitat_position(e.start_position, floor_height),
            "start_rotation": yaw_to_quaternion(e.start_yaw),
            "object_category": e.object_category,
            "info": {"geodesic_distance": float(e.geodesic_distance),
                     "euclidean_distance": float(e.euclidean_distance),
                     "closest_goal_object_id": int(e.closest_goal_id)},
            "goals": [],
            "start_room": None,
            "shortest_paths": None,
        } for e in episodes],
        "goals_by_category": {key: _goal_entries(g, floor_height) for key, g in by_key.items()},
        "category_to_task_category_id": {c: i for i, c in enumerate(ordered)},
        "category_to_scene_annotation_category_id": {c: category_id(c) for c in ordered},
    }
    path = Path(path)
    text = json.dumps(data).encode()
    if path.name.endswith(".gz"):
        with open(path, "wb") as fh, gzip.GzipFile(fileobj=fh, mode="wb", mtime=0) as gz:
            gz.write(text)
    else:
        path.write_bytes(text)
    return path


# ---------------------------------------------------------------------------------- reading


class _Reader:
    """Key lookups that fail with the file and the place in it."""

    def __init__(self, path: Path):
        self.path = path

    def need(self, d, key: str, where: str):
        if not isinstance(d, dict):
            raise ValueError(f"{self.path}: {where}: expected an object, got {type(d).__name__}")
        if key not in d:
            raise ValueError(f"{self.path}: {where}: missing key {key!r}")
        return d[key]

    def number(self, d, key: str, where: str) -> float:
        v = self.need(d, key, where)
        try:
            out = float(v)
        except (TypeError, ValueError):
            out = math.nan
        if not math.isfinite(out):  # NaN and Infinity included, which json reads
            raise ValueError(f"{self.path}: {where}: {key} must be a finite number, got {v!r}")
        return out

    def vector(self, d, key: str, where: str, n: int) -> list[float]:
        v = self.need(d, key, where)
        try:
            out = [float(a) for a in v]
        except (TypeError, ValueError):
            out = []
        if len(out) != n or not all(math.isfinite(a) for a in out):
            raise ValueError(f"{self.path}: {where}: {key} must be {n} finite numbers, got {v!r}")
        return out


def _load_json(path: Path) -> dict:
    raw = path.read_bytes()
    try:
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        data = json.loads(raw)
    except (OSError, EOFError, ValueError) as err:
        raise ValueError(f"{path}: not a (gzipped) JSON episode file: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the top level must be an object, got {type(data).__name__}")
    return data


def _read_episode(r: _Reader, ep, k: int) -> Episode:
    where = f"episodes[{k}]"
    for key in ("episode_id", "scene_id"):
        r.need(ep, key, where)
    if "object_category" not in ep and isinstance(ep.get("goals"), list) and ep["goals"]:
        category = r.need(ep["goals"][0], "object_category", f"{where}.goals[0]")  # older files
    else:
        category = r.need(ep, "object_category", where)
    x, y, _ = from_habitat_position(r.vector(ep, "start_position", where, 3))
    info = r.need(ep, "info", where)
    try:
        yaw = quaternion_to_yaw(r.vector(ep, "start_rotation", where, 4))
    except ValueError as err:
        raise ValueError(f"{r.path}: {where}: start_rotation: {err}") from None
    return Episode(
        episode_id=str(ep["episode_id"]),
        scene_id=str(ep["scene_id"]),
        start_position=(x, y),
        start_yaw=yaw,
        object_category=str(category),
        geodesic_distance=r.number(info, "geodesic_distance", f"{where}.info"),
        euclidean_distance=(r.number(info, "euclidean_distance", f"{where}.info")
                            if info.get("euclidean_distance") is not None else math.nan),
        closest_goal_id=int(r.number(info, "closest_goal_object_id", f"{where}.info")
                            if info.get("closest_goal_object_id") is not None else 0),
    )


def _read_goals(r: _Reader, entries, key: str, scene_id: str, category: str,
                floor_height: float) -> GoalSet:
    ids, centers, points, owners = [], [], [], []
    for g, goal in enumerate(entries):
        where = f"goals_by_category[{key!r}][{g}]"
        raw_id = r.need(goal, "object_id", where)
        try:
            gid = int(raw_id)
        except (TypeError, ValueError):
            raise ValueError(f"{r.path}: {where}: object_id must be an integer, "
                             f"got {raw_id!r}") from None
        x, y, z = from_habitat_position(r.vector(goal, "position", where, 3))
        ids.append(gid)
        centers.append((x, y, z - floor_height))
        for v, view in enumerate(r.need(goal, "view_points", where) or []):
            state = r.need(view, "agent_state", f"{where}.view_points[{v}]")
            px, py, _ = from_habitat_position(
                r.vector(state, "position", f"{where}.view_points[{v}].agent_state", 3))
            points.append((px, py))
            owners.append(gid)
    return GoalSet(
        scene_id=scene_id,
        category=category,
        instance_ids=tuple(ids),
        centers=np.array(centers, np.float32).reshape(-1, 3),
        view_points=np.array(points, np.float32).reshape(-1, 2),
        view_instance=np.array(owners, np.int32),
    )


def read_objectnav(path, *, floor_height: float = 0.0) -> tuple[list[Episode], dict[str, GoalSet]]:
    """Read a Habitat ObjectNav dataset file (gzipped or plain JSON).

    Files without ``goals_by_category`` (goals inline in each episode, as habitat-lab's older
    datasets) are read from the episodes' ``goals``; an episode without ``object_category`` then
    takes its first goal's, as habitat-lab does. A goal set's ``scene_id`` is that of the
    episodes that use it, else its key less the ``_<category>`` suffix.

    Returns:
      (episodes, goal sets keyed by :func:`goals_key`).

    Raises:
      ValueError: unreadable JSON, or a missing or malformed field: the message names the file,
        the episode index (or goal key and index) and the key.
    """
    path = Path(path)
    r = _Reader(path)
    data = _load_json(path)
    raw_eps = r.need(data, "episodes", "the top level")
    if not isinstance(raw_eps, list):
        raise ValueError(f"{path}: episodes must be a list")
    episodes = [_read_episode(r, ep, k) for k, ep in enumerate(raw_eps)]
    scene_of = {goals_key(e.scene_id, e.object_category): (e.scene_id, e.object_category)
                for e in episodes}
    if "goals_by_category" in data:
        table = data["goals_by_category"]
        if not isinstance(table, dict):
            raise ValueError(f"{path}: goals_by_category must be an object")
    else:
        table = {}
        for k, (ep, e) in enumerate(zip(raw_eps, episodes)):
            table.setdefault(goals_key(e.scene_id, e.object_category),
                             r.need(ep, "goals", f"episodes[{k}]"))
    for k, e in enumerate(episodes):
        if goals_key(e.scene_id, e.object_category) not in table:
            raise ValueError(f"{path}: episodes[{k}]: no goals_by_category entry "
                             f"{goals_key(e.scene_id, e.object_category)!r}")
    goals = {}
    for key, entries in table.items():
        if key in scene_of:
            scene_id, category = scene_of[key]
        elif entries:
            category = str(r.need(entries[0], "object_category", f"goals_by_category[{key!r}][0]"))
            scene_id = key[: -len(category) - 1] if key.endswith("_" + category) else key
        else:
            continue  # an empty goal list no episode uses says nothing
        goals[key] = _read_goals(r, entries, key, scene_id, category, floor_height)
    return episodes, goals


def read_episodes(path) -> list[Episode]:
    """The episodes of a Habitat ObjectNav file, or of every ``*.json.gz`` / ``*.json`` file in a
    folder (habitat-lab's per-scene ``content/`` layout), in file name order.

    Raises:
      FileNotFoundError: no such file or folder, or a folder without episode files.
      ValueError: as :func:`read_objectnav`, naming the file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--episodes-file {str(path)!r}: no such file or folder")
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file()
                       and p.name.endswith((".json.gz", ".json")))
        if not files:
            raise FileNotFoundError(f"--episodes-file {str(path)!r}: no .json.gz episode files")
    else:
        files = [path]
    return [ep for f in files for ep in read_objectnav(f)[0]]
