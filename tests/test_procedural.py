"""The procedural house generator: seeded, plausible plans and furniture, every room reachable."""

import math
from collections import Counter, deque

import numpy as np
import pytest
from scipy import ndimage

from eval.world.scenes import Scene
from eval.world.scenes._raster import polygon_mask
from eval.world.scenes.procedural import front_direction, generate_house, generate_houses
from eval.world.scenes.vocabulary import HM3D_GOALS

# (short, long) side ranges per room type, metres between wall centre lines
PLAUSIBLE_ROOMS = {
    "living_room": ((3.5, 6.5), (4.5, 7.5)),
    "hallway": ((1.2, 1.6), (2.5, 10.0)),
    "dining_room": ((2.8, 4.2), (3.0, 5.0)),
    "kitchen": ((2.4, 3.8), (2.8, 5.0)),
    "bedroom": ((2.8, 4.2), (3.0, 5.5)),
    "office": ((2.4, 3.4), (2.8, 4.4)),
    "bathroom": ((1.7, 2.8), (2.0, 3.5)),
}
# category: ((lo, hi) of the longer horizontal side, (lo, hi) of the height)
PLAUSIBLE_OBJECTS = {
    "bed": ((1.9, 2.2), (0.4, 0.7)),
    "sofa": ((1.4, 2.5), (0.7, 1.0)),
    "chair": ((0.4, 0.9), (0.75, 1.0)),
    "table": ((0.5, 2.0), (0.35, 0.8)),
    "nightstand": ((0.3, 0.6), (0.4, 0.7)),
    "toilet": ((0.6, 0.8), (0.65, 0.85)),
    "bathtub": ((1.4, 1.8), (0.5, 0.65)),
    "shower": ((0.75, 1.0), (1.9, 2.2)),
    "fridge": ((0.6, 0.8), (1.6, 2.0)),
    "stove": ((0.55, 0.65), (0.85, 0.95)),
    "tv_monitor": ((0.5, 1.5), (0.3, 0.9)),
    "plant": ((0.15, 0.5), (0.25, 1.5)),
    "desk": ((1.0, 1.7), (0.7, 0.8)),
}


@pytest.fixture(scope="module")
def houses() -> list[Scene]:
    """Two houses of every size from 3 to 10 rooms."""
    return [generate_house(s, num_rooms=3 + s % 8) for s in range(16)]


@pytest.fixture(scope="module")
def default_houses() -> list[Scene]:
    """Houses with the room count left to the generator."""
    return generate_houses(24, seed=100)


# ---------------------------------------------------------------------------- geometry helpers


def _bounds(poly) -> tuple[np.ndarray, np.ndarray]:
    poly = np.asarray(poly, float)
    return poly.min(0), poly.max(0)


