"""Tests for eval.world.scenes.procthor: ProcTHOR houses as Scenes."""

import copy
import dataclasses
import gzip
import json
import re
from functools import lru_cache

import numpy as np
import pytest
from scipy import ndimage

from eval.world.scenes import Scene
from eval.world.scenes._raster import cell_centres, polygon_mask, segment_mask
from eval.world.scenes.procthor import (
    BadHouse,
    SceneFormatError,
    _euler_matrix,
    house_to_scene,
    load_asset_db,
    load_houses,
    load_procthor,
    room_ids,
)
from eval.world.scenes.vocabulary import procthor_category

from .conftest import PROCTHOR

DEV = PROCTHOR / "dev"
CELL = 0.05
BENCH_SHAPE = (480, 480)
# 24 m at 0.05 m is too small for these two (29.4 m and 30.6 m long)
TOO_BIG_FOR_480 = {"hallway_houses[3]", "hallway_houses[4]"}
DEV_NAMES = [f"house_{k}" for k in range(20)] + [f"hallway_houses[{k}]" for k in range(10)]
ROOM_TYPES = {"Bedroom": "bedroom", "Bathroom": "bathroom", "Kitchen": "kitchen",
              "LivingRoom": "living_room"}
needs_data = pytest.mark.skipif(not (PROCTHOR / "asset-database.json").is_file() or not DEV.is_dir(),
                                reason=f"ProcTHOR data not found under {PROCTHOR}")


@lru_cache(maxsize=None)
def _db():
    return load_asset_db(PROCTHOR / "asset-database.json")


@lru_cache(maxsize=None)
def _houses():
    return dict(load_houses(DEV))


@lru_cache(maxsize=None)
def _loaded():
    return load_procthor(DEV, _db())


def _scene(name) -> Scene:
    return next(s for s in _loaded()[0] if s.name == name)


def _json_objects(house):
    """[(object dict, index of its parent in this list or None)], parents before children."""
    out = []
    for obj in house["objects"]:
        out.append((obj, None))
        parent = len(out) - 1
        out += [(child, parent) for child in obj.get("children", [])]
    return out


def _segment_key(a, b):
    return tuple(sorted((tuple(np.round(a, 3)), tuple(np.round(b, 3)))))


def _json_base(wall):
    a, b = [(p["x"], p["z"]) for p in wall["polygon"] if abs(p["y"]) < 1e-6]
    return np.array(a), np.array(b)


def _cell(scene, xy):
    (i, j), = np.asarray(scene.grid.world_to_cell(np.array([xy])))
    return int(i), int(j)


