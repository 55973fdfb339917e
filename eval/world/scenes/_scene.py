"""The ``Scene``: a house as vectors (rooms, walls, doors, upright object boxes) and as 2.5D rasters.

Frame: x and y span the floor, z is up (metres above the floor), yaw is counter-clockwise from +x.
The vector description is the truth; ``Scene.build`` rasterises it at cell centres onto a
``GridSpec`` (5 cm by default) into the layers the renderer, the simulator and the episode sampler
read. A Scene round-trips through JSON (``to_dict`` / ``from_dict``; the rasters are rebuilt).

Legend: ``H, W`` grid rows and columns; ``L`` height bands per cell; ``K`` polygon vertices.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from mvpnav_jax import GridSpec

from ._raster import box_corners, polygon_mask, segment_mask
from .vocabulary import CATEGORIES, category_id

__all__ = ["Room", "Wall", "Door", "SceneObject", "Scene", "fit_grid", "centred_grid"]

AGENT_RADIUS = 0.18  # HM3D ObjectNav agent (habitat-lab objectnav_hm3d.yaml)
AGENT_HEIGHT = 0.88
MAX_CLIMB = 0.10  # object bands lower than this (rugs, a book on the floor) do not block
MAX_BANDS = 4
MAX_GRID_SIDE = 8192  # cells: 410 m at 5 cm, far beyond any house; a bool raster is then 64 MB


@dataclasses.dataclass(frozen=True, eq=False)
class Room:
    """A room: ``id``, ``room_type`` (bedroom, kitchen, ...) and its floor ``polygon`` float[K, 2]."""

    id: int
    room_type: str
    polygon: np.ndarray


@dataclasses.dataclass(frozen=True)
class Wall:
    """A straight wall from ``a`` to ``b`` (its centre line on the floor), ``thickness`` and
    ``height`` in metres. Door openings are cut from it by the doors that lie on its line."""

    a: tuple[float, float]
    b: tuple[float, float]
    thickness: float = 0.1
    height: float = 2.5


@dataclasses.dataclass(frozen=True)
class Door:
    """An opening from ``a`` to ``b`` along a wall's centre line, open up to ``height`` metres;
    ``rooms`` are the ids of the two rooms it joins (-1 for outside)."""

    a: tuple[float, float]
    b: tuple[float, float]
    height: float = 2.0
    rooms: tuple[int, int] = (-1, -1)


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """An object as an upright oriented box.

    Attributes:
      category: a name in ``vocabulary.CATEGORIES``.
      center: (x, y, z) of the box centre; z is height above the floor.
      size: (sx, sy, sz): extent along the box's own x and y axes, and its height.
      yaw: radians, counter-clockwise from world +x to the box's +x.
      room: id of the room it stands in (-1 unknown).
      parent: instance id of the object it rests on (0 none).
      source: where it came from (a ProcTHOR object id, a generator tag).
    """

    category: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    room: int = -1
    parent: int = 0
    source: str = ""

    @property
    def z_range(self) -> tuple[float, float]:
        """(bottom, top) heights of the box."""
        return self.center[2] - 0.5 * self.size[2], self.center[2] + 0.5 * self.size[2]

    def footprint(self) -> np.ndarray:
        """float[4, 2] corners of the box seen from above, counter-clockwise."""
        return box_corners(self.center[:2], self.size[:2], self.yaw)


def fit_grid(points: np.ndarray, cell_size: float = 0.05, margin: float = 0.5,
             multiple: int = 16) -> GridSpec:
    """The smallest grid (rounded up to ``multiple`` cells) covering ``points`` float[N, 2] with
    ``margin`` metres around them. Its origin is a multiple of ``cell_size``, so geometry laid out
    on that lattice (the procedural houses' walls) falls on cell boundaries.

    Raises:
      ValueError: the points are not finite, or span more than ``MAX_GRID_SIDE`` cells (a house
        with a stray coordinate, whose rasters would not fit in memory).
    """
    if not np.isfinite(points).all():
        raise ValueError("the floor has a coordinate that is not a finite number")
    lo = np.min(points, 0) - margin
    hi = np.max(points, 0) + margin
    if ((hi - lo) / cell_size > MAX_GRID_SIDE).any():
        width, depth = hi - lo
        raise ValueError(f"the floor spans {width:.4g} m by {depth:.4g} m, over "
                         f"{MAX_GRID_SIDE} cells of {cell_size} m on a side: a coordinate far "
                         "off the house?")
    cells = np.ceil((hi - lo) / cell_size / multiple).astype(int) * multiple
    centre = 0.5 * (lo + hi)
    origin = np.floor((centre - 0.5 * cells * cell_size) / cell_size + 0.5) * cell_size
    return GridSpec((int(cells[1]), int(cells[0])), cell_size, (float(origin[0]), float(origin[1])))


def centred_grid(points: np.ndarray, shape, cell_size: float, name: str,
                 margin: float = 0.1) -> GridSpec:
    """A grid of ``shape`` (H, W) with the bounding box of ``points`` float[N, 2] at its centre
    (to the nearest cell: the origin is a multiple of ``cell_size``, as ``fit_grid``'s).

    Raises:
      ValueError: the box plus ``margin`` metres (half a wall on each side) does not fit; the
        message names the scene ``name`` and both sizes.
    """
    lo, hi = np.min(points, 0), np.max(points, 0)
    need = hi - lo + margin + cell_size  # the origin snaps to the cell lattice, as in fit_grid
    have = np.array([shape[1], shape[0]]) * cell_size
    if np.any(need > have + 1e-9):
        raise ValueError(f"house {name!r} does not fit: it needs {need[0]:.2f} x {need[1]:.2f} m "
                         f"(x by y, walls included) but the grid {tuple(shape)} at {cell_size} m "
                         f"covers {have[0]:.2f} x {have[1]:.2f} m")
    origin = np.floor((0.5 * (lo + hi) - 0.5 * have) / cell_size + 0.5) * cell_size
    return GridSpec(tuple(shape), cell_size, (float(origin[0]), float(origin[1])))


def _collinear(a, b, p, q, tol=1e-3) -> bool:
    """Whether both of ``p`` and ``q`` lie on the line through ``a``-``b`` (within ``tol`` metres)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    u = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
    off = lambda r: abs((r[0] - a[0]) * u[1] - (r[1] - a[1]) * u[0])  # noqa: E731
    return off(p) < tol and off(q) < tol


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A house, as vectors and as rasters on ``grid``. Build one with ``Scene.build``.

    Instance ids are 1 + the index into ``objects``; 0 means no object.

    Attributes:
      name: the scene id used in episodes and reports.
      grid: the raster grid.
      rooms, walls, doors, objects: the vector description.
      agent_radius, agent_height: the embodiment the navigable map is made for.
      floor: bool[H, W], cell centre inside some room's floor polygon.
      wall: bool[H, W], cell centre within half a wall's thickness of its centre line, outside doors.
      door: bool[H, W], door openings (passable; wall above the door's height).
      door_top: f32[H, W], the opening's top in door cells, 0 elsewhere.
      room: i16[H, W], room id of floor cells, -1 elsewhere.
      band_instance: i32[L, H, W], instance ids of the objects over each cell (0 empty).
      band_lo, band_hi: f32[L, H, W], each band's bottom and top heights.
      obstacle: bool[H, W], walls plus cells where an object band blocks the agent's body.
      navigable: bool[H, W], floor cells whose centre is at least ``agent_radius`` from any
        non-free cell's edge (the free space eroded by the agent's radius).
      dropped_bands: object bands lost because a cell already had ``L`` (counted over cells).
    """

    name: str
    grid: GridSpec
    rooms: tuple[Room, ...]
    walls: tuple[Wall, ...]
    doors: tuple[Door, ...]
    objects: tuple[SceneObject, ...]
    agent_radius: float
    agent_height: float
    floor: np.ndarray
    wall: np.ndarray
    door: np.ndarray
    door_top: np.ndarray
    room: np.ndarray
    band_instance: np.ndarray
    band_lo: np.ndarray
    band_hi: np.ndarray
    obstacle: np.ndarray
    navigable: np.ndarray
    dropped_bands: int = 0

    # ------------------------------------------------------------------ construction

    @classmethod
    def build(cls, name: str, rooms, walls, doors, objects, *, grid: GridSpec | None = None,
              cell_size: float = 0.05, agent_radius: float = AGENT_RADIUS,
              agent_height: float = AGENT_HEIGHT, max_bands: int = MAX_BANDS) -> "Scene":
        """Rasterise a vector description.

        Args:
          name: the scene id.
          rooms, walls, doors, objects: sequences of ``Room``, ``Wall``, ``Door``, ``SceneObject``.
          grid: the raster grid; by default ``fit_grid`` around the rooms at ``cell_size``.
          agent_radius, agent_height: metres; an object band blocks if it spans heights in
            ``(MAX_CLIMB, agent_height)``.
          max_bands: ``L``, object bands kept per cell; further ones are counted in
            ``dropped_bands`` and not rendered.

        Raises:
          ValueError: no room has a floor polygon, an object's category is unknown, or a room,
            wall or object lies outside ``grid``; the message names the scene and the item.
        """
        rooms = tuple(Room(int(r.id), str(r.room_type), np.asarray(r.polygon, float)) for r in rooms)
        walls, doors, objects = tuple(walls), tuple(doors), tuple(objects)
        if not rooms or not any(len(r.polygon) >= 3 for r in rooms):
            raise ValueError(f"scene {name!r}: no room with a floor polygon")
        for k, obj in enumerate(objects):
            if obj.category not in CATEGORIES:
                category_id(obj.category)  # raises with the vocabulary in the message
        if grid is None:
            grid = fit_grid(np.concatenate([r.polygon for r in rooms]), cell_size)
        g = (grid.shape, grid.cell_size, grid.origin)
        H, W = grid.shape

        floor = np.zeros((H, W), bool)
        room = np.full((H, W), -1, np.int16)
        for r in rooms:
            mask = polygon_mask(r.polygon, *g)
            floor |= mask
            room[mask] = r.id
        if not floor.any():
            raise ValueError(f"scene {name!r}: its floor polygons cover no cell of grid {grid}")

        wall = np.zeros((H, W), bool)
        door = np.zeros((H, W), bool)
        door_top = np.zeros((H, W), np.float32)
        for w in walls:
            band = segment_mask(w.a, w.b, 0.5 * w.thickness, *g)
            for d in doors:
                if _collinear(w.a, w.b, d.a, d.b):
                    cut = band & segment_mask(d.a, d.b, 0.5 * w.thickness, *g, round_caps=False)
                    band &= ~cut
                    door |= cut
                    door_top[cut] = d.height
            wall |= band
        door &= ~wall  # a perpendicular wall meeting the opening stays whole

        L = max_bands
        band_instance = np.zeros((L, H, W), np.int32)
        band_lo = np.zeros((L, H, W), np.float32)
        band_hi = np.zeros((L, H, W), np.float32)
        used = np.zeros((H, W), np.int32)
        blocked = np.zeros((H, W), bool)
        dropped = 0
        for k, obj in enumerate(objects):
            cells = np.nonzero(polygon_mask(obj.footprint(), *g))
            lo, hi = obj.z_range
            if lo < agent_height and hi > MAX_CLIMB:
                blocked[cells] = True
            layer = used[cells]
            fits = layer < L
            dropped += int((~fits).sum())
            ii, jj, ll = cells[0][fits], cells[1][fits], layer[fits]
            band_instance[ll, ii, jj] = k + 1
            band_lo[ll, ii, jj] = lo
            band_hi[ll, ii, jj] = hi
            used[cells] += 1

        obstacle = wall | blocked
        free = floor & ~obstacle
        # distance from a free cell's centre to the nearest non-free cell's edge
        clearance = ndimage.distance_transform_edt(free) * grid.cell_size - 0.5 * grid.cell_size
        navigable = free & (clearance >= agent_radius - 1e-6)
        return cls(name=name, grid=grid, rooms=rooms, walls=walls, doors=doors, objects=objects,
                   agent_radius=float(agent_radius), agent_height=float(agent_height),
                   floor=floor, wall=wall, door=door, door_top=door_top, room=room,
                   band_instance=band_instance, band_lo=band_lo, band_hi=band_hi,
                   obstacle=obstacle, navigable=navigable, dropped_bands=dropped)

    def centred(self, shape) -> "Scene":
        """The same house rasterised on a grid of ``shape`` (H, W) with its floor at the centre
        (``centred_grid``), e.g. to give a batch of houses one planner grid."""
        pts = np.concatenate([r.polygon for r in self.rooms])
        margin = max((w.thickness for w in self.walls), default=0.0)
        grid = centred_grid(pts, shape, self.grid.cell_size, self.name, margin)
        return Scene.build(self.name, self.rooms, self.walls, self.doors, self.objects, grid=grid,
                           agent_radius=self.agent_radius, agent_height=self.agent_height,
                           max_bands=self.band_instance.shape[0])

    # ------------------------------------------------------------------ derived views

    @property
    def free(self) -> np.ndarray:
        """bool[H, W]: floor cells not covered by an obstacle (before the radius erosion)."""
        return self.floor & ~self.obstacle

    @property
    def wall_height(self) -> float:
        """The tallest wall's height, metres (2.5 when there are no walls)."""
        return max((w.height for w in self.walls), default=2.5)

    def object_categories(self) -> np.ndarray:
        """i32[M + 1]: category id per instance id (index 0, no object, is ``void``)."""
        return np.array([0] + [category_id(o.category) for o in self.objects], np.int32)

    def band_category(self) -> np.ndarray:
        """i32[L, H, W]: the category id of each height band (0 where empty)."""
        return self.object_categories()[self.band_instance]

    def top_category(self) -> np.ndarray:
        """i32[H, W]: what a top-down view shows: the highest object band's category, else wall,
        door or floor, else void."""
        from .vocabulary import DOOR, FLOOR, VOID, WALL

        out = np.full(self.grid.shape, VOID, np.int32)
        out[self.floor] = FLOOR
        out[self.door] = DOOR
        out[self.wall] = WALL
        cats = self.band_category()
        hi = np.where(self.band_instance > 0, self.band_hi, -np.inf)
        top = np.argmax(hi, axis=0)
        has = (self.band_instance > 0).any(0)
        out[has] = np.take_along_axis(cats, top[None], 0)[0][has]
        return out

    def instances_of(self, category: str) -> list[int]:
        """Instance ids of the objects of ``category``."""
        return [k + 1 for k, o in enumerate(self.objects) if o.category == category]

    def categories_present(self) -> list[str]:
        """The object categories in the scene, sorted by vocabulary id."""
        present = {o.category for o in self.objects}
        return [c for c in CATEGORIES if c in present]

    # ------------------------------------------------------------------ serialisation

    def to_dict(self) -> dict:
        """The vector description and build settings as plain JSON types."""
        return {
            "format": "mvpnav-scene/1",
            "name": self.name,
            "grid": {"shape": list(self.grid.shape), "cell_size": self.grid.cell_size,
                     "origin": list(self.grid.origin)},
            "agent": {"radius": self.agent_radius, "height": self.agent_height},
            "max_bands": int(self.band_instance.shape[0]),
            "rooms": [{"id": r.id, "room_type": r.room_type, "polygon": r.polygon.tolist()}
                      for r in self.rooms],
            "walls": [dataclasses.asdict(w) for w in self.walls],
            "doors": [dataclasses.asdict(d) for d in self.doors],
            "objects": [dataclasses.asdict(o) for o in self.objects],
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "Scene":
        """Inverse of ``to_dict``.

        Raises:
          ValueError: a missing or malformed field; the message names ``source`` and the field.
        """
        def need(d, key, where):
            if key not in d:
                raise ValueError(f"{source}: scene {data.get('name', '?')!r}: {where} has no {key!r}")
            return d[key]

        try:
            g = need(data, "grid", "the scene")
            grid = GridSpec(tuple(need(g, "shape", "grid")), need(g, "cell_size", "grid"),
                            tuple(need(g, "origin", "grid")))
            agent = data.get("agent", {})
            rooms = [Room(need(r, "id", f"rooms[{k}]"), need(r, "room_type", f"rooms[{k}]"),
                          np.asarray(need(r, "polygon", f"rooms[{k}]"), float))
                     for k, r in enumerate(need(data, "rooms", "the scene"))]
            walls = [Wall(tuple(w["a"]), tuple(w["b"]), w["thickness"], w["height"])
                     for w in data.get("walls", [])]
            doors = [Door(tuple(d["a"]), tuple(d["b"]), d["height"], tuple(d["rooms"]))
                     for d in data.get("doors", [])]
            objects = [SceneObject(o["category"], tuple(o["center"]), tuple(o["size"]),
                                   o.get("yaw", 0.0), o.get("room", -1), o.get("parent", 0),
                                   o.get("source", ""))
                       for o in data.get("objects", [])]
        except (KeyError, TypeError) as err:
            raise ValueError(f"{source}: scene {data.get('name', '?')!r}: malformed field {err}") from err
        return cls.build(need(data, "name", "the scene"), rooms, walls, doors, objects, grid=grid,
                         agent_radius=agent.get("radius", AGENT_RADIUS),
                         agent_height=agent.get("height", AGENT_HEIGHT),
                         max_bands=data.get("max_bands", MAX_BANDS))

    def save(self, path) -> Path:
        """Write ``to_dict`` as JSON to ``path``."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict()))
        return path

    @classmethod
    def load(cls, path) -> "Scene":
        """Read a Scene written by ``save``."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a JSON scene: {err}") from err
        return cls.from_dict(data, source=str(path))
