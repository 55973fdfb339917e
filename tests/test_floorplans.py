"""Tests for eval.floorplans: ProcTHOR rasterisation and the synthetic house-like map."""

import gzip
import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from eval.floorplans import (
    Floorplan,
    house_like_map,
    load_asset_db,
    load_houses,
    object_footprint,
    rasterize_house,
)
from eval.scenes._raster import cell_centres

SHARED = Path(__file__).resolve().parents[2] / "shared"
PROCTHOR = SHARED / "scenes" / "procthor"
CELL = 0.05
SHAPE = (480, 480)
# 24 m at 0.05 m is too small for these two (29.4 m and 30.6 m long); they get a bigger grid.
TOO_BIG_FOR_480 = {"hallway_houses[3]", "hallway_houses[4]"}
BIG_SHAPE = (640, 640)


def _need_data():
    if not (PROCTHOR / "asset-database.json").is_file() or not (PROCTHOR / "dev").is_dir():
        pytest.skip(f"ProcTHOR data not found under {PROCTHOR}")


@lru_cache(maxsize=None)
def _asset_db():
    return load_asset_db(PROCTHOR / "asset-database.json")


@lru_cache(maxsize=None)
def _houses():
    return dict(load_houses(PROCTHOR / "dev"))


@lru_cache(maxsize=None)
def _plan(name):
    shape = BIG_SHAPE if name in TOO_BIG_FOR_480 else SHAPE
    return rasterize_house(_houses()[name], _asset_db(), cell_size=CELL, shape=shape, name=name)


def _dev_names():
    names = [f"house_{k}" for k in range(20)] + [f"hallway_houses[{k}]" for k in range(10)]
    if (PROCTHOR / "dev").is_dir():  # keep in step with the data when present
        found = {p.stem for p in (PROCTHOR / "dev").glob("house_*.json")}
        names = [n for n in names if not n.startswith("house_") or n in found]
    return names


