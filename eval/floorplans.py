"""Top-down occupancy maps from ProcTHOR house layouts, plus a synthetic house-like map.

These maps are test and benchmark inputs for planning kernels (Eikonal solvers, distance
transforms). Pure numpy (scipy.ndimage only for connectivity checks in ``house_like_map``).

Grid convention
---------------
A grid has shape ``(H, W)``, cell size ``c`` metres and origin ``(x0, y0)``. Cell ``(i, j)``
covers ``x in [x0 + j*c, x0 + (j+1)*c)`` and ``y in [y0 + i*c, y0 + (i+1)*c)``: rows index y,
columns index x. Cell centres are at ``(x0 + (j+0.5)c, y0 + (i+0.5)c)``. Every geometric test
(inside a polygon, near a segment) is evaluated at cell centres.

ProcTHOR is y-up; the floor plane maps as project x = ProcTHOR x, project y = ProcTHOR z.
"""

from __future__ import annotations

import gzip
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .scenes._raster import polygon_mask, segment_mask

__all__ = [
    "Floorplan",
    "load_asset_db",
    "load_houses",
    "object_footprint",
    "rasterize_house",
    "house_like_map",
]

_EPS = 1e-9


@dataclass(frozen=True, eq=False)
class Floorplan:
    """A rasterised floor plan.

    Attributes:
        floor: bool[H, W], True where the cell centre lies inside some room's floor polygon.
        obstacle: bool[H, W], True for walls (minus door openings) and floor objects' footprints.
            May be True outside the floor (e.g. the outer half of exterior walls).
        cell_size: cell edge length in metres.
        origin: (x0, y0), world coordinates of the grid corner (lower x, lower y).
        name: a label, e.g. ``"house_0"`` or ``"hallway_houses[3]"``.
    """

    floor: np.ndarray
    obstacle: np.ndarray
    cell_size: float
    origin: tuple[float, float]
    name: str

    def __post_init__(self):
        if self.floor.shape != self.obstacle.shape or self.floor.ndim != 2:
            raise ValueError(
                f"{self.name}: floor {self.floor.shape} and obstacle {self.obstacle.shape} "
                "must be 2-D arrays of one shape"
            )
        if self.floor.dtype != bool or self.obstacle.dtype != bool:
            raise ValueError(f"{self.name}: floor and obstacle must be bool arrays")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.floor.shape

    @property
    def free(self) -> np.ndarray:
        """bool[H, W]: traversable cells, ``floor & ~obstacle``."""
        return self.floor & ~self.obstacle


# --------------------------------------------------------------------------------------------
# Rasterisation primitives (all evaluated at cell centres)
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def load_asset_db(path) -> dict[str, dict]:
    """Load a ProcTHOR asset database (objectType -> list of assets).

    Returns:
        assetId -> {"objectType": str, "boundingBox": {"x", "y", "z"}} (sizes in metres).
    """
    with open(path) as f:
        db = json.load(f)
    out = {}
    for object_type, assets in db.items():
        for asset in assets:
            out[asset["assetId"]] = {
                "objectType": asset.get("objectType", object_type),
                "boundingBox": dict(asset["boundingBox"]),
            }
    return out


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".jsonl.gz", ".json.gz", ".jsonl", ".json"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def load_houses(path) -> list[tuple[str, dict]]:
    """Load ProcTHOR houses.

    Args:
        path: a house ``.json`` (one dict), a ``.json`` holding a list of houses, a ``.jsonl``
            or ``.jsonl.gz`` (one house per line), or a folder of such files (read in natural
            name order, so house_2 comes before house_10).

    Returns:
        [(name, house)]: a single-house file gives its stem (``"house_0"``); a list or lines
        file gives ``"stem[k]"`` (``"hallway_houses[3]"``).
    """
    path = Path(path)
    if path.is_dir():
        files = [
            p
            for p in path.iterdir()
            if p.is_file() and p.name.endswith((".json", ".jsonl", ".jsonl.gz"))
        ]
        return [item for p in sorted(files, key=_natural_key) for item in load_houses(p)]

    stem = _stem(path)
    if path.name.endswith((".jsonl", ".jsonl.gz")):
        opener = gzip.open if path.name.endswith(".gz") else open
        with opener(path, "rt") as f:
            houses = [json.loads(line) for line in f if line.strip()]
        return [(f"{stem}[{k}]", h) for k, h in enumerate(houses)]

    with open(path) as f:
        data = json.load(f)
    if isinstance(data, list):
        return [(f"{stem}[{k}]", h) for k, h in enumerate(data)]
    if isinstance(data, dict):
        return [(stem, data)]
    raise ValueError(f"{path}: expected a house or a list of houses, got {type(data).__name__}")


