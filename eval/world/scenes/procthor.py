"""ProcTHOR houses as ``Scene``s.

A ProcTHOR house (AI2-THOR 5 JSON: ``rooms``, ``walls``, ``doors``, ``windows``, ``objects``; see
``shared/scenes/procthor/SOURCES.md``) is read into the vector description of a ``Scene`` and
rasterised by ``Scene.build``.

Frame: ProcTHOR is y-up (Unity, left-handed). Project x = ProcTHOR x, project y = ProcTHOR z,
project z = ProcTHOR y, which makes the project frame right-handed. A Unity rotation of ``t``
degrees about y turns the floor plane clockwise seen from above, so an object's yaw (counter-clockwise
from +x) is ``-radians(rotation.y)``.

Mapping:
  - rooms: ``rooms[k]`` becomes ``Room(k, roomType lower-cased, floorPolygon)``, ``LivingRoom``
    named ``living_room``; ``room_ids`` gives the ProcTHOR room id -> ``k`` mapping.
  - walls: ProcTHOR lists each physical wall once per room it bounds (and once more as
    ``wall|exterior|...`` on the outside); they are merged into one ``Wall`` per base segment,
    whichever way it runs. Walls marked ``"empty": true`` are open connections and give no wall.
    Walls are planes in ProcTHOR; they get ``WALL_THICKNESS``.
  - doors: the opening spans ``holePolygon[0].x .. holePolygon[1].x`` along ``wall0``'s base from
    its first base corner, up to ``holePolygon[1].y``. Windows do not cut walls.
  - objects: each top-level object, followed by its ``children`` (small things resting on it,
    whose ``parent`` is the top-level object's instance id), as upright boxes sized by the asset
    database's boundingBox. Objects tilted about x or z get the upright box bounding their
    rotated box, keeping the yaw from rotation.y.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import re
from pathlib import Path

import numpy as np

from mvpnav_jax import GridSpec

from ._raster import _inside_even_odd
from ._scene import Door, Room, Scene, SceneObject, Wall, centred_grid
from .vocabulary import procthor_category

__all__ = [
    "WALL_THICKNESS",
    "SceneFormatError",
    "BadHouse",
    "load_asset_db",
    "load_houses",
    "room_ids",
    "house_to_scene",
    "load_procthor",
]

WALL_THICKNESS = 0.1
_HOUSE_SUFFIXES = (".jsonl.gz", ".jsonl", ".json")
_ROOM_TYPES = {"livingroom": "living_room"}


class SceneFormatError(ValueError):
    """Malformed house or asset data; the message names the file, the house and the field."""


@dataclasses.dataclass(frozen=True)
class BadHouse:
    """A house ``load_procthor(..., skip_bad=True)`` left out: its ``source`` file, the ``house``
    name (the file's stem when the file itself could not be read) and the ``error`` message."""

    source: str
    house: str
    error: str


@dataclasses.dataclass(frozen=True)
class _Where:
    """Reads fields of one house and words errors as ``<source>: house '<name>': <what>``."""

    source: str
    house: str

    def error(self, what: str) -> SceneFormatError:
        return SceneFormatError(f"{self.source}: house {self.house!r}: {what}")

    def field(self, d, key: str, where: str, default=...):
        """``d[key]``; ``default`` if given and the key is absent."""
        if not isinstance(d, dict):
            raise self.error(f"{where} is not a JSON object")
        if key in d:
            return d[key]
        if default is not ...:
            return default
        raise self.error(f"{where} has no {key!r}")

    def items(self, d, key: str, where: str, default=...) -> list:
        """``d[key]``, which must be a list."""
        value = self.field(d, key, where, default)
        if not isinstance(value, list):
            raise self.error(f"{where}.{key} is not a list")
        return value

    def number(self, d, key: str, where: str) -> float:
        value = self.field(d, key, where)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(f"{where}.{key} is not a number: {value!r}")
        if not math.isfinite(value):  # JSON's NaN and Infinity, which Python's json reads
            raise self.error(f"{where}.{key} is not a finite number: {value!r}")
        return float(value)

    def points(self, d, key: str, where: str, axes: str) -> np.ndarray:
        """float[N, len(axes)]: the ``axes`` coordinates of the point list ``d[key]``."""
        pts = self.items(d, key, where)
        return np.array([[self.number(p, a, f"{where}.{key}[{k}]") for a in axes]
                         for k, p in enumerate(pts)], float).reshape(len(pts), len(axes))


# ------------------------------------------------------------------------------ reading files


def load_asset_db(path) -> dict[str, dict]:
    """Read a ProcTHOR asset database (objectType -> list of assets).

    Returns:
      assetId -> {"objectType": str, "boundingBox": {"x", "y", "z"}}, sizes in metres (y is up).

    Raises:
      SceneFormatError: malformed JSON or an asset without ``assetId`` or ``boundingBox``.
    """
    path = Path(path)
    db = _read_json(path)
    if not isinstance(db, dict):
        raise SceneFormatError(f"{path}: expected objectType -> list of assets")
    out = {}
    for object_type, assets in db.items():
        for k, asset in enumerate(assets):
            missing = [key for key in ("assetId", "boundingBox") if key not in asset]
            if missing:
                raise SceneFormatError(f"{path}: {object_type}[{k}] has no {missing[0]!r}")
            out[asset["assetId"]] = {"objectType": asset.get("objectType", object_type),
                                     "boundingBox": dict(asset["boundingBox"])}
    return out


def _read_json(path: Path, text: str | None = None, line: int = 0):
    """Parse ``text`` (default: the whole file), which starts after ``line`` lines of ``path``;
    errors name the file and the line."""
    try:
        return json.loads(path.read_text() if text is None else text)
    except json.JSONDecodeError as err:
        raise SceneFormatError(f"{path}: line {line + err.lineno}: malformed JSON: {err.msg}") from err


def _stem(path: Path) -> str:
    for suffix in _HOUSE_SUFFIXES:
        if path.name.endswith(suffix):
            return path.name[: -len(suffix)]
    return path.stem


def _natural_key(path: Path):
    """Sort key putting house_2 before house_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _house_files(path: Path) -> list[Path]:
    """``path`` itself, or the house files in a folder in natural name order."""
    if not path.is_dir():
        return [path]
    files = [p for p in path.iterdir() if p.is_file() and p.name.endswith(_HOUSE_SUFFIXES)]
    return sorted(files, key=_natural_key)


def load_houses(path) -> list[tuple[str, dict]]:
    """Read ProcTHOR houses without interpreting them.

    Args:
      path: a ``.json`` holding one house or a list of houses, a ``.jsonl`` or ``.jsonl.gz`` (one
        house per line), or a folder of such files (natural name order: house_2 before house_10).

    Returns:
      [(name, house dict)]: a one-house file is named by its stem (``house_0``), the k-th house of
      a list or lines file ``stem[k]`` (``hallway_houses[3]``).

    Raises:
      SceneFormatError: malformed JSON (naming the file and line), or a file holding neither a
        house nor a list.
    """
    return [item for f in _house_files(Path(path)) for item in _load_file(f)]


def _load_file(path: Path) -> list[tuple[str, dict]]:
    stem = _stem(path)
    if path.name.endswith((".jsonl", ".jsonl.gz")):
        opener = gzip.open if path.name.endswith(".gz") else open
        try:
            with opener(path, "rt") as f:
                lines = f.readlines()
        except (OSError, EOFError, UnicodeDecodeError) as err:
            raise SceneFormatError(f"{path}: unreadable: {err}") from err
        houses = [_read_json(path, ln, k) for k, ln in enumerate(lines) if ln.strip()]
        return [(f"{stem}[{k}]", h) for k, h in enumerate(houses)]
    data = _read_json(path)
    if isinstance(data, list):
        return [(f"{stem}[{k}]", h) for k, h in enumerate(data)]
    if isinstance(data, dict):
        return [(stem, data)]
    raise SceneFormatError(f"{path}: expected a house or a list of houses, got {type(data).__name__}")


# ------------------------------------------------------------------------------ rooms and walls


def _rooms(house: dict, w: _Where) -> tuple[list[Room], dict[str, int]]:
    """Rooms with polygons float[K, 2] (project x, y), and ProcTHOR room id -> Room.id."""
    entries = w.items(house, "rooms", "the house")
    if not entries:
        raise w.error("has no rooms")
    rooms, ids = [], {}
    for k, r in enumerate(entries):
        where = f"rooms[{k}]"
        ids[str(w.field(r, "id", where))] = k
        kind = str(w.field(r, "roomType", where)).lower()
        polygon = w.points(r, "floorPolygon", where, "xz")
        if len(polygon) < 3:
            raise w.error(f"{where}.floorPolygon has {len(polygon)} points, a floor needs 3")
        rooms.append(Room(k, _ROOM_TYPES.get(kind, kind), polygon))
    return rooms, ids


def room_ids(house: dict, *, name: str = "house", source: str = "<dict>") -> dict[str, int]:
    """ProcTHOR room id (``"room|4"``) -> the ``Room.id`` ``house_to_scene`` gives it (its index)."""
    return _rooms(house, _Where(source, name))[1]


def _wall_base(wall: dict, where: str, w: _Where) -> tuple[np.ndarray, np.ndarray, float]:
    """The wall's base (its two polygon corners at y = 0, in polygon order) and its height.

    Returns:
      (a, b, height): float[2], float[2] (project x, y), metres. Door openings are measured from
      ``a``.
    """
    corners = w.points(wall, "polygon", where, "xzy")
    base = corners[np.abs(corners[:, 2]) < 1e-6, :2]
    if len(base) != 2:
        raise w.error(f"{where}.polygon has {len(base)} corners at y = 0, a wall needs 2")
    return base[0], base[1], float(corners[:, 2].max())


def _walls(house: dict, w: _Where) -> tuple[tuple[Wall, ...], dict[str, tuple]]:
    """One ``Wall`` per solid base segment, and wall id -> ``_wall_base`` for every listed wall.

    A segment is solid if any of its copies is not ``empty``; merged copies keep the greatest
    height.
    """
    bases, solid = {}, {}
    for k, wall in enumerate(w.items(house, "walls", "the house")):
        where = f"walls[{k}]"
        a, b, height = _wall_base(wall, where, w)
        bases[str(w.field(wall, "id", where))] = (a, b, height)
        if w.field(wall, "empty", where, False):
            continue
        key = tuple(sorted((tuple(np.round(a, 3)), tuple(np.round(b, 3)))))  # mm, either direction
        if key not in solid or height > solid[key].height:
            solid[key] = Wall(tuple(map(float, a)), tuple(map(float, b)), WALL_THICKNESS, height)
    return tuple(solid.values()), bases


def _doors(house: dict, bases: dict, ids: dict[str, int], w: _Where) -> tuple[Door, ...]:
    """Door openings on their ``wall0``'s base line; ``rooms`` (room0, room1) as Room ids.

    ProcTHOR gives a door to the outside the same room0 and room1 (its wall1 is exterior); the
    second room is then -1.
    """
    doors = []
    for k, door in enumerate(w.items(house, "doors", "the house")):
        where = f"doors[{k}]"
        wall0 = w.field(door, "wall0", where)
        if wall0 not in bases:
            raise w.error(f"{where} ({door.get('id')!r}) is in unknown wall {wall0!r}")
        a, b, _ = bases[wall0]
        hole = w.items(door, "holePolygon", where)
        if len(hole) < 2:
            raise w.error(f"{where}.holePolygon has {len(hole)} points, needs 2")
        s0, s1 = sorted(w.number(hole[i], "x", f"{where}.holePolygon[{i}]") for i in (0, 1))
        top = w.number(hole[1], "y", f"{where}.holePolygon[1]")
        u = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
        rooms = [_room_of_door(door, key, ids, where, w) for key in ("room0", "room1")]
        if rooms[0] == rooms[1]:
            rooms[1] = -1
        doors.append(Door(tuple(map(float, a + s0 * u)), tuple(map(float, a + s1 * u)), top,
                          (rooms[0], rooms[1])))
    return tuple(doors)


def _room_of_door(door: dict, key: str, ids: dict[str, int], where: str, w: _Where) -> int:
    room = w.field(door, key, where, None)
    if room is None:
        return -1
    if room not in ids:
        raise w.error(f"{where}.{key} {room!r} is not one of the house's rooms")
    return ids[room]


# ------------------------------------------------------------------------------ objects


def _euler_matrix(rotation: dict) -> np.ndarray:
    """Unity rotation matrix for Euler angles in degrees (applied z, then x, then y).

    Returns:
      float[3, 3] acting on column vectors (x, y, z). For a pure y rotation by t degrees,
      x' = x cos t + z sin t, z' = -x sin t + z cos t: clockwise seen from above (+y) in the x-z
      plane drawn with x to the right and z up.
    """
    ax, ay, az = (np.radians(rotation[k]) for k in ("x", "y", "z"))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return ry @ rx @ rz


def _upright_box(size: np.ndarray, rotation: dict) -> tuple[tuple[float, float, float], float]:
    """The upright box bounding a ProcTHOR box rotated by ``rotation``.

    Args:
      size: float[3], the asset boundingBox (x, y, z) in ProcTHOR axes.
      rotation: Unity Euler degrees {x, y, z}.

    Returns:
      ((sx, sy, sz), yaw): the box's extent along its own project x and y axes and its height;
      yaw in radians, counter-clockwise, from rotation.y. For a y-only rotation the size is
      (size.x, size.z, size.y) exactly.
    """
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
    corners = (signs * (0.5 * size)) @ _euler_matrix(rotation).T  # float[8, 3], ProcTHOR axes
    yaw = -np.radians(rotation["y"])
    c, s = np.cos(yaw), np.sin(yaw)
    # the corners' project (x, y) = ProcTHOR (x, z), turned into the box's yawed frame
    local = corners[:, [0, 2]] @ np.array([[c, -s], [s, c]])
    sx, sy = 2 * np.abs(local).max(0)
    sz = 2 * np.abs(corners[:, 1]).max()
    return (float(sx), float(sy), float(sz)), float(yaw)


def _scene_object(obj: dict, asset_db: dict, rooms: list[Room], parent: int, where: str,
                  w: _Where) -> SceneObject:
    """One object; its box is centred on ``position``."""
    asset = asset_db[w.field(obj, "assetId", where)]
    pos = w.field(obj, "position", where)
    x, y, z = (w.number(pos, a, f"{where}.position") for a in "xyz")
    rot = w.field(obj, "rotation", where)
    rotation = {a: w.number(rot, a, f"{where}.rotation") for a in "xyz"}
    bb = asset["boundingBox"]
    size, yaw = _upright_box(np.array([bb["x"], bb["y"], bb["z"]], float), rotation)
    return SceneObject(procthor_category(asset["objectType"]), (x, z, y), size, yaw,
                       _room_at(rooms, x, z), parent, str(w.field(obj, "id", where)))


def _room_at(rooms: list[Room], x: float, y: float) -> int:
    """Id of the first room whose polygon contains (x, y), -1 if none."""
    at = (np.array([x]), np.array([y]))
    return next((r.id for r in rooms if _inside_even_odd(r.polygon, *at)[0]), -1)


def _objects(house: dict, asset_db: dict, rooms: list[Room], skip_unknown: bool,
             w: _Where) -> tuple[SceneObject, ...]:
    """Top-level objects, each followed by its children (``parent`` = its instance id).

    An object with an unknown asset is left out with ``skip_unknown``; its children are kept,
    with parent 0.
    """
    out: list[SceneObject] = []

    def add(obj, parent, where) -> int:
        asset_id = w.field(obj, "assetId", where)
        if asset_id not in asset_db:
            if skip_unknown:
                return 0
            raise w.error(f"{where} has unknown assetId {asset_id!r}")
        out.append(_scene_object(obj, asset_db, rooms, parent, where, w))
        return len(out)  # its instance id

    for k, obj in enumerate(w.items(house, "objects", "the house")):
        where = f"objects[{k}]"
        instance = add(obj, 0, where)
        for c, child in enumerate(w.items(obj, "children", where, [])):
            add(child, instance, f"{where}.children[{c}]")
    return tuple(out)


# ------------------------------------------------------------------------------ scenes


def house_to_scene(house: dict, asset_db: dict, *, name: str, source: str = "<dict>",
                   cell_size: float = 0.05, grid: GridSpec | None = None, shape=None,
                   skip_unknown_assets: bool = False) -> Scene:
    """A ProcTHOR house as a ``Scene`` (see the module docstring for the mapping).

    Args:
      house: a ProcTHOR house dict.
      asset_db: from ``load_asset_db``: assetId -> {"objectType", "boundingBox"}.
      name: the scene's name, also used in error messages (``house_0``, ``hallway_houses[3]``).
      source: the file it came from, for error messages.
      cell_size: metres per cell, unless ``grid`` is given.
      grid: the raster grid; by default ``fit_grid`` around the floor.
      shape: (H, W): a grid of this shape with the house at its centre (instead of ``grid``).
      skip_unknown_assets: leave out objects whose assetId is not in ``asset_db``.

    Returns:
      the Scene, rasters of shape (H, W).

    Raises:
      SceneFormatError: a missing or malformed field, an unknown assetId, a house without rooms,
        a door in an unknown wall, a floor covering no cell; the message names ``source``, the
        house and the field.
      ValueError: the house does not fit ``shape``, or both ``grid`` and ``shape`` were given.
    """
    if grid is not None and shape is not None:
        raise ValueError(f"house {name!r}: give grid or shape, not both")
    w = _Where(source, name)
    if not isinstance(house, dict):
        raise w.error(f"is not a JSON object but {type(house).__name__}")
    rooms, ids = _rooms(house, w)
    walls, bases = _walls(house, w)
    doors = _doors(house, bases, ids, w)
    objects = _objects(house, asset_db, rooms, skip_unknown_assets, w)
    if shape is not None:
        grid = centred_grid(np.concatenate([r.polygon for r in rooms]), shape, cell_size, name,
                            WALL_THICKNESS)
    try:
        return Scene.build(name, rooms, walls, doors, objects, grid=grid, cell_size=cell_size)
    except ValueError as err:
        raise SceneFormatError(f"{source}: {err}") from err


def load_procthor(path, asset_db, *, skip_bad: bool = False,
                  **house_to_scene_kwargs) -> tuple[list[Scene], list[BadHouse]]:
    """Every house under ``path`` (see ``load_houses``) as a Scene.

    Args:
      path: a house file or a folder of them.
      asset_db: from ``load_asset_db``, or the path of an asset database.
      skip_bad: leave out houses that fail to load (malformed, or not fitting ``shape``) and
        report them, instead of raising at the first.
      house_to_scene_kwargs: passed on (``cell_size``, ``grid``, ``shape``,
        ``skip_unknown_assets``).

    Returns:
      (scenes, bad): the scenes in file order; the houses left out (empty unless ``skip_bad``).
    """
    if not isinstance(asset_db, dict):
        asset_db = load_asset_db(asset_db)
    scenes, bad = [], []
    for f in _house_files(Path(path)):
        try:
            houses = _load_file(f)
        except SceneFormatError as err:
            if not skip_bad:
                raise
            bad.append(BadHouse(str(f), _stem(f), str(err)))
            continue
        for name, house in houses:
            try:
                scenes.append(house_to_scene(house, asset_db, name=name, source=str(f),
                                             **house_to_scene_kwargs))
            except ValueError as err:
                if not skip_bad:
                    raise
                bad.append(BadHouse(str(f), name, str(err)))
    return scenes, bad