def _shoelace(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _inside(poly, xy) -> bool:
    """Whether the point is inside the polygon: a one-cell grid centred on it."""
    tiny = 1e-4
    return bool(polygon_mask(poly, (1, 1), tiny, (xy[0] - tiny / 2, xy[1] - tiny / 2))[0, 0])


# ------------------------------------------------------------------------------ real houses


@needs_data
def test_load_houses_names_and_counts():
    names = [n for n, _ in load_houses(DEV)]
    assert names == [f"hallway_houses[{k}]" for k in range(10)] + [f"house_{k}" for k in range(20)]
    assert load_houses(DEV / "house_0.json")[0][0] == "house_0"


@needs_data
def test_every_dev_house_loads_on_a_fitted_grid():
    scenes, bad = _loaded()
    assert bad == []
    assert sorted(s.name for s in scenes) == sorted(DEV_NAMES)
    for s in scenes:
        H, W = s.grid.shape
        assert H % 16 == 0 and W % 16 == 0 and s.grid.cell_size == CELL
        assert not (s.floor[0].any() or s.floor[-1].any() or s.floor[:, 0].any() or s.floor[:, -1].any())
    assert _scene("hallway_houses[4]").grid.shape[0] > 600  # the big ones are whole


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_rooms_match_the_json(name):
    house, scene = _houses()[name], _scene(name)
    assert [r.id for r in scene.rooms] == list(range(len(house["rooms"])))
    assert [r.room_type for r in scene.rooms] == [ROOM_TYPES[r["roomType"]] for r in house["rooms"]]
    assert room_ids(house) == {r["id"]: k for k, r in enumerate(house["rooms"])}
    for r, raw in zip(scene.rooms, house["rooms"]):
        area = _shoelace(np.array([(p["x"], p["z"]) for p in raw["floorPolygon"]]))
        cells = (scene.room == r.id).sum() * CELL**2
        assert abs(cells - area) <= 0.03 * area + 0.05, (r.room_type, cells, area)
    assert np.array_equal(scene.floor, scene.room >= 0)


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_walls_are_one_per_physical_segment(name):
    house, scene = _houses()[name], _scene(name)
    keys = [_segment_key(w.a, w.b) for w in scene.walls]
    assert len(keys) == len(set(keys))  # no two walls on one segment, whichever way they run
    solid = {_segment_key(*_json_base(w)) for w in house["walls"] if not w.get("empty")}
    open_ = {_segment_key(*_json_base(w)) for w in house["walls"] if w.get("empty")}
    assert set(keys) == solid and not open_ & solid
    assert len(house["walls"]) == 2 * (len(solid) + len(open_))  # ProcTHOR lists each twice
    height = max(p["y"] for w in house["walls"] for p in w["polygon"])
    assert all(w.height == pytest.approx(height) and w.thickness == 0.1 for w in scene.walls)


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_doors_are_cut_between_the_rooms_they_join(name):
    house, scene = _houses()[name], _scene(name)
    ids = room_ids(house)
    assert len(scene.doors) == len(house["doors"])
    for d, raw in zip(scene.doors, house["doors"]):
        outside = raw["room0"] == raw["room1"]  # a front door: wall1 is exterior
        assert outside == raw["wall1"].startswith("wall|exterior")
        assert d.rooms == (ids[raw["room0"]], -1 if outside else ids[raw["room1"]])
        assert d.height == pytest.approx(raw["holePolygon"][1]["y"])
        a, b = np.array(d.a), np.array(d.b)
        width = float(np.hypot(*(b - a)))
        assert width >= 2 * scene.agent_radius  # the agent fits through every dev door
        g = (scene.grid.shape, CELL, scene.grid.origin)
        door_cells = (scene.door & segment_mask(a, b, 0.06, *g)).sum()
        assert door_cells >= 2 * (width / CELL - 4)  # the wall's 2 cells across, nearly end to end
        inner = segment_mask(a + 0.1 * (b - a), b - 0.1 * (b - a), 0.06, *g)
        assert not (scene.wall & inner).any()
        u = (b - a) / width
        n = np.array([-u[1], u[0]])
        sides = {int(scene.room[_cell(scene, 0.5 * (a + b) + s * 0.3 * n)]) for s in (-1, 1)}
        assert sides == set(d.rooms), (raw["id"], sides)


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_rooms_connect_through_doors(name):
    """Every room reaches every other for the agent; only small furniture pockets are cut off
    (the largest, in house_13's living room, is 1.5 m^2)."""
    scene = _scene(name)
    labels, n = ndimage.label(scene.navigable)
    sizes = np.bincount(labels.ravel())[1:]
    main = labels == 1 + np.argmax(sizes)
    assert main.sum() >= 0.95 * scene.navigable.sum(), (n, sorted(sizes)[-3:])
    assert set(np.unique(scene.room[main])) == {r.id for r in scene.rooms}


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_objects_categories_instances_parents_and_rooms(name):
    house, scene = _houses()[name], _scene(name)
    raw = _json_objects(house)
    assert len(scene.objects) == len(raw)
    for o, (obj, parent) in zip(scene.objects, raw):
        assert o.source == obj["id"]
        assert o.category == procthor_category(_db()[obj["assetId"]]["objectType"])
        assert o.parent == (0 if parent is None else parent + 1)  # instance id = 1 + index
        p = obj["position"]
        assert o.center == pytest.approx((p["x"], p["z"], p["y"]))  # z up
        assert o.room >= 0 and _inside(scene.rooms[o.room].polygon, o.center[:2])
    assert len({o.source for o in scene.objects}) == len(scene.objects)
    assert scene.dropped_bands == 0


@needs_data
def test_footprint_is_the_rotated_bounding_box():
    """Upright objects: the footprint is the box rotated by Unity's rotation.y, so the yaw is
    -rotation.y. Tilted ones (bats lying on the floor): the upright box bounding the rotated box."""
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
    upright = tilted = 0
    for name in DEV_NAMES:
        for o, (obj, _) in zip(_scene(name).objects, _json_objects(_houses()[name])):
            bb = _db()[obj["assetId"]]["boundingBox"]
            half = 0.5 * np.array([bb["x"], bb["y"], bb["z"]])
            corners = (signs * half) @ _euler_matrix(obj["rotation"]).T  # ProcTHOR axes, y up
            xy = corners[:, [0, 2]] + o.center[:2]
            fp = o.footprint()
            assert o.size[2] == pytest.approx(np.ptp(corners[:, 1]))
            rot = obj["rotation"]
            if abs(np.sin(np.radians(rot["x"]))) < 1e-3 and abs(np.sin(np.radians(rot["z"]))) < 1e-3:
                upright += 1
                # the 8 corners project onto the 4 footprint corners (to a mm: tilts under 0.06 deg)
                gap = np.linalg.norm(xy[:, None] - fp[None], axis=-1)
                assert gap.min(1).max() < 1e-3 and gap.min(0).max() < 1e-3
                assert np.isclose(np.cos(o.yaw + np.radians(rot["y"])), 1.0)
            else:
                tilted += 1
                # in the box's own frame every rotated corner is inside, and each side touches one
                c, s = np.cos(o.yaw), np.sin(o.yaw)
                local = (xy - o.center[:2]) @ np.array([[c, -s], [s, c]])
                assert np.allclose(np.abs(local).max(0), 0.5 * np.array(o.size[:2]))
    assert upright > 2000 and tilted > 10


@needs_data
@pytest.mark.parametrize("name", DEV_NAMES)
def test_dict_round_trip_rebuilds_identical_rasters(name):
    scene = _scene(name)
    again = Scene.from_dict(json.loads(json.dumps(scene.to_dict())))
    assert again.grid == scene.grid
    for layer in ("floor", "wall", "door", "door_top", "room", "band_instance", "band_lo",
                  "band_hi", "obstacle", "navigable"):
        assert np.array_equal(getattr(again, layer), getattr(scene, layer)), layer


@needs_data
@pytest.mark.parametrize("name", [n for n in DEV_NAMES if n not in TOO_BIG_FOR_480])
def test_fixed_480_grid_centres_the_house(name):
    scene = house_to_scene(_houses()[name], _db(), name=name, shape=BENCH_SHAPE)
    assert scene.grid.shape == BENCH_SHAPE and scene.grid.cell_size == CELL
    rows, cols = np.nonzero(scene.floor)
    assert abs((rows.min() + rows.max() + 1) / 2 - 240) <= 1.5
    assert abs((cols.min() + cols.max() + 1) / 2 - 240) <= 1.5
    # the fitted grid is the same lattice, cropped
    fitted = _scene(name)
    di, dj = np.round((np.array(fitted.grid.origin[::-1]) - scene.grid.origin[::-1]) / CELL).astype(int)
    H, W = fitted.grid.shape
    assert np.array_equal(scene.navigable[di:di + H, dj:dj + W], fitted.navigable)


@needs_data
def test_houses_too_big_for_480_raise_naming_them():
    for name in TOO_BIG_FOR_480:
        with pytest.raises(ValueError, match=rf"house '{re.escape(name)}' does not fit"):
            house_to_scene(_houses()[name], _db(), name=name, shape=BENCH_SHAPE)
    scenes, bad = load_procthor(DEV / "hallway_houses.json", _db(), skip_bad=True, shape=BENCH_SHAPE)
    assert len(scenes) == 8 and sorted(b.house for b in bad) == sorted(TOO_BIG_FOR_480)


@needs_data
def test_doors_and_empty_walls_open_the_house():
    name = "house_0"  # its kitchen and living room are joined by walls marked "empty"
    house, scene = _houses()[name], _scene(name)
    doorless = house_to_scene({**house, "doors": []}, _db(), name=name, grid=scene.grid)
    carved = doorless.obstacle & ~scene.obstacle
    assert carved.any() and not (scene.obstacle & ~doorless.obstacle).any()
    assert np.array_equal(carved, scene.door)
    solid = [{k: v for k, v in w.items() if k != "empty"} for w in house["walls"]]
    closed = house_to_scene({**house, "walls": solid}, _db(), name=name, grid=scene.grid)
    for s in (doorless, closed):
        assert ndimage.label(s.navigable)[1] > ndimage.label(scene.navigable)[1]


@needs_data
def test_unknown_asset_raises_or_is_skipped():
    house = copy.deepcopy(_houses()["house_1"])
    house["objects"].append({**house["objects"][0], "assetId": "NoSuchAsset_42", "id": "x"})
    with pytest.raises(SceneFormatError, match=r"'h1': objects\[27\] has unknown assetId 'NoSuch"):
        house_to_scene(house, _db(), name="h1")
    kept = house_to_scene(house, _db(), name="h1", skip_unknown_assets=True)
    want = _scene("house_1")
    # the skipped object's children remain, with no parent
    assert len(kept.objects) == len(want.objects) + len(house["objects"][0].get("children", []))
    assert np.array_equal(kept.wall, want.wall)


# ------------------------------------------------------------------------------ toy houses


def _room(x0, z0, x1, z1, rid="room|1", kind="LivingRoom"):
    pts = [(x0, z0), (x1, z0), (x1, z1), (x0, z1)]
    return {"id": rid, "roomType": kind, "floorPolygon": [{"x": x, "y": 0, "z": z} for x, z in pts]}


def _wall(wid, a, b, height=2.5, room="room|1"):
    (ax, az), (bx, bz) = a, b
    corners = [(ax, 0, az), (bx, 0, bz), (ax, height, az), (bx, height, bz)]
    return {"id": wid, "roomId": room, "polygon": [{"x": x, "y": y, "z": z} for x, y, z in corners]}


def _obj(asset_id, x, z, yaw=0.0, y=0.5, children=(), oid=None):
    return {"assetId": asset_id, "id": oid or f"{asset_id}|{x}|{z}",
            "position": {"x": x, "y": y, "z": z}, "rotation": {"x": 0, "y": yaw, "z": 0},
            "children": list(children)}


def _house(rooms=None, walls=(), doors=(), objects=()):
    return {"rooms": rooms or [_room(0.0, 0.0, 4.0, 2.0)], "walls": list(walls),
            "doors": list(doors), "objects": list(objects)}


TOY_DB = {
    "Box_long": {"objectType": "Box", "boundingBox": {"x": 1.0, "y": 1.0, "z": 0.2}},
    "Rug_flat": {"objectType": "Rug", "boundingBox": {"x": 2.0, "y": 0.02, "z": 1.0}},
    "Painting_1": {"objectType": "Painting", "boundingBox": {"x": 1.0, "y": 0.6, "z": 0.05}},
    "Book_1": {"objectType": "Book", "boundingBox": {"x": 0.2, "y": 0.05, "z": 0.3}},
}


def test_grid_convention_and_centred_shape():
    scene = house_to_scene(_house([_room(0.0, 0.0, 2.0, 1.0)]), {}, name="toy", cell_size=0.1,
                           shape=(40, 60))
    rows, cols = np.nonzero(scene.floor)
    assert scene.floor.sum() == 20 * 10
    assert np.ptp(rows) + 1 == 10 and np.ptp(cols) + 1 == 20  # rows index y (ProcTHOR z)
    assert scene.grid.origin == pytest.approx((1.0 - 3.0, 0.5 - 2.0))
    xs, ys = cell_centres(scene.grid.shape, 0.1, scene.grid.origin)
    assert 0 < xs[cols].min() and xs[cols].max() < 2.0 and 0 < ys[rows].min() and ys[rows].max() < 1.0
    fitted = house_to_scene(_house([_room(0.0, 0.0, 2.0, 1.0)]), {}, name="toy")
    assert fitted.grid.cell_size == 0.05 and fitted.grid.shape == (48, 64)


def test_house_that_does_not_fit_raises():
    house = _house([_room(0.0, 0.0, 30.0, 5.0)])
    with pytest.raises(ValueError, match="house 'wide_house' does not fit"):
        house_to_scene(house, {}, name="wide_house", shape=(480, 480))
    assert house_to_scene(house, {}, name="wide_house", shape=(480, 480), cell_size=0.1).floor.any()


def _split_room(doors=()):
    """A 4 x 2 m room cut at x = 2 by a wall listed twice, once each way (base from z = 2 to 0)."""
    walls = [_wall("wall|mid", (2.0, 2.0), (2.0, 0.0)), _wall("wall|mid_back", (2.0, 0.0), (2.0, 2.0))]
    rooms = [_room(0.0, 0.0, 2.0, 2.0, "room|a", "Bedroom"),
             _room(2.0, 0.0, 4.0, 2.0, "room|b", "Kitchen")]
    return _house(rooms, walls, doors)


def test_wall_splits_room_and_door_opens_it_at_the_right_place():
    cell, shape = 0.05, (60, 100)
    closed = house_to_scene(_split_room(), {}, name="toy", shape=shape)
    assert len(closed.walls) == 1 and ndimage.label(closed.free)[1] == 2
    # from 0.2 m to 1.0 m along wall0, measured from its first base corner (z = 2)
    door = {"id": "door|a|b", "wall0": "wall|mid", "wall1": "wall|mid_back", "room0": "room|a",
            "room1": "room|b", "holePolygon": [{"x": 0.2, "y": 0, "z": 0}, {"x": 1.0, "y": 2.1, "z": 0}]}
    scene = house_to_scene(_split_room([door]), {}, name="toy", shape=shape)
    assert scene.doors[0].rooms == (0, 1) and scene.doors[0].height == pytest.approx(2.1)
    assert ndimage.label(scene.free)[1] == 1
    xs, ys = cell_centres(shape, cell, scene.grid.origin)
    rows, cols = np.nonzero(scene.door)
    assert np.array_equal(scene.door, closed.wall & ~scene.wall)
    assert np.all(np.abs(xs[cols] - 2.0) < 0.05 + 1e-9)
    assert (ys[rows].min(), ys[rows].max()) == pytest.approx((1.0 + cell / 2, 1.8 - cell / 2))
    assert scene.wall[np.searchsorted(ys, 0.5), np.searchsorted(xs, 2.0) - 1]  # not the mirrored span


def test_empty_walls_and_windows_leave_no_wall_and_cut_nothing():
    house = _split_room()
    house["walls"][0]["empty"] = True
    assert len(house_to_scene(house, {}, name="toy").walls) == 1  # the other copy is solid
    house["walls"][1]["empty"] = True
    house["windows"] = [{"id": "window|x", "wall0": "wall|mid", "holePolygon": []}]
    scene = house_to_scene(house, {}, name="toy")
    assert scene.walls == () and ndimage.label(scene.free)[1] == 1


def test_yaw_is_minus_unity_rotation_y():
    # Unity turns clockwise seen from above: yaw 90 takes the box's long x side to -y
    scene = house_to_scene(_house([_room(-2, -2, 2, 2)], objects=[_obj("Box_long", 0.0, 0.0, 30.0)]),
                           TOY_DB, name="toy")
    o, = scene.objects
    t = np.radians(30.0)
    assert o.yaw == pytest.approx(-t) and o.size == pytest.approx((1.0, 0.2, 1.0))
    corner = np.array([0.5 * np.cos(t) + 0.1 * np.sin(t), -0.5 * np.sin(t) + 0.1 * np.cos(t)])
    assert np.min(np.linalg.norm(o.footprint() - corner, axis=1)) < 1e-9
    extents = {}
    for yaw in (0.0, 90.0, 270.0):
        s = house_to_scene(_house([_room(0, 0, 4, 4)], objects=[_obj("Box_long", 2.0, 2.0, yaw)]),
                           TOY_DB, name="toy")
        rows, cols = np.nonzero(s.obstacle)
        extents[yaw] = (np.ptp(rows) + 1, np.ptp(cols) + 1)
    assert extents[0.0] == (4, 20) and extents[90.0] == (20, 4) == extents[270.0]


def test_tilted_box_gets_the_upright_box_around_it():
    tipped = {**_obj("Box_long", 2.0, 2.0, y=0.1), "rotation": {"x": 90, "y": 0, "z": 0}}
    o, = house_to_scene(_house([_room(0, 0, 4, 4)], objects=[tipped]), TOY_DB, name="toy").objects
    assert o.size == pytest.approx((1.0, 1.0, 0.2)) and o.z_range == pytest.approx((0.0, 0.2))


def test_children_are_objects_and_only_bands_in_the_agents_way_block():
    book = _obj("Book_1", 3.0, 1.0, y=1.025, oid="Book|child")
    objects = [_obj("Rug_flat", 1.0, 1.0, y=0.01),  # top at 0.02 m: stepped over
               _obj("Painting_1", 2.0, 0.31, y=1.5),  # from 1.2 m up: above the agent
               _obj("Box_long", 3.0, 1.0, children=[book])]
    scene = house_to_scene(_house(objects=objects), TOY_DB, name="toy")
    assert [o.category for o in scene.objects] == ["misc", "picture", "box", "book"]
    assert [o.parent for o in scene.objects] == [0, 0, 0, 3] and scene.objects[3].source == "Book|child"
    assert np.array_equal(scene.obstacle, (scene.band_instance == 3).any(0))  # the box alone
    for k in (1, 2, 4):
        assert (scene.band_instance == k).any()  # rendered all the same


def test_front_door_joins_a_room_to_the_outside():
    walls = [_wall("wall|1|s", (0.0, 0.0), (4.0, 0.0)), _wall("wall|exterior|s", (4.0, 0.0), (0.0, 0.0))]
    door = {"id": "door|1|1", "wall0": "wall|1|s", "wall1": "wall|exterior|s", "room0": "room|1",
            "room1": "room|1", "holePolygon": [{"x": 1.0, "y": 0, "z": 0}, {"x": 2.0, "y": 2.0, "z": 0}]}
    scene = house_to_scene(_house(walls=walls, doors=[door]), {}, name="toy")
    assert len(scene.walls) == 1 and scene.doors[0].rooms == (0, -1)
    assert (scene.doors[0].a, scene.doors[0].b) == (pytest.approx((1.0, 0.0)), pytest.approx((2.0, 0.0)))


def test_load_houses_formats(tmp_path):
    houses = [{**_house(), "k": k} for k in range(3)]
    (tmp_path / "one.json").write_text(json.dumps(houses[0]))
    (tmp_path / "many.json").write_text(json.dumps(houses))
    (tmp_path / "lines.jsonl").write_text("\n".join(json.dumps(h) for h in houses) + "\n")
    with gzip.open(tmp_path / "packed.jsonl.gz", "wt") as f:
        f.write("\n".join(json.dumps(h) for h in houses[:2]))
    (tmp_path / "notes.txt").write_text("not a house")
    assert [n for n, _ in load_houses(tmp_path / "one.json")] == ["one"]
    assert [n for n, _ in load_houses(tmp_path / "many.json")] == ["many[0]", "many[1]", "many[2]"]
    assert [h["k"] for _, h in load_houses(tmp_path / "lines.jsonl")] == [0, 1, 2]
    assert [n for n, _ in load_houses(tmp_path / "packed.jsonl.gz")] == ["packed[0]", "packed[1]"]
    expected = ["lines[0]", "lines[1]", "lines[2]", "many[0]", "many[1]", "many[2]", "one",
                "packed[0]", "packed[1]"]
    assert [n for n, _ in load_houses(tmp_path)] == expected  # files in name order
    scenes, bad = load_procthor(tmp_path, {})
    assert [s.name for s in scenes] == expected and bad == []


# ------------------------------------------------------------------------------ bad input


def _drop(key):
    return lambda d: d.pop(key)


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _broken_house():
    """A valid two-room house with a door, an object and a child to break."""
    house = _split_room([{"id": "door|a|b", "wall0": "wall|mid", "wall1": "wall|mid_back",
                          "room0": "room|a", "room1": "room|b",
                          "holePolygon": [{"x": 0.2, "y": 0, "z": 0}, {"x": 1.0, "y": 2.0, "z": 0}]}])
    book = _obj("Book_1", 3.0, 1.0, y=1.025)
    house["objects"] = [_obj("Box_long", 1.0, 1.0), _obj("Box_long", 3.0, 1.0, children=[book])]
    return house


BROKEN = {
    "missing assetId": (lambda h: h["objects"][1].pop("assetId"), r"objects\[1\] has no 'assetId'"),
    "missing child position": (lambda h: h["objects"][1]["children"][0].pop("position"),
                               r"objects\[1\]\.children\[0\] has no 'position'"),
    "missing rotation y": (lambda h: h["objects"][0]["rotation"].pop("y"),
                           r"objects\[0\]\.rotation has no 'y'"),
    "position not a number": (lambda h: h["objects"][0]["position"].__setitem__("x", "1"),
                              r"objects\[0\]\.position\.x is not a number"),
    "unknown assetId": (lambda h: h["objects"][0].__setitem__("assetId", "Nope_3"),
                        r"objects\[0\] has unknown assetId 'Nope_3'"),
    "no rooms": (_set("rooms", []), r"has no rooms"),
    "no rooms field": (_drop("rooms"), r"the house has no 'rooms'"),
    "no objects field": (_drop("objects"), r"the house has no 'objects'"),
    "room without type": (lambda h: h["rooms"][1].pop("roomType"), r"rooms\[1\] has no 'roomType'"),
    "floor of two points": (lambda h: h["rooms"][0]["floorPolygon"].__delitem__(slice(2)),
                            r"rooms\[0\]\.floorPolygon has 2 points"),
    "floor covering no cell": (_set("rooms", [_room(0, 0, 0.01, 0.01, r) for r in ("room|a", "room|b")]),
                               r"floor polygons cover no cell"),
    "wall without base": (lambda h: [p.__setitem__("y", 1.0) for p in h["walls"][0]["polygon"]],
                          r"walls\[0\]\.polygon has 0 corners at y = 0"),
    "door in unknown wall": (lambda h: h["doors"][0].__setitem__("wall0", "wall|nowhere"),
                             r"doors\[0\] \('door\|a\|b'\) is in unknown wall 'wall\|nowhere'"),
    "door to unknown room": (lambda h: h["doors"][0].__setitem__("room1", "room|zz"),
                             r"doors\[0\]\.room1 'room\|zz' is not one of the house's rooms"),
    "door without hole": (lambda h: h["doors"][0].pop("holePolygon"),
                          r"doors\[0\] has no 'holePolygon'"),
}


def test_the_unbroken_toy_house_loads(tmp_path):
    (tmp_path / "house_3.json").write_text(json.dumps(_broken_house()))
    scenes, bad = load_procthor(tmp_path / "house_3.json", TOY_DB)
    assert len(scenes) == 1 and len(scenes[0].objects) == 3 and bad == []


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_malformed_house_names_file_house_and_field(tmp_path, case):
    breaks, message = BROKEN[case]
    house = _broken_house()
    breaks(house)
    path = tmp_path / "house_3.json"
    path.write_text(json.dumps(house))
    with pytest.raises(SceneFormatError, match=message) as info:
        load_procthor(path, TOY_DB)
    assert str(info.value).startswith(f"{path}: ")
    assert "house 'house_3'" in str(info.value) or "scene 'house_3'" in str(info.value)


def test_missing_asset_id_message_in_full(tmp_path):
    house = _broken_house()
    house["objects"][1].pop("assetId")
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "house_3.json").write_text(json.dumps(house))
    with pytest.raises(SceneFormatError) as info:
        load_procthor(tmp_path / "dev" / "house_3.json", TOY_DB)
    want = f"{tmp_path / 'dev' / 'house_3.json'}: house 'house_3': objects[1] has no 'assetId'"
    assert str(info.value) == want