# --------------------------------------------------------------------------------------------
# ProcTHOR geometry
# --------------------------------------------------------------------------------------------


def _xz(points) -> np.ndarray:
    """ProcTHOR points [{x, y, z}] -> float[N, 2] of (x, z) = project (x, y)."""
    return np.array([(p["x"], p["z"]) for p in points], dtype=float)


def _wall_base(wall: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The wall's base segment: its two polygon corners with y == 0, in polygon order.

    Returns:
        (a, b): float[2] each; ``a`` is the wall's first base corner, from which door
        holePolygon x coordinates are measured.
    """
    base = [p for p in wall["polygon"] if abs(p["y"]) < 1e-6]
    if len(base) != 2:
        raise ValueError(f"house {name!r}: wall {wall.get('id')!r} has {len(base)} base corners")
    a, b = _xz(base)
    return a, b


def _euler_matrix(rotation: dict) -> np.ndarray:
    """Unity rotation matrix for Euler angles in degrees (applied z, then x, then y).

    Returns:
        float[3, 3] acting on column vectors (x, y, z). For a pure y rotation by t degrees,
        x' = x cos t + z sin t, z' = -x sin t + z cos t: clockwise seen from above (+y) in
        the x-z plane when x points right and z points up.
    """
    ax, ay, az = (np.radians(rotation.get(k, 0.0)) for k in ("x", "y", "z"))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return ry @ rx @ rz


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (Andrew's monotone chain), counter-clockwise.

    Args:
        points: float[N, 2].

    Returns:
        float[K, 2] hull vertices (K may be < 3 for degenerate input).
    """
    pts = np.unique(np.round(points, 9), axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return pts

    def half(seq):
        chain = []
        for p in seq:
            while len(chain) >= 2:
                o, q = chain[-2], chain[-1]
                if (q[0] - o[0]) * (p[1] - o[1]) - (q[1] - o[1]) * (p[0] - o[0]) > 0:
                    break
                chain.pop()
            chain.append(p)
        return chain[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def object_footprint(obj: dict, asset: dict) -> tuple[np.ndarray, float, float]:
    """Top-down footprint of an object's rotated bounding box.

    The box (asset boundingBox x, y, z sizes) is centred on ``obj["position"]`` and rotated by
    ``obj["rotation"]`` (Unity Euler degrees). With only a y rotation, the footprint is the
    x-by-z rectangle rotated by rotation.y (see ``_euler_matrix``); objects tilted about x or z
    (e.g. a baseball bat lying on the floor) get the hull of their rotated box's projection.

    Returns:
        (polygon, base, height): float[K, 2] convex footprint in project (x, y); the box's
        lowest point above the floor and its vertical extent, metres.
    """
    bb = asset["boundingBox"]
    half = 0.5 * np.array([bb["x"], bb["y"], bb["z"]], dtype=float)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners = (signs * half) @ _euler_matrix(obj.get("rotation", {})).T  # [8, 3] offsets
    pos = obj["position"]
    centre = np.array([pos["x"], pos["y"], pos["z"]], dtype=float)
    corners = corners + centre
    polygon = _convex_hull(corners[:, [0, 2]])
    base = float(corners[:, 1].min())
    height = float(np.ptp(corners[:, 1]))
    return polygon, base, height


# --------------------------------------------------------------------------------------------
# ProcTHOR house -> Floorplan
# --------------------------------------------------------------------------------------------


def _fit_grid(floor_polys, shape, cell_size, wall_thickness, name):
    """Origin that centres the floor's bounding box in the grid.

    Raises:
        ValueError: the floor plus half a wall on each side does not fit in ``shape``.
    """
    pts = np.concatenate(floor_polys)
    lo, hi = pts.min(0), pts.max(0)
    need = hi - lo + wall_thickness  # walls stick out by half their thickness on each side
    H, W = shape
    have = np.array([W * cell_size, H * cell_size])
    if np.any(need > have + _EPS):
        raise ValueError(
            f"house {name!r} does not fit: it needs {need[0]:.2f} x {need[1]:.2f} m (x by y, "
            f"walls included) but the grid {shape} at {cell_size} m covers {have[0]:.2f} x "
            f"{have[1]:.2f} m"
        )
    centre = 0.5 * (lo + hi)
    return (float(centre[0] - 0.5 * have[0]), float(centre[1] - 0.5 * have[1]))


def _door_openings(house: dict, walls_by_id: dict, name: str):
    """World-space door openings.

    For each door, the opening runs from holePolygon[0].x to holePolygon[1].x measured along
    ``wall0`` from its first base corner. (``wall1`` is the same wall seen from the other room;
    its base runs the other way, so the span is taken from ``wall0`` only and then cut from
    every wall on that line.)

    Raises:
        ValueError: a door's wall0 is not among the house's walls.

    Returns:
        [(p0, p1)]: float[2] end points of each opening on the wall's base line.
    """
    openings = []
    for door in house.get("doors", []):
        wall = walls_by_id.get(door.get("wall0"))
        if wall is None:
            raise ValueError(
                f"house {name!r}: door {door.get('id')!r} is in unknown wall {door.get('wall0')!r}"
            )
        a, b = _wall_base(wall, name)
        u = (b - a) / max(float(np.hypot(*(b - a))), _EPS)
        s0, s1 = sorted((door["holePolygon"][0]["x"], door["holePolygon"][1]["x"]))
        openings.append((a + s0 * u, a + s1 * u))
    return openings


def _collinear(a, b, p0, p1, tol=1e-3) -> bool:
    """Whether segment a-b lies on the line through p0-p1 (within ``tol`` metres)."""
    u = (p1 - p0) / max(float(np.hypot(*(p1 - p0))), _EPS)
    cross = lambda q: abs((q[0] - p0[0]) * u[1] - (q[1] - p0[1]) * u[0])  # noqa: E731
    return cross(a) < tol and cross(b) < tol


def rasterize_house(
    house: dict,
    asset_db: dict,
    *,
    cell_size: float = 0.05,
    shape: tuple[int, int] = (480, 480),
    name: str = "house",
    wall_thickness: float = 0.1,
    skip_unknown_assets: bool = False,
    min_object_height: float = 0.05,
    max_object_base: float = 0.3,
) -> Floorplan:
    """Rasterise a ProcTHOR house into a top-down occupancy grid.

    The grid's origin is chosen so the floor's bounding box is centred in ``shape``.

    - floor: union of ``rooms[].floorPolygon`` (cell centres, even-odd rule).
    - walls: each wall's base segment, cells within ``wall_thickness / 2`` of it. Walls marked
      ``"empty": true`` are open connections between rooms (no wall) and are skipped. Door openings
      (see ``_door_openings``) are cut from the walls lying on the door's line; perpendicular
      walls meeting there stay whole. Windows do not cut walls.
    - objects: each top-level object's rotated bounding-box footprint (``object_footprint``).
      ``children`` (things resting on a parent) are ignored. Objects less than
      ``min_object_height`` tall (rugs) or whose lowest point is above ``max_object_base``
      (wall-mounted paintings and TVs, things standing on furniture) are not floor obstacles.

    Args:
        house: a ProcTHOR house dict.
        asset_db: from ``load_asset_db``: assetId -> {"objectType", "boundingBox"}.
        cell_size: metres per cell.
        shape: (H, W).
        name: label for the result and for error messages.
        wall_thickness: metres.
        skip_unknown_assets: ignore objects whose assetId is not in ``asset_db`` instead of
            raising.
        min_object_height, max_object_base: metres, see above.

    Returns:
        Floorplan with floor and obstacle bool[H, W].

    Raises:
        ValueError: no rooms / empty floor, or the house does not fit in ``shape``.
        KeyError: an object's assetId is unknown and ``skip_unknown_assets`` is False.
    """
    rooms = house.get("rooms") or []
    floor_polys = [_xz(room["floorPolygon"]) for room in rooms if room.get("floorPolygon")]
    if not floor_polys:
        raise ValueError(f"house {name!r} has no rooms with a floor polygon")
    origin = _fit_grid(floor_polys, shape, cell_size, wall_thickness, name)
    grid = (shape, cell_size, origin)

    floor = np.zeros(shape, dtype=bool)
    for poly in floor_polys:
        floor |= polygon_mask(poly, *grid)
    if not floor.any():
        raise ValueError(f"house {name!r}: its floor polygons cover no cell centre")

    walls = house.get("walls") or []
    openings = _door_openings(house, {w["id"]: w for w in walls}, name)
    radius = 0.5 * wall_thickness
    obstacle = np.zeros(shape, dtype=bool)
    for wall in walls:
        if wall.get("empty"):
            continue  # an open connection between two rooms: no physical wall
        a, b = _wall_base(wall, name)
        band = segment_mask(a, b, radius, *grid)
        for p0, p1 in openings:
            if _collinear(a, b, p0, p1):
                band &= ~segment_mask(p0, p1, radius, *grid, round_caps=False)
        obstacle |= band

    for obj in house.get("objects", []):
        asset = asset_db.get(obj["assetId"])
        if asset is None:
            if skip_unknown_assets:
                continue
            raise KeyError(f"house {name!r}: unknown assetId {obj['assetId']!r}")
        polygon, base, height = object_footprint(obj, asset)
        if height < min_object_height or base > max_object_base:
            continue
        obstacle |= polygon_mask(polygon, *grid)

    return Floorplan(
        floor=floor, obstacle=obstacle, cell_size=float(cell_size), origin=origin, name=name
    )


# --------------------------------------------------------------------------------------------
# Synthetic house-like map
# --------------------------------------------------------------------------------------------


def _split_rooms(rng, rect, min_room, doors, walls, door_cells, wall_cells, depth=0):
    """Recursively split ``rect`` = (r0, r1, c0, c1), half-open cell ranges of a wall-free room.

    Appends each splitting wall to ``walls`` and its door gap to ``doors``, both as cell boxes
    (r0, r1, c0, c1). A new wall never ends inside a door gap of the walls bounding ``rect``.
    The first two levels always split (where the room is big enough), the third splits with
    probability 0.6, so a house has about 4 to 8 rooms.

    Returns:
        the leaf rooms, as cell boxes.
    """
    r0, r1, c0, c1 = rect
    h, w = r1 - r0, c1 - c0
    t = int(rng.integers(wall_cells[0], wall_cells[1] + 1))
    can_rows, can_cols = h >= 2 * min_room + t, w >= 2 * min_room + t
    if not (can_rows or can_cols) or depth >= 3 or (depth == 2 and rng.random() < 0.4):
        return [rect]
    split_rows = can_rows and (not can_cols or rng.random() < h / (h + w))
    lo, hi = (r0, r1) if split_rows else (c0, c1)  # the axis being cut
    a0, a1 = (c0, c1) if split_rows else (r0, r1)  # the axis the new wall runs along
    # door gaps in the two walls the new wall will butt against, as ranges on the cut axis
    if split_rows:  # the new wall butts against the walls left and right of rect
        touching = [d for d in doors if (d[3] == c0 or d[2] == c1) and d[1] > r0 and d[0] < r1]
        blocked = [(d[0], d[1]) for d in touching]
    else:  # ... against the walls above and below rect
        touching = [d for d in doors if (d[1] == r0 or d[0] == r1) and d[3] > c0 and d[2] < c1]
        blocked = [(d[2], d[3]) for d in touching]
    margin = wall_cells[1]
    for _ in range(20):
        pos = int(rng.integers(lo + min_room, hi - min_room - t + 1))
        if all(g1 <= pos - margin or g0 >= pos + t + margin for g0, g1 in blocked):
            break
    else:
        return [rect]

    gap = int(rng.integers(door_cells[0], door_cells[1] + 1))
    g = int(rng.integers(a0 + margin, a1 - gap - margin + 1))  # not flush with a corner
    if split_rows:
        walls.append((pos, pos + t, c0, c1))
        doors.append((pos, pos + t, g, g + gap))
        kids = [(r0, pos, c0, c1), (pos + t, r1, c0, c1)]
    else:
        walls.append((r0, r1, pos, pos + t))
        doors.append((g, g + gap, pos, pos + t))
        kids = [(r0, r1, c0, pos), (r0, r1, pos + t, c1)]
    return [
        room
        for kid in kids
        for room in _split_rooms(
            rng, kid, min_room, doors, walls, door_cells, wall_cells, depth + 1
        )
    ]


def _one_component(free: np.ndarray) -> bool:
    return ndimage.label(free)[1] == 1


def house_like_map(seed: int, shape=(480, 480), cell_size=0.05) -> Floorplan:
    """A synthetic, plausible floor plan, deterministic from ``seed``.

    A rectangular house covering roughly 75-92% of each grid dimension (the rest is not
    floor), with 0.15 m outer walls, rooms from recursive axis-aligned splits with interior
    walls 0.10-0.15 m thick, a 0.8-1.0 m door gap in every splitting wall (so all rooms
    connect), and a few rectangular furniture blocks per room kept clear of the doors. Free
    space is one 4-connected component.

    Returns:
        Floorplan with floor and obstacle bool[H, W], origin (0, 0), name ``house_like_<seed>``.
    """
    rng = np.random.default_rng(seed)
    H, W = shape
    m = lambda metres: max(1, int(round(metres / cell_size)))  # noqa: E731  metres -> cells

    hh = int(round(H * rng.uniform(0.75, 0.92)))
    ww = int(round(W * rng.uniform(0.75, 0.92)))
    top = int(rng.integers(0, H - hh + 1))
    left = int(rng.integers(0, W - ww + 1))
    floor = np.zeros(shape, dtype=bool)
    floor[top : top + hh, left : left + ww] = True

    outer = m(0.15)
    obstacle = floor.copy()
    interior = (top + outer, top + hh - outer, left + outer, left + ww - outer)
    obstacle[interior[0] : interior[1], interior[2] : interior[3]] = False

    door_cells = (m(0.8), m(1.0))
    wall_cells = (m(0.10), m(0.15))
    shortest = min(interior[1] - interior[0], interior[3] - interior[2])
    min_room = max(m(2.0), door_cells[1] + 2 * wall_cells[1] + 2, shortest // 7)
    walls, doors = [], []
    rooms = _split_rooms(rng, interior, min_room, doors, walls, door_cells, wall_cells)
    for r0, r1, c0, c1 in walls:
        obstacle[r0:r1, c0:c1] = True
    for r0, r1, c0, c1 in doors:
        obstacle[r0:r1, c0:c1] = False

    # keep-out zones: door gaps grown by 1 m
    keep_out = np.zeros(shape, dtype=bool)
    pad = m(1.0)
    for r0, r1, c0, c1 in doors:
        keep_out[max(0, r0 - pad) : r1 + pad, max(0, c0 - pad) : c1 + pad] = True

    for r0, r1, c0, c1 in rooms:
        for _ in range(int(rng.integers(1, 4))):
            bh, bw = m(rng.uniform(0.4, 1.6)), m(rng.uniform(0.4, 1.0))
            if rng.random() < 0.5:
                bh, bw = bw, bh
            if bh >= (r1 - r0) - 2 or bw >= (c1 - c0) - 2:
                continue
            i = int(rng.integers(r0, r1 - bh + 1))
            j = int(rng.integers(c0, c1 - bw + 1))
            block = (slice(i, i + bh), slice(j, j + bw))
            if keep_out[block].any() or obstacle[block].any():
                continue
            trial = obstacle.copy()
            trial[block] = True
            if _one_component(floor & ~trial):
                obstacle = trial

    return Floorplan(
        floor=floor, obstacle=obstacle, cell_size=float(cell_size), origin=(0.0, 0.0),
        name=f"house_like_{seed}",
    )