def _area(poly: np.ndarray) -> float:
    """Shoelace area of a polygon float[K, 2] (0 for fewer than 3 vertices)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _intersection_area(a: np.ndarray, b: np.ndarray) -> float:
    """Area shared by two convex counter-clockwise polygons (Sutherland-Hodgman clipping)."""
    out = list(map(tuple, a))
    for p, q in zip(b, np.roll(b, -1, 0)):
        def inside(r, p=p, q=q):
            return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]) >= -1e-12
        src, out = out, []
        for r, s in zip(src, src[1:] + src[:1]):
            if inside(s):
                if not inside(r):
                    out.append(_cross(p, q, r, s))
                out.append(s)
            elif inside(r):
                out.append(_cross(p, q, r, s))
        if not out:
            return 0.0
    return _area(np.array(out))


def _cross(p, q, r, s):
    """Where segment r-s crosses the line through p-q."""
    d1, d2 = np.subtract(q, p), np.subtract(s, r)
    t = ((p[0] - r[0]) * d1[1] - (p[1] - r[1]) * d1[0]) / (d2[0] * d1[1] - d2[1] * d1[0])
    return r[0] + t * d2[0], r[1] + t * d2[1]


def _rect_gap(a, b) -> float:
    """Distance between the axis-aligned bounds of two footprints."""
    (alo, ahi), (blo, bhi) = _bounds(a), _bounds(b)
    return float(np.hypot(*np.maximum(0, np.maximum(blo - ahi, alo - bhi))))


def _angle(u, v) -> float:
    """Degrees between two 2D vectors."""
    c = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return math.degrees(math.acos(np.clip(c, -1, 1)))


def _in_room(scene: Scene, room_id: int, category: str):
    """(instance id, object) of the objects of ``category`` in room ``room_id``."""
    return [(k + 1, o) for k, o in enumerate(scene.objects)
            if o.room == room_id and o.category == category]


def _cell(scene: Scene, point) -> tuple[int, int]:
    """(row, column) of the cell holding ``point`` (x, y)."""
    g = scene.grid
    return int((point[1] - g.origin[1]) / g.cell_size), int((point[0] - g.origin[0]) / g.cell_size)


def _floor_standing(o) -> bool:
    return o.parent == 0 and o.z_range[0] < 0.02


# ---------------------------------------------------------------------------- seeding and counts


def test_same_seed_same_house_and_seeds_differ():
    a = generate_house(7).to_dict()
    assert a == generate_house(7).to_dict()
    assert a["name"] == "procedural_7"
    assert a != generate_house(8).to_dict()
    # the room count is drawn even when given, so passing the drawn one changes nothing
    assert generate_house(7, num_rooms=len(a["rooms"])).to_dict() == a


def test_generate_houses_runs_consecutive_seeds():
    scenes = generate_houses(3, seed=5)
    assert [s.name for s in scenes] == ["procedural_5", "procedural_6", "procedural_7"]
    assert scenes[1].to_dict() == generate_house(6).to_dict()
    assert generate_house(5, name="home").name == "home"


def test_room_count_is_the_one_asked_for_or_in_range(houses, default_houses):
    assert [len(s.rooms) for s in houses] == [3 + s % 8 for s in range(16)]
    counts = [len(s.rooms) for s in default_houses]
    assert min(counts) >= 3 and max(counts) <= 10 and len(set(counts)) >= 4
    for bad in (2, 11):
        with pytest.raises(ValueError, match="num_rooms"):
            generate_house(0, num_rooms=bad)


def test_room_types_follow_house_rules(houses, default_houses):
    for scene in houses + default_houses:
        types = Counter(r.room_type for r in scene.rooms)
        n = len(scene.rooms)
        assert set(types) <= set(PLAUSIBLE_ROOMS), types
        assert types["living_room"] == 1 and types["bedroom"] >= 1 and types["bathroom"] >= 1, types
        assert types["kitchen"] == (1 if n >= 4 else 0), types
        assert types["hallway"] <= 1 and (n < 6 or types["hallway"] == 1), types
        assert types["dining_room"] <= 1 and types["office"] <= 1, types
        assert types["bathroom"] <= 1 + types["bedroom"] // 2, types


# ---------------------------------------------------------------------------- the floor plan


def test_rooms_are_plausible_rectangles_that_do_not_overlap(houses):
    for scene in houses:
        for r in scene.rooms:
            lo, hi = _bounds(r.polygon)
            assert len(r.polygon) == 4 and _area(r.polygon) == pytest.approx(np.prod(hi - lo)), r
            short, long_ = sorted(hi - lo)
            (s0, s1), (l0, l1) = PLAUSIBLE_ROOMS[r.room_type]
            assert s0 - 1e-6 <= short <= s1 + 1e-6 and l0 - 1e-6 <= long_ <= l1 + 1e-6, (scene.name, r)
        polys = [np.asarray(r.polygon, float) for r in scene.rooms]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                assert _intersection_area(polys[i], polys[j]) < 1e-6, (scene.name, i, j)
                # rooms side by side either share the wall or leave at least a room's width
                (alo, ahi), (blo, bhi) = _bounds(polys[i]), _bounds(polys[j])
                gap = np.maximum(blo - ahi, alo - bhi)
                beside = np.minimum(ahi, bhi) - np.maximum(alo, blo)
                for axis in (0, 1):
                    if beside[1 - axis] > 1e-6:
                        assert not 1e-6 < gap[axis] < 1.2 - 1e-6, (scene.name, i, j)


def test_walls_and_doors_have_real_sizes(houses):
    for scene in houses:
        assert all(2.5 - 1e-6 <= w.height <= 2.8 + 1e-6 for w in scene.walls)
        assert {round(w.thickness, 3) for w in scene.walls} <= {0.1, 0.2}
        for d in scene.doors:
            assert 0.8 - 1e-6 <= math.dist(d.a, d.b) <= 1.0 + 1e-6, d
            assert 2.0 - 1e-6 <= d.height <= 2.1 + 1e-6, d
        front = [d for d in scene.doors if -1 in d.rooms]
        assert len(front) <= 1
        for d in front:  # it opens onto the outside: floor on one side only
            mid, a, b = 0.5 * np.add(d.a, d.b), np.array(d.a), np.array(d.b)
            n = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a)
            sides = [mid + s * 0.3 * n for s in (1, -1)]
            floor = [scene.floor[_cell(scene, p)] for p in sides]
            assert sorted(floor) == [False, True], (scene.name, d)


def test_doors_sit_in_shared_walls_away_from_corners(houses):
    for scene in houses:
        rooms = {r.id: _bounds(r.polygon) for r in scene.rooms}
        for d in (d for d in scene.doors if -1 not in d.rooms):
            a, b = np.array(d.a), np.array(d.b)
            axis = 0 if abs(a[0] - b[0]) < 1e-9 else 1  # the coordinate that is fixed along the door
            for rid in d.rooms:
                lo, hi = rooms[rid]
                assert min(abs(a[axis] - lo[axis]), abs(a[axis] - hi[axis])) < 1e-6, (scene.name, d)
                o = 1 - axis
                assert min(a[o], b[o]) >= lo[o] + 0.2 - 1e-6, (scene.name, d)
                assert max(a[o], b[o]) <= hi[o] - 0.2 + 1e-6, (scene.name, d)


def test_doors_connect_every_room(houses):
    for scene in houses:
        graph = {r.id: set() for r in scene.rooms}
        for d in scene.doors:
            i, j = d.rooms
            if i >= 0 and j >= 0:
                graph[i].add(j)
                graph[j].add(i)
        seen, todo = {0}, deque([0])
        while todo:
            for j in graph[todo.popleft()] - seen:
                seen.add(j)
                todo.append(j)
        assert seen == set(graph), scene.name


def test_every_room_is_reachable_on_the_navigable_map(houses, default_houses):
    for scene in houses + default_houses:
        labels, _ = ndimage.label(scene.navigable)
        found = set()
        for r in scene.rooms:
            mine = labels[scene.navigable & (scene.room == r.id)]
            assert mine.size >= 50, (scene.name, r.room_type, mine.size)
            found |= set(np.unique(mine).tolist())
        assert len(found) == 1, (scene.name, found)


def test_floor_in_front_of_doors_is_clear(houses):
    for scene in houses:
        g = scene.grid
        for d in scene.doors:
            a, b = np.array(d.a), np.array(d.b)
            u = (b - a) / np.linalg.norm(b - a)
            n = np.array([-u[1], u[0]])
            for sign in (1, -1):  # both sides of the wall, unless that side is outside
                probe = 0.5 * (a + b) + sign * 0.3 * n
                if scene.room[_cell(scene, probe)] < 0:
                    continue
                zone = np.array([a + 0.1 * u + sign * 0.1 * n, b - 0.1 * u + sign * 0.1 * n,
                                 b - 0.1 * u + sign * 0.8 * n, a + 0.1 * u + sign * 0.8 * n])
                cells = polygon_mask(zone, g.shape, g.cell_size, g.origin)
                assert cells.any() and not (scene.obstacle & cells).any(), (scene.name, d)


# ---------------------------------------------------------------------------- objects


def test_objects_lie_inside_their_room_and_off_the_walls(houses):
    for scene in houses:
        rooms = {r.id: _bounds(r.polygon) for r in scene.rooms}
        g = scene.grid
        for o in scene.objects:
            lo, hi = rooms[o.room]
            fp = o.footprint()
            assert np.all(fp >= lo - 1e-6) and np.all(fp <= hi + 1e-6), (scene.name, o)
            cells = polygon_mask(fp, g.shape, g.cell_size, g.origin)
            # thin ones (pictures) may miss every cell centre
            assert cells.any() or min(o.size[:2]) < 2 * g.cell_size, (scene.name, o)
            assert not (cells & scene.wall).any(), (scene.name, o)


def test_floor_objects_do_not_overlap_and_nothing_interpenetrates(houses):
    for scene in houses:
        objs = scene.objects
        for i in range(len(objs)):
            for j in range(i + 1, len(objs)):
                a, b = objs[i], objs[j]
                if a.room != b.room or _rect_gap(a.footprint(), b.footprint()) > 0:
                    continue
                shared = _intersection_area(a.footprint(), b.footprint())
                if _floor_standing(a) and _floor_standing(b):
                    assert shared < 1e-6, (scene.name, a, b)
                (a0, a1), (b0, b1) = a.z_range, b.z_range
                if shared > 1e-6 and min(a1, b1) - max(a0, b0) > 1e-6:
                    assert a.parent == j + 1 or b.parent == i + 1, (scene.name, a, b)


def test_things_rest_on_their_parent(houses):
    rested = Counter()
    for scene in houses:
        for k, o in enumerate(scene.objects):
            if o.parent == 0:
                continue
            assert 0 < o.parent <= k, (scene.name, o)  # parents come first
            p = scene.objects[o.parent - 1]
            (lo, hi), (plo, phi) = _bounds(o.footprint()), _bounds(p.footprint())
            assert np.all(lo >= plo - 1e-3) and np.all(hi <= phi + 1e-3), (scene.name, o, p)
            assert o.z_range[0] == pytest.approx(p.z_range[1], abs=1e-3), (scene.name, o, p)
            rested[(o.category, p.category)] += 1
    for pair in (("pillow", "bed"), ("tv_monitor", "tv_stand"), ("laptop", "desk"),
                 ("lamp", "nightstand")):
        assert rested[pair] > 0, pair


def test_pictures_hang_high_and_block_nothing(houses):
    scene = houses[6]
    pictures = [o for o in scene.objects if o.category in ("picture", "towel")]
    assert pictures and all(o.z_range[0] >= 0.95 for o in pictures)
    data = scene.to_dict()
    data["objects"] = [o for o in data["objects"] if o["category"] not in ("picture", "towel")]
    for o in data["objects"]:
        o["parent"] = 0  # the ids shift; parents do not change the rasters
    assert np.array_equal(Scene.from_dict(data).obstacle, scene.obstacle)


def test_object_sizes_are_plausible(houses):
    seen = set()
    for scene in houses:
        for o in scene.objects:
            if o.category in PLAUSIBLE_OBJECTS:
                (l0, l1), (h0, h1) = PLAUSIBLE_OBJECTS[o.category]
                assert l0 - 1e-6 <= max(o.size[:2]) <= l1 + 1e-6, o
                assert h0 - 1e-6 <= o.size[2] <= h1 + 1e-6, o
                seen.add(o.category)
    assert seen == set(PLAUSIBLE_OBJECTS)


# ---------------------------------------------------------------------------- relations


def test_beds_have_their_head_to_a_wall_a_nightstand_beside_and_pillows(houses):
    beds = 0
    for scene in houses:
        rooms = {r.id: _bounds(r.polygon) for r in scene.rooms}
        for bed_id, bed in (x for r in scene.rooms for x in _in_room(scene, r.id, "bed")):
            beds += 1
            lo, hi = rooms[bed.room]
            front = front_direction(bed)
            head = np.array(bed.center[:2]) - 0.5 * bed.size[1] * front
            # the wall behind the head: the room edge the bed's back faces
            axis = int(np.argmax(np.abs(front)))
            wall = lo[axis] if front[axis] > 0 else hi[axis]
            assert abs(head[axis] - wall) <= 0.15, (scene.name, bed)
            stands = _in_room(scene, bed.room, "nightstand")
            assert any(_rect_gap(bed.footprint(), s.footprint()) <= 0.1 for _, s in stands), bed
            assert any(o.category == "pillow" and o.parent == bed_id for o in scene.objects), bed
    assert beds >= len(houses)


def test_sofa_faces_the_tv_across_the_room(houses):
    for scene in houses:
        (room,) = [r for r in scene.rooms if r.room_type == "living_room"]
        (_, sofa), = _in_room(scene, room.id, "sofa")
        (_, tv), = _in_room(scene, room.id, "tv_monitor")
        to_tv = np.subtract(tv.center[:2], sofa.center[:2])
        assert _angle(front_direction(sofa), to_tv) < 20, (scene.name, sofa, tv)
        assert _angle(front_direction(tv), -to_tv) < 20, (scene.name, sofa, tv)
        assert np.linalg.norm(to_tv) >= 2.0
        assert scene.objects[tv.parent - 1].category == "tv_stand"


def test_chairs_surround_the_dining_table(houses, default_houses):
    dining = 0
    for scene in houses + default_houses:
        for room in (r for r in scene.rooms if r.room_type == "dining_room"):
            dining += 1
            (_, table), = _in_room(scene, room.id, "table")
            around = [c for _, c in _in_room(scene, room.id, "chair")
                      if _rect_gap(table.footprint(), c.footprint()) <= 0.1
                      and _angle(front_direction(c), np.subtract(table.center[:2], c.center[:2])) < 45]
            assert len(around) >= 2, scene.name
            offsets = [np.round(np.subtract(c.center[:2], table.center[:2]), 2) for c in around]
            sides = {tuple(np.sign(v)) for v in offsets}
            assert len(sides) >= 2, scene.name  # on more than one side
    assert dining >= 3


def test_rooms_have_their_fixtures(houses):
    # a kitchen too small for a counter run gets its fridge, sink and stove free-standing
    needs = {"kitchen": {"fridge", "stove", "sink"}, "bathroom": {"toilet", "sink"},
             "office": {"desk", "chair", "lamp"}, "living_room": {"sofa", "tv_stand", "tv_monitor"},
             "bedroom": {"bed", "nightstand", "pillow"}, "dining_room": {"table", "chair"}}
    baths, counters = [], []
    for scene in houses:
        for room in scene.rooms:
            have = {o.category for o in scene.objects if o.room == room.id}
            assert needs.get(room.room_type, set()) <= have, (scene.name, room.room_type, have)
            if room.room_type == "bathroom":
                baths.append(bool(have & {"bathtub", "shower"}))
            if room.room_type == "kitchen":
                counters.append("counter" in have)
    assert sum(baths) >= 0.9 * len(baths)  # a tight one may end up a toilet room
    assert sum(counters) >= 0.9 * len(counters)


def test_goal_categories_are_common(default_houses):
    big = [s for s in default_houses if len(s.rooms) >= 4]
    complete = [s for s in big if set(HM3D_GOALS) <= set(s.categories_present())]
    assert len(big) >= 15 and len(complete) >= 0.9 * len(big)


# ---------------------------------------------------------------------------- serialisation and speed


def test_round_trip_rebuilds_identical_rasters(houses):
    scene = houses[5]
    again = Scene.from_dict(scene.to_dict())
    assert again.to_dict() == scene.to_dict()
    for field in ("floor", "wall", "door", "room", "band_instance", "obstacle", "navigable"):
        assert np.array_equal(getattr(again, field), getattr(scene, field)), field