def test_broken_json_names_file_and_line(tmp_path):
    path = tmp_path / "house_9.json"
    path.write_text('{\n  "rooms": [],\n  "walls": [,\n}')
    with pytest.raises(SceneFormatError, match=rf"^{path}: line 3: malformed JSON"):
        load_houses(path)
    lines = tmp_path / "some.jsonl"
    lines.write_text(json.dumps(_house()) + "\n" + json.dumps(_house()) + "\n{oops\n")
    with pytest.raises(SceneFormatError, match=rf"^{lines}: line 3: malformed JSON"):
        load_procthor(lines, {})


def test_skip_bad_returns_the_good_houses_and_reports_the_bad(tmp_path):
    good = _broken_house()
    no_floor = {**good, "rooms": []}
    (tmp_path / "house_1.json").write_text(json.dumps(good))
    (tmp_path / "house_2.json").write_text(json.dumps(no_floor))
    (tmp_path / "house_3.json").write_text('{"rooms": ')
    bad_door = {**good, "doors": [{"wall0": "w|x"}]}
    (tmp_path / "list.json").write_text(json.dumps([good, bad_door, [good]]))
    with pytest.raises(SceneFormatError, match="house_2"):
        load_procthor(tmp_path, TOY_DB)
    scenes, bad = load_procthor(tmp_path, TOY_DB, skip_bad=True)
    assert [s.name for s in scenes] == ["house_1", "list[0]"]
    assert [(b.source, b.house) for b in bad] == [(str(tmp_path / "house_2.json"), "house_2"),
                                                 (str(tmp_path / "house_3.json"), "house_3"),
                                                 (str(tmp_path / "list.json"), "list[1]"),
                                                 (str(tmp_path / "list.json"), "list[2]")]
    assert "has no rooms" in bad[0].error and "line 1" in bad[1].error and "unknown wall" in bad[2].error
    assert "is not a JSON object but list" in bad[3].error
    assert all(isinstance(b, BadHouse) for b in bad)
    with pytest.raises(dataclasses.FrozenInstanceError):
        bad[0].house = "x"