def _shoelace(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _room(x0, z0, x1, z1, rid="room|1"):
    pts = [(x0, z0), (x1, z0), (x1, z1), (x0, z1)]
    polygon = [{"x": x, "y": 0, "z": z} for x, z in pts]
    return {"id": rid, "roomType": "LivingRoom", "floorPolygon": polygon}


def _wall(wid, a, b, height=2.5):
    (ax, az), (bx, bz) = a, b
    return {
        "id": wid,
        "roomId": "room|1",
        "polygon": [
            {"x": ax, "y": 0, "z": az},
            {"x": bx, "y": 0, "z": bz},
            {"x": ax, "y": height, "z": az},
            {"x": bx, "y": height, "z": bz},
        ],
    }


def _obj(asset_id, x, z, yaw=0.0, y=0.5):
    return {
        "assetId": asset_id,
        "id": f"{asset_id}|0",
        "position": {"x": x, "y": y, "z": z},
        "rotation": {"x": 0, "y": yaw, "z": 0},
        "children": [],
    }


TOY_DB = {
    "Box_long": {"objectType": "Box", "boundingBox": {"x": 1.0, "y": 1.0, "z": 0.2}},
    "Rug_flat": {"objectType": "Rug", "boundingBox": {"x": 2.0, "y": 0.02, "z": 1.0}},
    "Painting_1": {"objectType": "Painting", "boundingBox": {"x": 1.0, "y": 0.6, "z": 0.05}},
}


# --------------------------------------------------------------------------------------------
# Real ProcTHOR houses
# --------------------------------------------------------------------------------------------


def test_load_houses_names_and_counts():
    _need_data()
    houses = load_houses(PROCTHOR / "dev")
    names = [n for n, _ in houses]
    assert len(names) == len(set(names))
    assert [f"hallway_houses[{k}]" for k in range(10)] == [n for n in names if n.startswith("hall")]
    n_files = len(list((PROCTHOR / "dev").glob("house_*.json")))
    assert sum(n.startswith("house_") for n in names) == n_files
    assert all(isinstance(h, dict) and "rooms" in h for _, h in houses)
    assert load_houses(PROCTHOR / "dev" / "house_0.json")[0][0] == "house_0"


@pytest.mark.parametrize("name", _dev_names())
def test_dev_house_rasterises(name):
    _need_data()
    house = _houses()[name]
    plan = _plan(name)
    assert plan.shape == (BIG_SHAPE if name in TOO_BIG_FOR_480 else SHAPE)
    assert plan.floor.dtype == bool and plan.obstacle.dtype == bool
    assert plan.name == name and plan.cell_size == CELL

    # floor area ~ the rooms' polygon area (shoelace)
    polygon_area = sum(
        _shoelace(np.array([(p["x"], p["z"]) for p in r["floorPolygon"]])) for r in house["rooms"]
    )
    raster_area = plan.floor.sum() * CELL**2
    assert abs(raster_area - polygon_area) <= 0.03 * polygon_area, (raster_area, polygon_area)

    # the floor's bounding box is centred in the grid
    rows, cols = np.nonzero(plan.floor)
    H, W = plan.shape
    assert abs((rows.min() + rows.max() + 1) / 2 - H / 2) <= 1.5
    assert abs((cols.min() + cols.max() + 1) / 2 - W / 2) <= 1.5

    # doors connect rooms: one free component holds nearly all free cells
    free = plan.free
    labels, n = ndimage.label(free)
    assert n >= 1
    largest = np.bincount(labels.ravel())[1:].max()
    assert largest >= 0.9 * free.sum(), (name, n, largest / free.sum())

    # walls and objects do block something inside the house, but not most of it
    inside = (plan.obstacle & plan.floor).sum() / plan.floor.sum()
    assert 0.02 < inside < 0.5


@pytest.mark.parametrize("name", sorted(TOO_BIG_FOR_480))
def test_dev_house_too_big_for_480_raises(name):
    _need_data()
    with pytest.raises(ValueError, match=r"does not fit") as info:
        rasterize_house(_houses()[name], _asset_db(), cell_size=CELL, shape=SHAPE, name=name)
    assert name in str(info.value)


def test_every_dev_object_asset_is_known():
    _need_data()
    db = _asset_db()
    used = {o["assetId"] for h in _houses().values() for o in h["objects"]}
    missing = used - set(db)
    assert not missing


def test_door_openings_are_carved_and_walls_elsewhere_are_solid():
    _need_data()
    name = "house_0"
    house = _houses()[name]
    plan = _plan(name)
    doorless = rasterize_house(
        {**house, "doors": []}, _asset_db(), cell_size=CELL, shape=SHAPE, name=name
    )
    carved = doorless.obstacle & ~plan.obstacle
    assert carved.any()
    assert not (plan.obstacle & ~doorless.obstacle).any()  # doors only ever remove obstacle
    # about width x thickness per door: doors are 1-2 m wide, walls 2 cells thick
    widths = [abs(d["holePolygon"][1]["x"] - d["holePolygon"][0]["x"]) for d in house["doors"]]
    assert 0.5 * sum(widths) / CELL * 2 < carved.sum() < 2.0 * sum(widths) / CELL * 3
    # without the doors the rooms fall apart
    n_with, n_without = ndimage.label(plan.free)[1], ndimage.label(doorless.free)[1]
    assert n_without > n_with


def test_empty_walls_are_open_connections():
    _need_data()
    name = "house_0"  # its kitchen and living room are joined by walls marked "empty"
    house = _houses()[name]
    assert any(w.get("empty") for w in house["walls"])
    walls = [{k: v for k, v in w.items() if k != "empty"} for w in house["walls"]]
    solid = {**house, "walls": walls}
    closed = rasterize_house(solid, _asset_db(), cell_size=CELL, shape=SHAPE, name=name)
    labels, _ = ndimage.label(closed.free)
    big = np.bincount(labels.ravel())[1:]
    assert big.max() < 0.9 * closed.free.sum()  # one room is cut off without the open walls
    assert ndimage.label(_plan(name).free)[1] < ndimage.label(closed.free)[1]


def test_unknown_asset_raises_keyerror_naming_it():
    _need_data()
    house = json.loads(json.dumps(_houses()["house_1"]))
    house["objects"].append(_obj("NoSuchAsset_42", 1.0, 1.0))
    with pytest.raises(KeyError, match="NoSuchAsset_42") as info:
        rasterize_house(house, _asset_db(), name="house_1_bad")
    assert "house_1_bad" in str(info.value)
    plan = rasterize_house(house, _asset_db(), name="house_1_bad", skip_unknown_assets=True)
    assert np.array_equal(plan.obstacle, _plan("house_1").obstacle)


# --------------------------------------------------------------------------------------------
# Toy houses: the grid convention and the geometry rules
# --------------------------------------------------------------------------------------------


def test_grid_convention_rows_index_y():
    house = {"rooms": [_room(0.0, 0.0, 2.0, 1.0)], "walls": [], "doors": [], "objects": []}
    plan = rasterize_house(house, {}, cell_size=0.1, shape=(40, 60), name="toy")
    rows, cols = np.nonzero(plan.floor)
    assert plan.floor.sum() == 20 * 10
    assert rows.max() - rows.min() + 1 == 10  # y extent 1 m
    assert cols.max() - cols.min() + 1 == 20  # x extent 2 m
    # the floor's bbox is centred: origin = centre - half the grid
    assert plan.origin == pytest.approx((1.0 - 3.0, 0.5 - 2.0))
    xs, ys = cell_centres(plan.shape, plan.cell_size, plan.origin)
    assert xs[cols].min() > 0 and xs[cols].max() < 2.0
    assert ys[rows].min() > 0 and ys[rows].max() < 1.0


def test_no_rooms_raises_valueerror_naming_house():
    with pytest.raises(ValueError, match="empty_house_7"):
        rasterize_house({"rooms": [], "walls": [], "objects": []}, {}, name="empty_house_7")
    with pytest.raises(ValueError, match="tiny"):
        rasterize_house({"rooms": [_room(0, 0, 0.01, 0.01)], "walls": []}, {}, name="tiny")


def test_house_that_does_not_fit_raises():
    house = {"rooms": [_room(0.0, 0.0, 30.0, 5.0)], "walls": [], "doors": [], "objects": []}
    with pytest.raises(ValueError, match="wide_house"):
        rasterize_house(house, {}, shape=(480, 480), cell_size=0.05, name="wide_house")
    coarse = rasterize_house(house, {}, shape=(480, 480), cell_size=0.1, name="wide_house")
    assert coarse.floor.any()


def _toy_room_with_wall(doors):
    return {
        "rooms": [_room(0.0, 0.0, 4.0, 2.0)],
        # a wall across the room at x = 2, base running from z = 2 down to z = 0
        "walls": [
            _wall("wall|mid", (2.0, 2.0), (2.0, 0.0)),
            _wall("wall|mid_back", (2.0, 0.0), (2.0, 2.0)),  # the same wall seen from the back
        ],
        "doors": doors,
        "objects": [],
    }


def test_wall_splits_room_and_door_reconnects_at_right_place():
    cell, shape = 0.05, (60, 100)
    closed = rasterize_house(_toy_room_with_wall([]), {}, cell_size=cell, shape=shape, name="toy")
    assert ndimage.label(closed.free)[1] == 2
    # door from 0.2 m to 1.0 m along wall0, measured from its first base corner (z = 2)
    door = {
        "id": "door|a|b",
        "wall0": "wall|mid",
        "wall1": "wall|mid_back",
        "holePolygon": [{"x": 0.2, "y": 0, "z": 0}, {"x": 1.0, "y": 2.0, "z": 0}],
    }
    plan = rasterize_house(_toy_room_with_wall([door]), {}, cell_size=cell, shape=shape, name="toy")
    assert ndimage.label(plan.free)[1] == 1
    xs, ys = cell_centres(plan.shape, plan.cell_size, plan.origin)
    opened = closed.obstacle & ~plan.obstacle
    rows, cols = np.nonzero(opened)
    assert np.all(np.abs(xs[cols] - 2.0) < 0.05 + 1e-9)  # only the wall's own cells
    assert ys[rows].min() == pytest.approx(1.0 + cell / 2)
    assert ys[rows].max() == pytest.approx(1.8 - cell / 2)
    # the two cells rows just outside the opening stay wall (the mirrored span would be z 0.2..1.0)
    j = int(np.argmin(np.abs(xs - 2.0 + cell / 2)))
    assert plan.obstacle[np.searchsorted(ys, 0.5), j]


def test_object_footprint_rotation_swaps_extents():
    base = {"rooms": [_room(0.0, 0.0, 4.0, 4.0)], "walls": [], "doors": []}
    extents = {}
    for yaw in (0.0, 90.0, 270.0):
        house = {**base, "objects": [_obj("Box_long", 2.0, 2.0, yaw)]}
        plan = rasterize_house(house, TOY_DB, cell_size=0.05, shape=(100, 100), name="toy")
        rows, cols = np.nonzero(plan.obstacle)
        extents[yaw] = (np.ptp(rows) + 1, np.ptp(cols) + 1)  # (y cells, x cells)
        assert plan.obstacle.sum() == pytest.approx(1.0 * 0.2 / 0.05**2, rel=0.15)
    assert extents[0.0] == (4, 20)  # x 1.0 m, z 0.2 m
    assert extents[90.0] == (20, 4) == extents[270.0]


def test_object_footprint_yaw_is_clockwise_from_above():
    # Unity: yaw 90 turns the local +z (forward) axis to +x; yaw 30 moves a corner accordingly
    poly, base, height = object_footprint(_obj("Box_long", 0.0, 0.0, 30.0), TOY_DB["Box_long"])
    t = np.radians(30.0)
    corner = np.array([0.5 * np.cos(t) + 0.1 * np.sin(t), -0.5 * np.sin(t) + 0.1 * np.cos(t)])
    assert np.min(np.linalg.norm(poly - corner, axis=1)) < 1e-9
    assert base == pytest.approx(0.0) and height == pytest.approx(1.0)
    # a box lying on its side (x rotation 90) has its y size horizontal
    tipped = {**_obj("Box_long", 0.0, 0.0, 0.0, y=0.1), "rotation": {"x": 90, "y": 0, "z": 0}}
    poly, base, height = object_footprint(tipped, TOY_DB["Box_long"])
    assert np.ptp(poly[:, 1]) == pytest.approx(1.0) and height == pytest.approx(0.2)


def test_flat_and_wall_mounted_objects_are_not_obstacles():
    base = {"rooms": [_room(0.0, 0.0, 4.0, 4.0)], "walls": [], "doors": []}
    objects = [_obj("Rug_flat", 2.0, 2.0, y=0.01), _obj("Painting_1", 2.0, 0.1, y=1.5)]
    plan = rasterize_house({**base, "objects": objects}, TOY_DB, shape=(100, 100), name="toy")
    assert not plan.obstacle.any()
    child = {**_obj("Box_long", 1.0, 1.0), "children": [_obj("Box_long", 3.0, 3.0)]}
    plan = rasterize_house({**base, "objects": [child]}, TOY_DB, shape=(100, 100), name="toy")
    xs, ys = cell_centres(plan.shape, plan.cell_size, plan.origin)
    rows, cols = np.nonzero(plan.obstacle)
    assert np.all(xs[cols] < 2.0) and np.all(ys[rows] < 2.0)  # the child at (3, 3) is ignored


def test_load_houses_formats(tmp_path):
    houses = [{"rooms": [_room(0, 0, 1, 1)], "k": k} for k in range(3)]
    (tmp_path / "one.json").write_text(json.dumps(houses[0]))
    (tmp_path / "many.json").write_text(json.dumps(houses))
    (tmp_path / "lines.jsonl").write_text("\n".join(json.dumps(h) for h in houses) + "\n")
    with gzip.open(tmp_path / "packed.jsonl.gz", "wt") as f:
        f.write("\n".join(json.dumps(h) for h in houses[:2]))
    assert [n for n, _ in load_houses(tmp_path / "one.json")] == ["one"]
    assert [n for n, _ in load_houses(tmp_path / "many.json")] == ["many[0]", "many[1]", "many[2]"]
    assert [h["k"] for _, h in load_houses(tmp_path / "lines.jsonl")] == [0, 1, 2]
    assert [n for n, _ in load_houses(tmp_path / "packed.jsonl.gz")] == ["packed[0]", "packed[1]"]
    names = [n for n, _ in load_houses(tmp_path)]
    expected = ["lines[0]", "lines[1]", "lines[2]", "many[0]", "many[1]", "many[2]"]
    expected += ["one", "packed[0]", "packed[1]"]
    assert names == expected  # files in name order, entries in file order


def test_floorplan_checks_shapes():
    with pytest.raises(ValueError):
        Floorplan(np.zeros((3, 3), bool), np.zeros((3, 4), bool), 0.1, (0.0, 0.0), "bad")
    plan = Floorplan(np.ones((2, 2), bool), np.eye(2, dtype=bool), 0.1, (0.0, 0.0), "ok")
    assert plan.free.tolist() == [[False, True], [True, False]]


# --------------------------------------------------------------------------------------------
# Synthetic house-like maps
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 7])
def test_house_like_map_is_deterministic_and_connected(seed):
    a, b = house_like_map(seed), house_like_map(seed)
    assert a.shape == (480, 480) and a.cell_size == 0.05
    assert np.array_equal(a.floor, b.floor) and np.array_equal(a.obstacle, b.obstacle)
    assert ndimage.label(a.free)[1] == 1
    # the house covers most but not all of the grid
    assert 0.5 < a.floor.mean() < 0.95
    assert not a.floor[0].all() or not a.floor[:, 0].all()
    # several rooms: closing the 0.8-1.0 m door gaps (eroding free space by 0.55 m) splits it
    rooms = ndimage.label(ndimage.binary_erosion(a.free, iterations=11))[1]
    assert rooms >= 4


def test_house_like_map_differs_across_seeds():
    plans = [house_like_map(s) for s in range(4)]
    for i in range(len(plans)):
        for j in range(i + 1, len(plans)):
            assert not np.array_equal(plans[i].free, plans[j].free)


def test_house_like_map_other_shape_and_cell_size():
    plan = house_like_map(3, shape=(200, 300), cell_size=0.1)
    assert plan.shape == (200, 300) and plan.cell_size == 0.1
    assert ndimage.label(plan.free)[1] == 1
    assert plan.obstacle[plan.floor].any()
