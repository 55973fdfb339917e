"""Procedural houses: the built-in default scenes.

``generate_house(seed)`` lays out a house of 3 to 10 rectangular rooms, joins them with doors and
furnishes each room by its type with real-sized furniture in real relations.

Layout. The rooms are placed one at a time, the living room first, then the hallway (houses of 6
rooms and more, half of those of 5), dining room, kitchen, bedrooms, office and bathrooms. Each new
room must touch a room it should open onto (bedrooms, office and bathrooms the hallway, else the
living room; the kitchen the dining room, else the living room) along at least a door's width plus
its margins. Its candidate positions are the four sides of that room at offsets that line its
edges up with existing ones; the chosen one adds the least bounding-box area and shares the most
wall with the rooms already placed (plus noise), so the rooms pack into a compact plan whose outline
steps (L, T and U shapes). Every room gets a door to that room; adjacent living, dining, kitchen and
hallway get a second opening at random; the hallway (else the living room) gets the front door.
Walls run along the room edges: exterior ones ``EXTERIOR_WALL`` thick, shared ones
``INTERIOR_WALL``.

Furniture. Each room type has a recipe of furniture groups placed against walls (bed with
nightstands, sofa facing a TV stand across the room, counter runs with fridge, sink and stove,
desk with its chair) or as islands (a dining table ringed by chairs), then single pieces (wardrobe,
shelf, plants in corners, pictures high on the walls, rugs) and small things on top (pillows,
lamps, a laptop, a vase), each child with ``parent`` set and resting on its parent's top. Candidate
positions are checked together with numpy: inside the room, off the walls, clear of other objects
and of the zones kept free in front of doors (``DOOR_CLEAR``) and furniture, and every gap to a
wall or another obstacle is either closed (at most ``TIGHT``, too narrow for the agent) or a
passage (at least ``PASSAGE``). The best-scored spots are then rasterised as ``Scene.build`` will
(on the house grid, around the room) and the first that keeps the room's navigable floor in one
piece is taken. Should a room still have navigable cells outside the house's one component after
``Scene.build`` (rare), its nearest optional piece goes and the house is rebuilt.

Frames: as ``Scene``. An object's front is its box's local +y axis (``front_direction``): a bed's
foot, the side a sofa or a chair is sat on from, a TV's screen, the side of a desk the chair is at.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from ._raster import polygon_mask
from ._scene import AGENT_HEIGHT, MAX_CLIMB, Door, Room, Scene, SceneObject, Wall

__all__ = ["ROOM_TYPES", "ROOM_SIZES", "generate_house", "generate_houses", "front_direction"]

ROOM_TYPES = ("living_room", "hallway", "dining_room", "kitchen", "bedroom", "office", "bathroom")

# (short side, long side) ranges in metres between wall centre lines; the hallway's length follows
# from the rooms that open onto it
ROOM_SIZES = {
    "living_room": ((4.0, 6.0), (5.0, 7.0)),
    "hallway": ((1.2, 1.6), (3.0, 9.0)),
    "dining_room": ((3.0, 4.0), (3.4, 4.6)),
    "kitchen": ((2.6, 3.6), (3.0, 4.6)),
    "bedroom": ((3.0, 4.0), (3.4, 5.0)),
    "office": ((2.6, 3.2), (3.0, 4.0)),
    "bathroom": ((2.0, 2.6), (2.4, 3.2)),
}
# the rooms a room of each type may open onto, in order of preference
_OPENS_ONTO = {
    "hallway": ("living_room",),
    "dining_room": ("living_room",),
    "kitchen": ("dining_room", "living_room"),
    "bedroom": ("hallway", "living_room"),
    "office": ("hallway", "living_room"),
    "bathroom": ("hallway", "living_room", "bedroom"),
}
_PUBLIC = ("living_room", "hallway", "dining_room", "kitchen")

EXTERIOR_WALL, INTERIOR_WALL = 0.20, 0.10  # even numbers of 5 cm cells: exact in the raster
INSET = 0.5 * EXTERIOR_WALL + 0.02  # furniture keeps this far from every wall's centre line
PASSAGE = 0.6  # the narrowest gap meant to be walked through
TIGHT = 0.25  # gaps up to this are closed on purpose: no sliver of navigable floor (agent 0.36 m)
DOOR_CLEAR = 0.9  # depth kept free in front of a door, on both sides
DOOR_MARGIN = 0.2  # a door's edge keeps at least this far from the ends of its wall
MIN_SHARED = 0.8 + 2 * DOOR_MARGIN  # the shortest shared wall a door fits in
STEP = 0.05  # the lattice rooms and candidate positions live on
EPS = 1e-6
_TRIES = 6  # candidates checked on the raster before a piece is left out
_WINDOW = 0.6  # metres around a room its raster check looks at
_NOISE = 0.3  # random score added to candidate spots, so houses differ in their details
_REPAIRS = 10  # rebuilds allowed to clear stray navigable cells left after furnishing

# R per wall side (0 south, 1 east, 2 north, 3 west): maps a group's local (p along the wall,
# q out of it, into the room) to world (x, y)
_WALL_R = (
    np.array([[1, 0], [0, 1]]),
    np.array([[0, -1], [1, 0]]),
    np.array([[1, 0], [0, -1]]),
    np.array([[0, 1], [1, 0]]),
)
_ROT90 = np.array([[0, -1], [1, 0]])
_YAWS = (0.0, math.pi / 2, math.pi, -math.pi / 2)


# ---------------------------------------------------------------------------- small helpers


def _q(x: float, step: float = STEP) -> float:
    """``x`` rounded to a multiple of ``step``."""
    return round(round(x / step) * step, 4)


def _size(rng, lo: float, hi: float, step: float = 0.01) -> float:
    """A length drawn uniformly from [lo, hi], rounded to ``step``."""
    return _q(rng.uniform(lo, hi), step)


def _yaw(direction) -> float:
    """The yaw whose front (local +y) points along the axis-aligned ``direction`` (dx, dy)."""
    dx, dy = (int(round(v)) for v in direction)
    return _YAWS[{(0, 1): 0, (-1, 0): 1, (0, -1): 2, (1, 0): 3}[(dx, dy)]]


def _rot(yaw: float) -> np.ndarray:
    """int[2, 2]: the rotation by a multiple of 90 degrees ``yaw``."""
    k = round(yaw / (math.pi / 2)) % 4
    return np.linalg.matrix_power(_ROT90, k)


def front_direction(obj: SceneObject) -> np.ndarray:
    """float[2]: the unit vector an object faces (its box's local +y axis)."""
    return np.array([-math.sin(obj.yaw), math.cos(obj.yaw)])


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool[N, M]: whether rectangles a float[N, 4] and b float[M, 4] (x0, y0, x1, y1) share area."""
    return ((a[:, None, 0] < b[None, :, 2] - EPS) & (b[None, :, 0] < a[:, None, 2] - EPS)
            & (a[:, None, 1] < b[None, :, 3] - EPS) & (b[None, :, 1] < a[:, None, 3] - EPS))


def _gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float[N, M]: the distance between rectangles a float[N, 4] and b float[M, 4]."""
    dx = np.maximum(0, np.maximum(b[None, :, 0] - a[:, None, 2], a[:, None, 0] - b[None, :, 2]))
    dy = np.maximum(0, np.maximum(b[None, :, 1] - a[:, None, 3], a[:, None, 1] - b[None, :, 3]))
    return np.hypot(dx, dy)


def _ajar(gap: np.ndarray) -> np.ndarray:
    """Gaps too wide to be closed and too narrow to walk: they make slivers and dead ends."""
    return (gap > TIGHT + EPS) & (gap < PASSAGE - EPS)


def _blocks(z0: float, z1: float) -> bool:
    """Whether a box spanning heights z0..z1 blocks the agent (as ``Scene.build`` rules)."""
    return z0 < AGENT_HEIGHT and z1 > MAX_CLIMB


# ---------------------------------------------------------------------------- the floor plan


def _program(n: int, rng) -> list[str]:
    """The room types of an ``n``-room house, in placement order (living room first)."""
    types = ["living_room", "bedroom", "bathroom"]
    if n >= 4:
        types.append("kitchen")
    if n >= 6 or (n == 5 and rng.random() < 0.5):
        types.append("hallway")
    weights = {"bedroom": 3.0, "dining_room": 1.5, "office": 1.0, "bathroom": 1.0}
    while len(types) < n:
        count = {t: types.count(t) for t in weights}
        cap = {"bedroom": 4, "dining_room": 1, "office": 1, "bathroom": 1 + count["bedroom"] // 2}
        pool = [t for t in weights if count[t] < cap[t]]
        p = np.array([weights[t] for t in pool])
        types.append(pool[rng.choice(len(pool), p=p / p.sum())])
    return sorted(types, key=ROOM_TYPES.index)


def _room_size(room_type: str, rng, big: bool = False) -> tuple[float, float]:
    """(short, long) sides of a room, metres on the 10 cm lattice; ``big`` draws from the upper half."""
    (a0, a1), (b0, b1) = ROOM_SIZES[room_type]
    if big:
        a0, b0 = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    short = _q(rng.uniform(a0, a1), 0.1)
    return short, _q(rng.uniform(max(b0, short), b1), 0.1)


def _shared_length(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float[N, M]: the length of boundary rectangles a float[N, 4] and b float[M, 4] share."""
    ox = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    oy = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    meets = lambda i, j: np.abs(a[:, None, i] - b[None, :, j]) < EPS  # noqa: E731
    vertical, horizontal = meets(2, 0) | meets(0, 2), meets(3, 1) | meets(1, 3)
    return np.where(vertical, np.maximum(oy, 0), 0) + np.where(horizontal, np.maximum(ox, 0), 0)


def _slot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """bool[N]: whether rectangles a float[N, 4] run alongside one of b float[M, 4] with a strip
    narrower than a room between them (a double wall with nothing usable in it)."""
    d = np.maximum(b[None, :, :2] - a[:, None, 2:], a[:, None, :2] - b[None, :, 2:])  # [N, M, 2]
    beside = np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2])
    narrow = (d > EPS) & (d < ROOM_SIZES["hallway"][0][0] - EPS) & (beside[..., ::-1] > EPS)
    return narrow.any((1, 2))


def _touching(parent: np.ndarray, sizes, rects: np.ndarray) -> np.ndarray:
    """float[N, 4]: candidate rectangles of the given (w, d) ``sizes`` (either way round) against
    each side of ``parent``, sharing at least ``MIN_SHARED`` of it, with an edge lined up with an
    existing room edge or centred on the parent."""
    px0, py0, px1, py1 = parent
    xs, ys = np.unique(rects[:, [0, 2]]), np.unique(rects[:, [1, 3]])
    out = []
    for a, b in sizes:
        for w, d in ((a, b), (b, a)):
            for lo, hi, coords, make in (
                (px0, px1, xs, lambda t, w=w, d=d: [(t, py1, t + w, py1 + d), (t, py0 - d, t + w, py0)]),
                (py0, py1, ys, lambda t, w=w, d=d: [(px1, t, px1 + d, t + w), (px0 - d, t, px0, t + w)]),
            ):
                ts = np.concatenate([coords, coords - w, [_q(0.5 * (lo + hi - w))]])
                shared = np.minimum(ts + w, hi) - np.maximum(ts, lo)
                for t in np.unique(ts[shared >= MIN_SHARED - EPS]):
                    out += make(float(t))
    return np.round(np.array(out, float).reshape(-1, 4), 4)


def _layout(types: list[str], rng) -> tuple[np.ndarray, list[int]]:
    """Place the rooms (see the module docstring).

    Returns:
      rects: float[n, 4] (x0, y0, x1, y1) per room, wall centre lines, on the 5 cm lattice.
      parents: the room each room's first door leads to (-1 for the living room).
    """
    private = [t for t in types if t in ("bedroom", "office", "bathroom")]
    hall_len = np.clip(_q(0.5 * sum(np.mean(ROOM_SIZES[t][0]) for t in private) + 0.6, 0.1), 3.0, 9.0)
    rects, parents = np.zeros((0, 4)), []
    for i, room_type in enumerate(types):
        big = room_type == "bedroom" and "bedroom" not in types[:i]
        if room_type == "hallway":
            sizes = [(_q(rng.uniform(1.2, 1.6), 0.1), float(hall_len))]
        else:
            sizes = [_room_size(room_type, rng, big) for _ in range(3)]
        if i == 0:
            rects = np.array([[0.0, 0.0, sizes[0][1], sizes[0][0]]])
            parents.append(-1)
            continue
        tiers = [[j for j in range(i) if types[j] == t] for t in _OPENS_ONTO[room_type]]
        tiers += [[j for j in range(i) if types[j] != "bathroom"], list(range(i))]
        for tier in tiers:
            best = None
            for j in tier:
                cands = _touching(rects[j], sizes, rects)
                cands = cands[~_overlap(cands, rects).any(1) & ~_slot(cands, rects)]
                if not len(cands):
                    continue
                lo = np.minimum(rects[:, :2].min(0), cands[:, :2])
                hi = np.maximum(rects[:, 2:].max(0), cands[:, 2:])
                growth = np.prod(hi - lo, 1) - np.prod(rects[:, 2:].max(0) - rects[:, :2].min(0))
                cost = growth - 2.0 * _shared_length(cands, rects).sum(1) + rng.uniform(0, 3, len(cands))
                k = int(np.argmin(cost))
                if best is None or cost[k] < best[0]:
                    best = (cost[k], j, cands[k])
            if best is not None:
                break
        rects = np.vstack([rects, best[2]])
        parents.append(best[1])
    return rects, parents


def _shared_segment(a: np.ndarray, b: np.ndarray):
    """The wall rooms ``a`` and ``b`` share as (axis, c, lo, hi): the line x = c (axis 0) or
    y = c (axis 1) from lo to hi; ``None`` if they share less than ``MIN_SHARED``."""
    for axis, (a_lo, a_hi, b_lo, b_hi) in ((0, (a[0], a[2], b[0], b[2])), (1, (a[1], a[3], b[1], b[3]))):
        for c in (a_lo, a_hi):
            if abs(c - b_lo) < EPS or abs(c - b_hi) < EPS:
                o = 1 - axis
                lo, hi = max(a[o], b[o]), min(a[o + 2], b[o + 2])
                if hi - lo >= MIN_SHARED - EPS:
                    return axis, float(c), float(lo), float(hi)
    return None


def _door_on(segment, rng, height: float, rooms: tuple[int, int]) -> Door:
    """A door 0.8 to 1.0 m wide on ``segment`` (axis, c, lo, hi), often near one end (as real doors
    are, leaving the wall for furniture) but at least ``DOOR_MARGIN`` from both."""
    axis, c, lo, hi = segment
    width = _q(min(rng.uniform(0.8, 1.0), hi - lo - 2 * DOOR_MARGIN))
    free = max(0.0, hi - lo - 2 * DOOR_MARGIN - width)
    if rng.random() < 0.6:
        offset = rng.uniform(0, min(0.3, free))
        start = lo + DOOR_MARGIN + offset if rng.random() < 0.5 else hi - DOOR_MARGIN - width - offset
    else:
        start = lo + DOOR_MARGIN + rng.uniform(0, free)
    start = min(max(_q(start), lo + DOOR_MARGIN), hi - DOOR_MARGIN - width)
    a, b = (c, start), (c, start + width)
    if axis == 1:
        a, b = a[::-1], b[::-1]
    return Door(tuple(map(float, np.round(a, 4))), tuple(map(float, np.round(b, 4))), height, rooms)


def _exterior_segments(i: int, rects: np.ndarray) -> list[tuple]:
    """Room ``i``'s stretches of wall that no other room shares, as (axis, c, lo, hi)."""
    r = rects[i]
    out = []
    for axis, c in ((0, r[0]), (0, r[2]), (1, r[1]), (1, r[3])):
        o = 1 - axis
        covered = []
        for j, s in enumerate(rects):
            if j != i and (abs(s[axis] - c) < EPS or abs(s[axis + 2] - c) < EPS):
                covered.append((max(s[o], r[o]), min(s[o + 2], r[o + 2])))
        edges = sorted({r[o], r[o + 2], *[v for iv in covered for v in iv if r[o] <= v <= r[o + 2]]})
        for lo, hi in zip(edges[:-1], edges[1:]):
            if not any(a <= 0.5 * (lo + hi) <= b for a, b in covered):
                out.append((axis, float(c), float(lo), float(hi)))
    return out


def _doors(rects: np.ndarray, types: list[str], parents: list[int], rng, height: float) -> list[Door]:
    """A door from each room to its parent, a second opening between some adjacent public rooms,
    and a front door from the hallway (else the living room) to the outside."""
    doors, linked = [], set()
    for i, j in enumerate(parents):
        if j >= 0:
            doors.append(_door_on(_shared_segment(rects[i], rects[j]), rng, height, (j, i)))
            linked.add((min(i, j), max(i, j)))
    for i in range(len(types)):
        for j in range(i + 1, len(types)):
            if (i, j) in linked or types[i] not in _PUBLIC or types[j] not in _PUBLIC:
                continue
            segment = _shared_segment(rects[i], rects[j])
            if segment is not None and rng.random() < 0.6:
                doors.append(_door_on(segment, rng, height, (i, j)))
    hub = types.index("hallway") if "hallway" in types else 0
    outside = [s for s in _exterior_segments(hub, rects) if s[3] - s[2] >= 1.4 - EPS]
    if outside:
        doors.append(_door_on(max(outside, key=lambda s: s[3] - s[2]), rng, height, (hub, -1)))
    return doors


def _walls(rects: np.ndarray, height: float) -> list[Wall]:
    """Walls along every room edge: stretches two rooms share are interior, the rest exterior."""
    lines: dict[tuple[int, float], list[tuple[float, float]]] = {}
    for x0, y0, x1, y1 in rects:
        for axis, c, span in ((0, x0, (y0, y1)), (0, x1, (y0, y1)), (1, y0, (x0, x1)),
                              (1, y1, (x0, x1))):
            lines.setdefault((axis, round(float(c), 4)), []).append(span)
    walls = []
    for (axis, c), spans in lines.items():
        edges = sorted({v for s in spans for v in s})
        pieces = []  # (lo, hi, thickness), merged while the kind stays the same
        for lo, hi in zip(edges[:-1], edges[1:]):
            n = sum(a <= 0.5 * (lo + hi) <= b for a, b in spans)
            if n == 0:
                continue
            t = INTERIOR_WALL if n > 1 else EXTERIOR_WALL
            if pieces and abs(pieces[-1][1] - lo) < EPS and pieces[-1][2] == t:
                pieces[-1] = (pieces[-1][0], hi, t)
            else:
                pieces.append((lo, hi, t))
        for lo, hi, t in pieces:
            a, b = ((c, lo), (c, hi)) if axis == 0 else ((lo, c), (hi, c))
            walls.append(Wall(tuple(map(float, a)), tuple(map(float, b)), t, height))
    return walls


# ---------------------------------------------------------------------------- furnishing


@dataclasses.dataclass(eq=False)
class _Item:
    """A placed object: footprint ``rect`` float[4] (x0, y0, x1, y1), heights z0..z1, yaw (a
    multiple of 90 degrees), the item it rests on, and whether the room needs it."""

    category: str
    rect: np.ndarray
    z0: float
    z1: float
    yaw: float
    parent: "_Item | None" = None
    essential: bool = False
    cells: np.ndarray | None = dataclasses.field(default=None, repr=False)  # its room's raster cache

    @property
    def centre(self) -> np.ndarray:
        """float[2]: the footprint's centre."""
        return 0.5 * (self.rect[:2] + self.rect[2:])

    @property
    def width(self) -> float:
        """The extent along its own x axis (across its front)."""
        extent = self.rect[2:] - self.rect[:2]
        return float(extent[0] if abs(math.sin(self.yaw)) < 0.5 else extent[1])


class _Zone(NamedTuple):
    """Floor kept free of obstacles up to ``z1``: in front of a door or of a piece of furniture."""

    rect: np.ndarray
    z1: float
    owner: "_Item | None"


class _Part(NamedTuple):
    """One piece of a furniture group, in the group's local frame: p along the wall (from the
    anchor) and q out of it, or an island's own axes.

    Attributes:
      lo, hi: (p, q) corners of its footprint.
      h, z0: height and bottom height.
      face: local (p, q) direction its front points (default: away from the wall).
      frame: 0 the group's wall, 1 the opposite wall (seen from there, q out of that wall).
      zone: depth of floor kept free in front of it.
      on: index of the part of the group it rests on.
    """

    category: str
    lo: tuple[float, float]
    hi: tuple[float, float]
    h: float
    z0: float = 0.0
    face: tuple[int, int] = (0, 1)
    frame: int = 0
    zone: float = 0.0
    on: int = -1
    essential: bool = False


def _local_rect(R: np.ndarray, lo, hi) -> np.ndarray:
    """float[4]: the world-axis rectangle of local corners lo, hi under the signed permutation R."""
    corners = R @ np.array([lo, hi], float).T
    return np.concatenate([corners.min(1), corners.max(1)])


def _zone_corners(part: _Part):
    """The local corners of the zone in front of ``part``."""
    (p0, q0), (p1, q1), z = part.lo, part.hi, part.zone
    return {(0, 1): ((p0, q1), (p1, q1 + z)), (0, -1): ((p0, q0 - z), (p1, q0)),
            (1, 0): ((p1, q0), (p1 + z, q1)), (-1, 0): ((p0 - z, q0), (p0, q1))}[part.face]


def _prefer(kind: str, a: np.ndarray, b: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Scores float[N] of groups spanning a..b along a wall spanning lo..hi: ``centre`` of the
    wall, ``corner`` of the room, or ``any``."""
    if kind == "centre":
        return -np.abs(0.5 * (a + b) - 0.5 * (lo + hi)) / max(hi - lo, 1.0)
    if kind == "corner":
        return -np.minimum(a - lo, hi - b)
    return np.zeros(len(a))


class _Room:
    """One room's furniture while it is placed; world coordinates, rectangles (x0, y0, x1, y1)."""

    def __init__(self, room_id: int, room_type: str, rect: np.ndarray, doors, bare: Scene):
        self.id, self.type = room_id, room_type
        g = bare.grid
        (H, W), c, (ox, oy) = g.shape, g.cell_size, g.origin
        j0, j1 = max(0, int((rect[0] - _WINDOW - ox) / c)), min(W, int((rect[2] + _WINDOW - ox) / c) + 1)
        i0, i1 = max(0, int((rect[1] - _WINDOW - oy) / c)), min(H, int((rect[3] + _WINDOW - oy) / c) + 1)
        self._grid, self._window = (g.shape, c, g.origin), (slice(i0, i1), slice(j0, j1))
        self._bare_free = bare.free[self._window]
        self._mine = bare.room[self._window] == room_id
        self._radius = bare.agent_radius
        self.inner = np.asarray(rect, float) + [INSET, INSET, -INSET, -INSET]
        self.area = float(np.prod(self.inner[2:] - self.inner[:2]))
        self.door_zones = []
        for d in doors:
            (ax, ay), (bx, by) = d.a, d.b
            if abs(ax - bx) < EPS:  # on a wall x = const: the zone runs along x into the room
                side = 3 if abs(ax - rect[0]) < EPS else 1
                t0, t1 = sorted((ay, by))
            else:
                side = 0 if abs(ay - rect[1]) < EPS else 2
                t0, t1 = sorted((ax, bx))
            origin = self._origins(side, np.zeros(1))[0]
            zone = np.tile(origin, 2) + _local_rect(_WALL_R[side], (t0 - 0.1, -INSET),
                                                    (t1 + 0.1, DOOR_CLEAR))
            self.door_zones.append(_Zone(zone, d.height + 0.1, None))
        self.reset()

    def reset(self) -> None:
        """Remove all furniture."""
        self.items: list[_Item] = []
        self.zones: list[_Zone] = list(self.door_zones)

    # -- geometry of the walls

    def _span(self, side: int) -> tuple[float, float]:
        """(lo, hi) of the inner wall face ``side`` along the wall."""
        x0, y0, x1, y1 = self.inner
        return (x0, x1) if side in (0, 2) else (y0, y1)

    def _depth(self, side: int) -> float:
        """The room's inner depth seen from wall ``side``."""
        x0, y0, x1, y1 = self.inner
        return y1 - y0 if side in (0, 2) else x1 - x0

    def _origins(self, side: int, ts: np.ndarray) -> np.ndarray:
        """float[N, 2]: world origins of wall ``side``'s frame anchored at ``ts`` along it."""
        x0, y0, x1, y1 = self.inner
        fixed = np.full(len(ts), (y0, x1, y1, x0)[side])
        return np.stack([ts, fixed] if side in (0, 2) else [fixed, ts], 1)

    # -- checks

    def fits(self, rects: np.ndarray, z0: float, z1: float, skip_zones=()) -> np.ndarray:
        """bool[N]: which footprints ``rects`` float[N, 4] spanning heights z0..z1 lie inside the
        room, hit no object and no kept-free zone (but those of ``skip_zones`` categories), and
        leave every gap to a wall or an obstacle closed or walkable, if they block."""
        inn = self.inner
        ok = np.all(rects[:, :2] >= inn[:2] - EPS, 1) & np.all(rects[:, 2:] <= inn[2:] + EPS, 1)
        blocking = _blocks(z0, z1)
        if self.items:
            boxes = np.array([it.rect for it in self.items])
            zs = np.array([(it.z0, it.z1) for it in self.items])
            stacked = (zs[:, 0] < z1 - EPS) & (z0 < zs[:, 1] - EPS)
            ok &= ~_overlap(rects, boxes[stacked]).any(1)
            if blocking:
                obstacles = np.array([_blocks(*z) for z in zs])
                ok &= ~_ajar(_gap(rects, boxes[obstacles])).any(1)
        zones = [z.rect for z in self.zones if z0 < z.z1 and z1 > MAX_CLIMB
                 and not (z.owner is not None and z.owner.category in skip_zones)]
        if zones:
            ok &= ~_overlap(rects, np.array(zones)).any(1)
        if blocking:
            walls = np.stack([rects[:, 0] - inn[0], rects[:, 1] - inn[1], inn[2] - rects[:, 2],
                              inn[3] - rects[:, 3]], 1)
            ok &= ~_ajar(walls).any(1)
        return ok

    def clear(self, rects: np.ndarray) -> np.ndarray:
        """bool[N]: which zones ``rects`` float[N, 4] lie inside the room with no obstacle on them."""
        inn = self.inner
        ok = np.all(rects[:, :2] >= inn[:2] - EPS, 1) & np.all(rects[:, 2:] <= inn[2:] + EPS, 1)
        boxes = [it.rect for it in self.items if _blocks(it.z0, it.z1)]
        if boxes:
            ok &= ~_overlap(rects, np.array(boxes)).any(1)
        return ok

    # -- placing groups

    def _feasible(self, parts, frames, skip_zones) -> np.ndarray:
        """int[K]: the anchors (indices into the frames' origins) where every part fits."""
        live = np.arange(len(frames[0][1]))
        for part in parts:
            R, origins = frames[part.frame]
            base = np.tile(origins[live], 2)
            rects = base + _local_rect(R, part.lo, part.hi)
            keep = self.fits(rects, part.z0, part.z0 + part.h, skip_zones)
            if part.zone:
                keep &= self.clear(base + _local_rect(R, *_zone_corners(part)))
            live = live[keep]
            if not len(live):
                break
        return live

    def _build(self, parts, frames, k: int) -> list[_Item]:
        """The parts of a group at anchor ``k`` as items, not yet added."""
        items = []
        for part in parts:
            R, origins = frames[part.frame]
            rect = np.tile(origins[k], 2) + _local_rect(R, part.lo, part.hi)
            parent = items[part.on] if part.on >= 0 else None
            items.append(_Item(part.category, rect, part.z0, part.z0 + part.h,
                               _yaw(R @ np.array(part.face)), parent, part.essential))
        return items

    def _commit(self, parts, frames, k: int) -> list[_Item]:
        """Add the parts of a group at anchor ``k``, and the zones kept free in front of them."""
        items = self._build(parts, frames, k)
        for part, item in zip(parts, items):
            self.items.append(item)
            if part.zone:
                R, origins = frames[part.frame]
                zone = np.tile(origins[k], 2) + _local_rect(R, *_zone_corners(part))
                self.zones.append(_Zone(zone, AGENT_HEIGHT, item))
        return items

    def _choose(self, parts, options):
        """The best-scored anchor that leaves the room's walkable floor in one piece.

        Args:
          options: (score float[K], frames, live int[K]) per frame set.

        Returns:
          (frames, k) or ``None`` when none of the ``_TRIES`` best candidates keeps the room whole.
        """
        ranked = sorted(((s, n, k) for n, (score, _, live) in enumerate(options)
                         for s, k in zip(score, live)), key=lambda c: -c[0])
        for _, n, k in ranked[:_TRIES]:
            frames = options[n][1]
            if self.walkable_in_one_piece(self._build(parts, frames, k)):
                return frames, k
        return None

    def _cells(self, item: _Item) -> np.ndarray:
        """bool[h, w]: the cells of the room's window under ``item``, exactly as ``Scene.build``
        rasterises it (the same SceneObject footprint on the whole grid)."""
        if item.cells is None:
            item.cells = polygon_mask(_scene_object(item).footprint(), *self._grid)[self._window]
        return item.cells

    def walkable_in_one_piece(self, extra) -> bool:
        """Whether the room's navigable cells (``Scene.build``'s rule, on the house grid near the
        room) form one component with its furniture and the items ``extra`` in place."""
        free = self._bare_free.copy()
        for it in self.items + extra:
            if _blocks(it.z0, it.z1):
                free &= ~self._cells(it)
        clearance = ndimage.distance_transform_edt(free) * self._grid[1] - 0.5 * self._grid[1]
        labels, _ = ndimage.label(free & (clearance >= self._radius - 1e-6))
        return len(np.unique(labels[self._mine & (labels > 0)])) <= 1

    def along_wall(self, parts, rng, prefer: str = "any", sides=range(4), min_depth: float = 0.0,
                   skip_zones=(), noise: float = _NOISE):
        """Place a group with its back to a wall (frame-1 parts against the opposite wall).

        Returns:
          (items, frame) with frame (R, origin) the chosen wall frame, or ``None`` if it fits nowhere.
        """
        pmin, pmax = min(p.lo[0] for p in parts), max(p.hi[0] for p in parts)
        options = []
        for side in sides:
            lo, hi = self._span(side)
            ts = np.arange(lo - pmin, hi - pmax + EPS, STEP)
            if self._depth(side) < min_depth - EPS or not len(ts):
                continue
            opposite = (side + 2) % 4
            frames = [(_WALL_R[side], self._origins(side, ts)),
                      (_WALL_R[opposite], self._origins(opposite, ts))]
            live = self._feasible(parts, frames, skip_zones)
            if len(live):
                score = _prefer(prefer, ts[live] + pmin, ts[live] + pmax, lo, hi)
                options.append((score + noise * rng.random(len(live)), frames, live))
        chosen = self._choose(parts, options)
        if chosen is None:
            return None
        frames, k = chosen
        return self._commit(parts, frames, k), (frames[0][0], frames[0][1][k])

    def island(self, parts, rng):
        """Place a group about a centre anywhere in the room (on a 10 cm lattice), its local axes
        either way round, preferring the room's middle. Returns the items or ``None``."""
        x0, y0, x1, y1 = self.inner
        xs, ys = np.meshgrid(np.arange(x0, x1 + EPS, 0.1), np.arange(y0, y1 + EPS, 0.1))
        centres = np.stack([xs.ravel(), ys.ravel()], 1)
        options = []
        for R in (_WALL_R[0], _ROT90):
            frames = [(R, centres)]
            live = self._feasible(parts, frames, ())
            if len(live):
                score = -np.hypot(*(centres[live] - 0.5 * (self.inner[:2] + self.inner[2:])).T)
                options.append((score + _NOISE * rng.random(len(live)), frames, live))
        chosen = self._choose(parts, options)
        return None if chosen is None else self._commit(parts, *chosen)

    def place_in(self, frame, parts):
        """Place a group at one given frame (R, origin); the items or ``None``."""
        frames = [(frame[0], np.asarray(frame[1], float)[None])]
        live = self._feasible(parts, frames, ())
        chosen = self._choose(parts, [(np.zeros(len(live)), frames, live)])
        return None if chosen is None else self._commit(parts, *chosen)

    def against(self, category, w, d, h, rng, *, prefer="any", z0=0.0, zone=0.0, essential=False,
                noise=_NOISE):
        """One object of width ``w`` and depth ``d`` with its back to a wall; the item or ``None``."""
        part = _Part(category, (0, 0), (w, d), h, z0, zone=zone, essential=essential)
        placed = self.along_wall([part], rng, prefer, noise=noise)
        return None if placed is None else placed[0][0]

    def near(self, item: _Item, parts):
        """Place a group in ``item``'s own frame (origin its centre, +q its front)."""
        return self.place_in((_rot(item.yaw), item.centre), parts)

    def child(self, parent: _Item, category: str, size, at=(0.0, 0.0)):
        """Put an object of ``size`` (w, d, h) on ``parent``'s top at ``at`` in the parent's frame,
        facing the same way; the item, or ``None`` if it would overhang or hit something."""
        w, d, h = size
        centre = parent.centre + _rot(parent.yaw) @ np.asarray(at, float)
        half = 0.5 * np.abs(_rot(parent.yaw) @ np.array([w, d]))
        rect = np.concatenate([centre - half, centre + half])
        z0 = parent.z1
        if np.any(rect[:2] < parent.rect[:2] - EPS) or np.any(rect[2:] > parent.rect[2:] + EPS):
            return None
        others = [it.rect for it in self.items if it.z0 < z0 + h - EPS and z0 < it.z1 - EPS]
        if others and _overlap(rect[None], np.array(others)).any():
            return None
        item = _Item(category, rect, z0, z0 + h, parent.yaw, parent)
        self.items.append(item)
        return item

    def remove(self, item: _Item) -> None:
        """Remove ``item`` and everything resting on it."""
        doomed = {id(item)}
        for it in self.items:  # parents precede their children
            if it.parent is not None and id(it.parent) in doomed:
                doomed.add(id(it))
        self.items = [it for it in self.items if id(it) not in doomed]


# ---------------------------------------------------------------------------- room recipes


def _plant(room: _Room, rng, essential: bool = False):
    """A potted plant in a corner."""
    s = _size(rng, 0.3, 0.45)
    return room.against("plant", s, s, _size(rng, 0.6, 1.4), rng, prefer="corner", essential=essential)


def _pictures(room: _Room, rng, count: int) -> None:
    """Up to ``count`` pictures hung high (their bottom above the agent) on free walls."""
    for _ in range(count):
        room.against("picture", _size(rng, 0.4, 1.0), 0.03, _size(rng, 0.35, 0.7), rng,
                     z0=_size(rng, 1.1, 1.35), noise=1.0)


def _picture_above(room: _Room, frame, p_mid: float, low: float, rng) -> None:
    """A picture centred at ``p_mid`` on the wall of ``frame``, above height ``low``."""
    w, h = _size(rng, 0.6, 1.0), _size(rng, 0.4, 0.6)
    room.place_in(frame, [_Part("picture", (p_mid - 0.5 * w, 0), (p_mid + 0.5 * w, 0.03), h,
                                z0=max(1.1, _q(low + 0.3, 0.01)))])


def _chair_size(rng) -> tuple[float, float, float]:
    """(width, depth, height) of a dining or desk chair."""
    return _size(rng, 0.44, 0.5), _size(rng, 0.48, 0.55), _size(rng, 0.85, 0.95)


def _dining_parts(rng, seats: int, essential: bool) -> list[_Part]:
    """A dining table with ``seats`` (2, 4 or 6) chairs along its long sides facing it, in the
    table's frame (origin at its centre, its length along p)."""
    length = {2: _size(rng, 0.7, 0.9), 4: _size(rng, 1.2, 1.4), 6: _size(rng, 1.6, 1.8)}[seats]
    width = _size(rng, 0.7, 0.8) if seats == 2 else _size(rng, 0.85, 0.95)
    cw, cd, ch = _chair_size(rng)
    parts = [_Part("table", (-0.5 * length, -0.5 * width), (0.5 * length, 0.5 * width),
                   _size(rng, 0.72, 0.76), essential=essential)]
    per_side = max(1, seats // 2)
    for sign in (1, -1):
        for k in range(per_side):
            p = -0.5 * length + (k + 0.5) * length / per_side
            q0, q1 = 0.5 * width + 0.05, 0.5 * width + 0.05 + cd
            if sign < 0:
                q0, q1 = -q1, -q0
            parts.append(_Part("chair", (p - 0.5 * cw, q0), (p + 0.5 * cw, q1), ch, face=(0, -sign)))
    return parts


def _dining_table(room: _Room, rng, seat_options, essential: bool = False) -> _Item | None:
    """The largest dining group of ``seat_options`` that fits, with plates and a vase on the table."""
    for seats in seat_options:
        parts = _dining_parts(rng, seats, essential)
        items = room.island(parts, rng)
        if items:
            table = items[0]
            if rng.random() < 0.5:
                half = 0.5 * (parts[0].hi[1] - parts[0].lo[1])
                for part in parts[1:]:
                    p = 0.5 * (part.lo[0] + part.hi[0])
                    at = (p, math.copysign(half - 0.16, part.lo[1]))
                    room.child(table, "tableware", (0.24, 0.24, 0.03), at)
            if rng.random() < 0.7:
                room.child(table, "vase", (0.14, 0.14, 0.3))
            return table
    return None


def _desk(room: _Room, rng, essential: bool = False) -> _Item | None:
    """A desk against a wall with its chair pulled up, a lamp, a laptop, maybe a monitor and a book."""
    dw, dd, dh = _size(rng, 1.1, 1.6), _size(rng, 0.6, 0.75), _size(rng, 0.73, 0.76)
    cw, cd, ch = _chair_size(rng)
    placed = room.along_wall(
        [_Part("desk", (0, 0), (dw, dd), dh, essential=essential),
         _Part("chair", (0.5 * (dw - cw), dd + 0.1), (0.5 * (dw + cw), dd + 0.1 + cd), ch,
               face=(0, -1), essential=essential)], rng)
    if placed is None:
        return None
    desk = placed[0][0]
    room.child(desk, "lamp", (0.18, 0.18, 0.45), (0.5 * dw - 0.12, -0.5 * dd + 0.12))
    room.child(desk, "laptop", (0.34, 0.24, 0.02), (0, 0.5 * dd - 0.15))
    if rng.random() < 0.5:
        room.child(desk, "tv_monitor", (0.55, 0.18, 0.4), (0, -0.5 * dd + 0.12))
    if rng.random() < 0.5:
        room.child(desk, "book", (0.16, 0.24, 0.04), (-0.5 * dw + 0.12, -0.5 * dd + 0.15))
    return desk


def _living_room(room: _Room, rng, house: dict) -> None:
    """Sofa facing a TV on its stand across the room, a rug and a coffee table between them, an
    armchair beside; lamp, plants, shelf, pictures, and a dining table if the house has no
    dining room."""
    sw, sd, sh = _size(rng, 1.8, 2.3), _size(rng, 0.85, 0.95), _size(rng, 0.8, 0.9)
    tw, td, th = _size(rng, 1.2, 1.8), _size(rng, 0.4, 0.5), _size(rng, 0.45, 0.6)
    rw, rd = _size(rng, max(sw, 2.0), 2.6), _size(rng, 1.4, 1.7)
    cw, cd, ch = _size(rng, 0.9, 1.2), _size(rng, 0.5, 0.6), _size(rng, 0.4, 0.45)
    aw, ah = _size(rng, 0.75, 0.85), _size(rng, 0.8, 0.9)
    shifts = (0, 0.4, -0.4, 0.8, -0.8)  # of the TV from the sofa's axis: at most ~15 degrees off
    variants = [(1, 1, 0), (1, -1, 0)] + [(1, 0, v) for v in shifts] + [(0, 0, v) for v in shifts]
    core = None
    tries = [(size, v) for size in ((sw, tw), (1.5, 1.0)) for v in variants]  # then a loveseat
    for (sw, tw), (table, armchair, shift) in tries:
        mid, q_table = 0.5 * sw, sd + 0.3  # knee room, too narrow to walk: no sliver passage
        parts = [_Part("sofa", (0, 0), (sw, sd), sh, zone=0.45 if table else 1.0, essential=True),
                 _Part("tv_stand", (mid + shift - 0.5 * tw, 0), (mid + shift + 0.5 * tw, td), th,
                       frame=1, essential=True)]
        depth = sd + td + 2.2
        if table:
            parts += [_Part("rug", (mid - 0.5 * rw, sd + 0.05), (mid + 0.5 * rw, sd + 0.05 + rd), 0.01),
                      _Part("table", (mid - 0.5 * cw, q_table), (mid + 0.5 * cw, q_table + cd), ch,
                            z0=0.01, on=2)]
            depth = max(depth, q_table + cd + PASSAGE + td, sd + 0.1 + rd + td)
        if armchair:  # beside the rug, turned towards the coffee table
            p0 = mid + 0.5 * rw + 0.05 if armchair > 0 else mid - 0.5 * rw - 0.05 - aw
            qm = q_table + 0.5 * cd
            parts.append(_Part("chair", (p0, qm - 0.5 * aw), (p0 + aw, qm + 0.5 * aw), ah,
                               face=(-armchair, 0)))
        core = room.along_wall(parts, rng, prefer="centre", min_depth=depth)
        if core:
            break
    if core:
        (sofa, stand, *rest), frame = core
        view = np.concatenate([np.minimum(sofa.rect[:2], stand.rect[:2]),
                               np.maximum(sofa.rect[2:], stand.rect[2:])])
        room.zones.append(_Zone(view, AGENT_HEIGHT, sofa))  # nothing tall between the sofa and the TV
        tv = (min(_size(rng, 0.9, 1.4), tw - 0.1), 0.08, _size(rng, 0.55, 0.8))
        room.child(stand, "tv_monitor", tv, (0, -0.5 * td + 0.12))
        if rng.random() < 0.4:
            room.child(stand, "vase", (0.12, 0.12, 0.25), (0.5 * tw - 0.1, 0.5 * td - 0.1))
        coffee = [it for it in rest if it.category == "table"]
        if coffee and rng.random() < 0.7:
            room.child(coffee[0], str(rng.choice(["book", "vase", "decor"])), (0.2, 0.2, 0.08))
        _picture_above(room, frame, mid, sh, rng)
    else:
        room.against("sofa", sw, sd, sh, rng, prefer="centre", zone=1.0, essential=True)
        stand = room.against("tv_stand", tw, td, th, rng, prefer="centre", essential=True)
        if stand:
            room.child(stand, "tv_monitor", (min(1.4, tw - 0.1), 0.08, 0.6), (0, -0.5 * td + 0.12))
    if rng.random() < 0.7:
        room.against("lamp", 0.35, 0.35, _size(rng, 1.5, 1.7), rng, prefer="corner")
    for _ in range(1 + (rng.random() < 0.5)):
        _plant(room, rng)
    if rng.random() < 0.6:
        room.against("shelf", _size(rng, 0.8, 1.2), _size(rng, 0.3, 0.4), _size(rng, 1.8, 2.0), rng,
                     zone=0.5)
    if not house["dining"] and rng.random() < 0.8:
        _dining_table(room, rng, (4, 2))
    _pictures(room, rng, 1)


def _counter_run(length: float, fridge, sink_w: float, rng) -> list[_Part] | None:
    """Fridge, counters, sink and stove side by side along a wall, ``length`` metres in all (a
    little less when the spare length does not split into counters of at least 0.3 m)."""
    fw, fd, fh = fridge
    rest = length - fw - sink_w - 0.6
    if rest < -EPS:
        return None
    pieces = [_q(c) if c >= 0.3 else 0.0 for c in rng.dirichlet(np.ones(3)) * rest]
    if any(pieces) or rest >= 0.3:
        pieces[int(np.argmax(pieces))] += _q(rest - sum(pieces))
    modules = [("fridge", fw, fd, fh), ("counter", pieces[0], 0.6, 0.9), ("sink", sink_w, 0.6, 0.9),
               ("counter", pieces[1], 0.6, 0.9), ("stove", 0.6, 0.6, 0.9),
               ("counter", pieces[2], 0.6, 0.9)]
    if rng.random() < 0.5:
        modules.reverse()
    parts, p = [], 0.0
    for category, w, d, h in modules:
        if w >= 0.3 - EPS:
            parts.append(_Part(category, (p, 0), (p + w, d), h, zone=0.9,
                               essential=category != "counter"))
            p = round(p + w, 4)
    return parts


def _kitchen(room: _Room, rng, house: dict) -> None:
    """A counter run with fridge, sink and stove (often an L with a second run), wall cabinets,
    a microwave and pots; a small table if the house has no dining room."""
    fridge = (_size(rng, 0.6, 0.75), _size(rng, 0.65, 0.7), _size(rng, 1.75, 1.9))
    sink_w = _size(rng, 0.6, 0.8)
    longest = float(np.max(room.inner[2:] - room.inner[:2]))
    runs = []
    for length in np.arange(_q(min(longest, 4.2)), fridge[0] + sink_w + 0.6 - EPS, -0.3):
        run = room.along_wall(_counter_run(float(length), fridge, sink_w, rng), rng, prefer="corner")
        if run:
            runs.append(run)
            break
    if not runs:
        for category, (w, d, h) in (("fridge", fridge), ("sink", (sink_w, 0.6, 0.9)),
                                    ("stove", (0.6, 0.6, 0.9))):
            room.against(category, w, d, h, rng, prefer="corner", zone=0.9, essential=True)
    elif rng.random() < 0.6:
        side = next(s for s in range(4) if (runs[0][1][0] == _WALL_R[s]).all())
        for length in (2.4, 1.8, 1.2, 0.9):
            run = room.along_wall([_Part("counter", (0, 0), (length, 0.6), 0.9, zone=0.9)], rng,
                                  prefer="corner", sides=((side + 1) % 4, (side + 3) % 4),
                                  skip_zones=("counter", "sink", "stove", "fridge"))
            if run:
                runs.append(run)
                break
    counters = [it for items, _ in runs for it in items if it.category == "counter"]
    if rng.random() < 0.7:
        for counter in counters:
            half = 0.5 * counter.width
            room.near(counter, [_Part("cabinet", (-half, -0.3), (half, 0.05), 0.7, z0=1.45)])
    if counters:
        counters.sort(key=lambda it: -it.width)
        room.child(counters[0], "microwave", (0.5, 0.38, 0.3), (0, -0.08))
        if len(counters) > 1 and rng.random() < 0.6:
            thing = str(rng.choice(["tableware", "food", "kitchenware"]))
            room.child(counters[1], thing, (0.2, 0.2, 0.15))
    for stove in (it for it in room.items if it.category == "stove"):
        room.child(stove, "kitchenware", (0.26, 0.26, 0.15), (-0.13, 0.1))
    if not house["dining"] and rng.random() < 0.8:
        _dining_table(room, rng, (4, 2))
    if rng.random() < 0.5:
        room.against("garbage_can", 0.3, 0.3, 0.45, rng, prefer="corner")


def _bathroom(room: _Room, rng, house: dict) -> None:
    """Toilet and sink, a bathtub or a shower (whichever fits; the first choice is random), a towel,
    maybe a mirror cabinet and a bin."""
    tub = _Part("bathtub", (0, 0), (_size(rng, 1.5, 1.7), _size(rng, 0.7, 0.75)), _size(rng, 0.55, 0.6),
                zone=0.5, essential=True)
    s = _size(rng, 0.8, 0.9)
    shower = _Part("shower", (0, 0), (s, s), _size(rng, 2.0, 2.1), zone=0.5, essential=True)
    toilet = _Part("toilet", (0, 0), (_size(rng, 0.37, 0.42), _size(rng, 0.65, 0.72)),
                   _size(rng, 0.72, 0.8), zone=0.5, essential=True)
    sink = _Part("sink", (0, 0), (_size(rng, 0.5, 0.8), _size(rng, 0.42, 0.5)), _size(rng, 0.82, 0.88),
                 zone=0.5, essential=True)
    fixtures = (tub, shower) if rng.random() < 0.6 else (shower, tub)
    # the spots are drawn at random, so each order gets a few tries; the bath last fits more rooms
    orders = [(f, toilet, sink) for f in fixtures for _ in range(3)]
    orders += [(toilet, sink, f) for f in fixtures[::-1] for _ in range(3)] + [(toilet, sink)]
    for order in orders:
        room.reset()
        placed = {}
        for part in order:
            got = room.along_wall([part], rng, prefer="corner" if part in fixtures else "any")
            if got is None:
                break
            placed[part.category] = got[0][0]
        if len(placed) == len(order):
            break
    basin = placed.get("sink")
    if basin and rng.random() < 0.5:
        w, d = sink.hi
        mirror = _Part("cabinet", (-0.5 * w, -0.5 * d), (0.5 * w, 0.15 - 0.5 * d), 0.6, z0=1.35)
        room.near(basin, [mirror])
    room.against("towel", _size(rng, 0.4, 0.6), 0.05, _size(rng, 0.5, 0.7), rng, z0=1.0)
    if rng.random() < 0.4:
        room.against("garbage_can", 0.25, 0.25, 0.3, rng, prefer="corner")


def _bedroom(room: _Room, rng, house: dict) -> None:
    """A bed with its head against a wall, nightstands beside it and pillows on it; wardrobe, chest
    of drawers, maybe a desk, plant, rug and pictures."""
    bl, bh = _size(rng, 1.95, 2.1), _size(rng, 0.45, 0.6)
    nw, nd, nh = _size(rng, 0.4, 0.5), _size(rng, 0.35, 0.45), _size(rng, 0.5, 0.6)
    widths = (_size(rng, 1.4, 1.8), _size(rng, 0.9, 1.0))
    if room.area < 9.5 and rng.random() < 0.7:
        widths = widths[::-1]
    stands = ((1, 1), (1, 0), (0, 1))
    for bw, (left, right) in [(w, n) for w in widths for n in stands] + [(w, (0, 0)) for w in widths]:
        p = nw + 0.03 if left else 0.0
        parts = [_Part("bed", (p, 0), (p + bw, bl), bh, zone=0.6, essential=True)]
        if left:
            parts.append(_Part("nightstand", (0, 0), (nw, nd), nh))
        if right:
            parts.append(_Part("nightstand", (p + bw + 0.03, 0), (p + bw + 0.03 + nw, nd), nh))
        placed = room.along_wall(parts, rng, prefer="centre")
        if placed:
            break
    if placed:
        (bed, *stands), frame = placed
        pw, pd = min(0.6, bw - 0.2 if bw < 1.3 else 0.5 * bw - 0.1), _size(rng, 0.35, 0.4)
        for x in ((-0.5 * pw - 0.03, 0.5 * pw + 0.03) if bw >= 1.3 else (0.0,)):
            room.child(bed, "pillow", (pw, pd, _size(rng, 0.1, 0.15)), (x, -0.5 * bl + 0.08 + 0.5 * pd))
        for k, stand in enumerate(stands):
            if k == 0 or rng.random() < 0.5:
                room.child(stand, "lamp", (0.2, 0.2, _size(rng, 0.35, 0.5)), (0, -0.05))
            else:
                room.child(stand, "book", (0.16, 0.24, 0.04))
        _picture_above(room, frame, p + 0.5 * bw, bh, rng)
        if rng.random() < 0.6:
            rl, rw = _size(rng, 1.2, 1.6), _size(rng, 0.6, 0.8)
            foot, side = 0.5 * bl + 0.05, 0.5 * bw + 0.05  # at the foot, else along either side
            for lo, hi in (((-0.5 * rl, foot), (0.5 * rl, foot + rw)),
                           ((side, -0.5 * rl), (side + rw, 0.5 * rl)),
                           ((-side - rw, -0.5 * rl), (-side, 0.5 * rl))):
                if room.near(bed, [_Part("rug", lo, hi, 0.01)]):
                    break
    if rng.random() < 0.8:
        room.against("cabinet", _size(rng, 1.0, 1.8), 0.6, _size(rng, 2.0, 2.2), rng, prefer="corner",
                     zone=0.6)
    if rng.random() < 0.5:
        chest = room.against("chest_of_drawers", _size(rng, 0.8, 1.2), _size(rng, 0.45, 0.5),
                             _size(rng, 0.8, 0.9), rng, zone=0.5)
        if chest and rng.random() < 0.5:
            thing = str(rng.choice(["tv_monitor", "vase", "lamp"]))
            room.child(chest, thing, (0.6, 0.1, 0.4), (0, -0.1))
    if room.area >= 11 and rng.random() < 0.3:
        _desk(room, rng)
    if rng.random() < 0.5:
        _plant(room, rng)
    _pictures(room, rng, int(rng.integers(0, 2)))


def _office(room: _Room, rng, house: dict) -> None:
    """A desk with its chair, a lamp, a laptop and maybe a monitor; a shelf, a plant, maybe an
    armchair and a rug, pictures."""
    _desk(room, rng, essential=True)
    room.against("shelf", _size(rng, 0.8, 1.0), _size(rng, 0.3, 0.4), _size(rng, 1.8, 2.0), rng,
                 zone=0.5)
    if rng.random() < 0.8:
        _plant(room, rng)
    if rng.random() < 0.4:
        room.against("chair", _size(rng, 0.75, 0.85), _size(rng, 0.75, 0.85), _size(rng, 0.8, 0.9), rng,
                     prefer="corner")
    if rng.random() < 0.4:
        w, d = _size(rng, 1.2, 1.8), _size(rng, 0.8, 1.2)
        room.island([_Part("rug", (-0.5 * w, -0.5 * d), (0.5 * w, 0.5 * d), 0.01)], rng)
    _pictures(room, rng, 1)


def _dining_room(room: _Room, rng, house: dict) -> None:
    """A table ringed by chairs in the middle, a sideboard with a vase, a plant, pictures."""
    _dining_table(room, rng, (6, 4, 2), essential=True)
    if rng.random() < 0.7:
        board = room.against("cabinet", _size(rng, 1.2, 1.6), 0.45, _size(rng, 0.8, 0.9), rng, zone=0.5)
        if board and rng.random() < 0.6:
            room.child(board, "vase", (0.15, 0.15, 0.35))
    if rng.random() < 0.7:
        _plant(room, rng)
    _pictures(room, rng, int(rng.integers(1, 3)))


def _hallway(room: _Room, rng, house: dict) -> None:
    """Mostly clear: a plant at an end, maybe a low cabinet, a runner rug, pictures."""
    if rng.random() < 0.7:
        _plant(room, rng)
    if rng.random() < 0.5:
        room.against("cabinet", _size(rng, 0.8, 1.0), _size(rng, 0.3, 0.35), _size(rng, 0.8, 1.0), rng,
                     zone=0.6)
    x0, y0, x1, y1 = room.inner
    long, short = max(x1 - x0, y1 - y0), min(x1 - x0, y1 - y0)
    if rng.random() < 0.6 and long > 1.6:
        length, width = _q(min(long - 0.6, 3.0)), _q(min(0.8, short - 0.4))
        runner = _Part("rug", (-0.5 * length, -0.5 * width), (0.5 * length, 0.5 * width), 0.01)
        room.island([runner], rng)
    _pictures(room, rng, int(rng.integers(1, 3)))


_RECIPES = {"living_room": _living_room, "hallway": _hallway, "dining_room": _dining_room,
            "kitchen": _kitchen, "bedroom": _bedroom, "office": _office, "bathroom": _bathroom}


def _ensure_goals(rooms: list[_Room], rng) -> None:
    """Add a plant and a chair where the recipes left the house without one."""
    present = {it.category for room in rooms for it in room.items}
    dry = [r for r in rooms if r.type != "bathroom"]
    if "plant" not in present and not any(_plant(r, rng, essential=True) for r in dry):
        for room in rooms:
            surfaces = [it for it in room.items
                        if it.category in ("table", "desk", "counter", "nightstand")]
            if any(room.child(it, "plant", (0.18, 0.18, 0.3)) for it in surfaces):
                break
    if "chair" not in present:
        for room in sorted(rooms, key=lambda r: r.type == "bathroom"):
            if room.against("chair", *_chair_size(rng), rng, essential=True):
                break


# ---------------------------------------------------------------------------- assembly


def _scene_object(it: _Item, room: int = -1, parent: int = 0) -> SceneObject:
    """``it`` as a SceneObject, its numbers rounded to 0.1 mm."""
    extent = it.rect[2:] - it.rect[:2]
    sx, sy = extent if abs(math.sin(it.yaw)) < 0.5 else extent[::-1]
    cx, cy = 0.5 * (it.rect[:2] + it.rect[2:])
    centre = (round(float(cx), 4), round(float(cy), 4), round(0.5 * (it.z0 + it.z1), 4))
    size = (round(float(sx), 4), round(float(sy), 4), round(it.z1 - it.z0, 4))
    return SceneObject(it.category, centre, size, it.yaw, room, parent, "procedural")


def _scene_objects(rooms: list[_Room]) -> list[SceneObject]:
    """The rooms' items as SceneObjects (instance id = 1 + index; parents before children)."""
    items = [(room.id, it) for room in rooms for it in room.items]
    index = {id(it): k + 1 for k, (_, it) in enumerate(items)}
    return [_scene_object(it, room_id, index[id(it.parent)] if it.parent is not None else 0)
            for room_id, it in items]


def _stray_cells(scene: Scene) -> dict[int, np.ndarray]:
    """Rooms with navigable cells outside the house's largest navigable component (or with none),
    mapped to those cells bool[H, W]."""
    labels, n = ndimage.label(scene.navigable)
    main = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1 if n else -1
    bad = {}
    for room in scene.rooms:
        mine = scene.navigable & (scene.room == room.id)
        stray = mine & (labels != main)
        if stray.any() or not mine.any():
            bad[room.id] = stray
    return bad


def _relieve(room: _Room, stray: np.ndarray, grid) -> bool:
    """Remove the obstacle nearest ``stray`` cells bool[H, W], optional ones first; whether any went."""
    obstacles = [it for it in room.items if _blocks(it.z0, it.z1)
                 and (it.parent is None or not _blocks(it.parent.z0, it.parent.z1))]
    if not obstacles:
        return False
    rects = np.array([it.rect for it in obstacles])
    distance = np.zeros(len(obstacles))
    if stray.any():
        ii, jj = np.nonzero(stray)
        xy = np.asarray(grid.origin) + (np.stack([jj, ii], 1) + 0.5) * grid.cell_size
        distance = _gap(rects, np.tile(xy, 2)).min(1)
    # optional before essential, then nearest, then the latest placed
    k = min(range(len(obstacles)), key=lambda k: (obstacles[k].essential, distance[k], -k))
    room.remove(obstacles[k])
    return True


def generate_house(seed: int, *, num_rooms: int | None = None, cell_size: float = 0.05,
                   name: str | None = None) -> Scene:
    """A furnished house (see the module docstring), the same for the same arguments.

    Args:
      seed: seeds ``np.random.default_rng``.
      num_rooms: 3 to 10; by default drawn from that range (the draw is made either way, so
        passing the drawn number gives the same house).
      cell_size: the rasters' cell, metres.
      name: the scene's name, ``procedural_<seed>`` by default.

    Raises:
      ValueError: ``num_rooms`` outside 3..10.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 11))
    if num_rooms is not None:
        if not 3 <= num_rooms <= 10:
            raise ValueError(f"num_rooms must be between 3 and 10, got {num_rooms}")
        n = int(num_rooms)
    name = f"procedural_{seed}" if name is None else name
    types = _program(n, rng)
    rects, parents = _layout(types, rng)
    wall_height, door_height = _q(rng.uniform(2.5, 2.8)), _q(rng.uniform(2.0, 2.1))
    doors = _doors(rects, types, parents, rng, door_height)
    walls = _walls(rects, wall_height)
    rooms = [Room(i, t, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
             for i, (t, (x0, y0, x1, y1)) in enumerate(zip(types, rects))]
    bare = Scene.build(name, rooms, walls, doors, [], cell_size=cell_size)
    furnished = [_Room(i, t, rects[i], [d for d in doors if i in d.rooms], bare)
                 for i, t in enumerate(types)]
    house = {"dining": "dining_room" in types}
    for room in furnished:
        _RECIPES[room.type](room, rng, house)
    _ensure_goals(furnished, rng)
    for _ in range(_REPAIRS):
        scene = Scene.build(name, rooms, walls, doors, _scene_objects(furnished), cell_size=cell_size)
        stray = _stray_cells(scene)
        relieved = [_relieve(furnished[i], cells, scene.grid) for i, cells in stray.items()]
        if not any(relieved):
            break
    return scene


def generate_houses(n: int, seed: int = 0, **kw) -> list[Scene]:
    """``n`` houses, ``generate_house(seed + k, **kw)`` for k in 0..n-1."""
    return [generate_house(seed + k, **kw) for k in range(n)]
