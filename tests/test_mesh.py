"""Tests for eval.world.scenes.mesh: Scenes as labelled trimesh meshes and GLB files, and back."""

import math

import numpy as np
import pytest
import trimesh

from eval.world.scenes import Door, Room, Scene, SceneObject, Wall
from eval.world.scenes.mesh import export_glb, node_category, scene_from_mesh, scene_to_mesh, triangulate
from eval.world.scenes.vocabulary import DOOR, FLOOR, WALL, category_id

from .conftest import PROCTHOR

RASTERS = ("floor", "wall", "door", "door_top", "room", "band_instance", "band_lo", "band_hi",
           "obstacle", "navigable")


def two_rooms() -> Scene:
    """A bedroom and a kitchen side by side, a door between them and one to the outside, a table
    with a book on it, a turned chair, a picture on a wall and a doorway as tall as its wall."""
    rooms = [Room(0, "bedroom", np.array([[0, 0], [4, 0], [4, 3], [0, 3.0]])),
             Room(1, "kitchen", np.array([[7, 3], [4, 3], [4, 0], [7, 0.0]]))]
    walls = [Wall((0, 0), (4, 0)), Wall((4, 0), (7, 0)), Wall((7, 0), (7, 3)), Wall((7, 3), (4, 3)),
             Wall((4, 3), (0, 3)), Wall((0, 3), (0, 0)), Wall((4, 0), (4, 3), 0.1, 2.5)]
    doors = [Door((4, 1.0), (4, 1.9), 2.0, (0, 1)), Door((0, 2.5), (0, 1.5), 2.1, (0, -1)),
             Door((5.0, 3.0), (5.8, 3.0), 2.5, (1, -1))]
    objects = [
        SceneObject("table", (2.0, 1.5, 0.375), (1.2, 0.8, 0.75), room=0),
        SceneObject("chair", (1.0, 0.7, 0.45), (0.5, 0.5, 0.9), yaw=0.5, room=0, source="Chair|1"),
        SceneObject("book", (2.2, 1.5, 0.8), (0.2, 0.3, 0.1), yaw=-2.0, room=0, parent=1),
        SceneObject("picture", (6.93, 1.5, 1.5), (0.04, 0.8, 0.6), yaw=math.pi, room=1),
        SceneObject("fridge", (6.5, 2.5, 0.9), (0.7, 0.7, 1.8), yaw=math.pi / 2, room=1),
    ]
    return Scene.build("two_rooms", rooms, walls, doors, objects)


def procthor_house(k: int) -> Scene:
    """ProcTHOR dev house ``k`` (skips the test without the data)."""
    if not (PROCTHOR / "asset-database.json").is_file():
        pytest.skip(f"ProcTHOR data not found under {PROCTHOR}")
    from eval.world.scenes.procthor import load_procthor

    (scene,), _ = load_procthor(PROCTHOR / "dev" / f"house_{k}.json", PROCTHOR / "asset-database.json")
    return scene


def procedural_house(seed: int) -> Scene:
    from eval.world.scenes.procedural import generate_house

    return generate_house(seed)


def assert_same_scene(a: Scene, b: Scene, tol: float = 1e-4):
    """The vector descriptions agree within ``tol`` metres or radians; the rasters are equal."""
    assert [(r.id, r.room_type) for r in a.rooms] == [(r.id, r.room_type) for r in b.rooms]
    for r, q in zip(a.rooms, b.rooms):
        np.testing.assert_allclose(r.polygon, q.polygon, atol=tol)
    assert len(a.walls) == len(b.walls) and len(a.doors) == len(b.doors)
    for w, v in zip(a.walls, b.walls):
        np.testing.assert_allclose([*w.a, *w.b, w.thickness, w.height],
                                   [*v.a, *v.b, v.thickness, v.height], atol=tol)
    for d, e in zip(a.doors, b.doors):
        np.testing.assert_allclose([*d.a, *d.b, d.height], [*e.a, *e.b, e.height], atol=tol)
        assert d.rooms == e.rooms
    assert len(a.objects) == len(b.objects)
    for o, p in zip(a.objects, b.objects):
        assert (o.category, o.room, o.parent, o.source) == (p.category, p.room, p.parent, p.source)
        np.testing.assert_allclose([*o.center, *o.size], [*p.center, *p.size], atol=tol)
        assert abs(math.remainder(o.yaw - p.yaw, 2 * math.pi)) < tol
    assert a.grid == b.grid
    for field in RASTERS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_glb_round_trip_hand_built(tmp_path):
    scene = two_rooms()
    path = export_glb(scene, tmp_path / "two_rooms.glb")
    loaded = trimesh.load(path)
    assert_same_scene(scene, scene_from_mesh(loaded, name="two_rooms"))
    assert_same_scene(scene, scene_from_mesh(path, name="two_rooms"))
    assert_same_scene(scene, scene_from_mesh(scene_to_mesh(scene), name="two_rooms"))


@pytest.mark.parametrize("make", [lambda: procedural_house(1), lambda: procedural_house(2),
                                  lambda: procthor_house(0), lambda: procthor_house(7)],
                         ids=["procedural_1", "procedural_2", "house_0", "house_7"])
def test_glb_round_trip_houses(tmp_path, make):
    scene = make()
    path = export_glb(scene, tmp_path / f"{scene.name}.glb")
    assert_same_scene(scene, scene_from_mesh(trimesh.load(path), name=scene.name))


def test_node_names_and_shapes():
    mesh = scene_to_mesh(two_rooms())
    names = set(mesh.graph.nodes_geometry)
    assert names == {
        "floor/room_0/bedroom", "floor/room_1/kitchen", *(f"wall/{k}" for k in range(7)),
        "door_lintel/0/wall_6", "door_lintel/1/wall_5", "door_lintel/2/wall_3",
        "object/1/table", "object/2/chair", "object/3/book", "object/4/picture", "object/5/fridge",
    }
    geometry = mesh.geometry
    # the middle wall is split around its door into two boxes, reaching half a thickness past
    # its ends; the lintel spans the opening from the door's height to the wall's
    wall = geometry["wall/6"]
    assert len(wall.vertices) == 16
    np.testing.assert_allclose(np.sort(np.unique(wall.vertices[:, 1])), [-0.05, 1.0, 1.9, 3.05])
    lintel = geometry["door_lintel/0/wall_6"]
    np.testing.assert_allclose(lintel.bounds, [[3.95, 1.0, 2.0], [4.05, 1.9, 2.5]])
    assert lintel.metadata["rooms"] == [0, 1]
    # a door as tall as its wall leaves a flat lintel at the wall's top
    assert np.ptp(geometry["door_lintel/2/wall_3"].vertices[:, 2]) == 0
    assert geometry["object/2/chair"].metadata == {"room": 0, "parent": 0, "source": "Chair|1"}
    for name, m in geometry.items():
        if name.startswith(("wall/", "object/")):
            assert m.is_watertight and m.volume > 0, name  # closed, faces outward
    floor = geometry["floor/room_0/bedroom"]
    np.testing.assert_allclose(floor.face_normals[:, 2], 1.0)
    assert np.isclose(floor.area, 12.0)
    assert [node_category(n) for n in ("floor/room_1/kitchen", "wall/3", "door_lintel/1/wall_5",
                                       "object/5/fridge")] == [FLOOR, WALL, DOOR, category_id("fridge")]


def test_triangulate_concave_with_collinear_vertices():
    # an L shape, clockwise, with a collinear vertex on its long edge
    poly = np.array([[0, 0], [0, 3], [1, 3], [1, 1], [3, 1], [3, 0], [1.5, 0]], float)
    tris = triangulate(poly)
    assert tris.shape == (len(poly) - 2, 3)
    a, b, c = (poly[tris[:, k]] for k in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert (cross >= -1e-12).all()  # counter-clockwise seen from above
    assert np.isclose(0.5 * cross.sum(), 5.0)


def test_bad_node_names_name_the_node_and_the_file(tmp_path):
    mesh = scene_to_mesh(two_rooms())
    mesh.add_geometry(trimesh.creation.box((1, 1, 1)), node_name="chair_7", geom_name="chair_7")
    path = tmp_path / "bad.glb"
    mesh.export(str(path))
    with pytest.raises(ValueError, match=r"bad\.glb.*'chair_7'"):
        scene_from_mesh(path, name="bad")

    mesh = scene_to_mesh(two_rooms())
    mesh.add_geometry(trimesh.creation.box((1, 1, 1)), node_name="object/9/unicorn",
                      geom_name="object/9/unicorn")
    with pytest.raises(ValueError, match=r"'object/9/unicorn'.*unknown category 'unicorn'"):
        scene_from_mesh(mesh, name="bad")
    with pytest.raises(ValueError, match="is not floor/room"):
        node_category("object/1")


def test_bad_meshes(tmp_path):
    no_floor = trimesh.Scene()
    no_floor.add_geometry(trimesh.creation.box((1, 1, 1)), node_name="wall/0", geom_name="wall/0")
    with pytest.raises(ValueError, match="no floor"):
        scene_from_mesh(no_floor, name="bad")

    two_loops = trimesh.Scene()
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    floor = trimesh.Trimesh(np.concatenate([square, square + [3, 0, 0]]),
                            [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], process=False)
    two_loops.add_geometry(floor, node_name="floor/room_0/hall", geom_name="floor/room_0/hall")
    with pytest.raises(ValueError, match="'floor/room_0/hall'.*loop"):
        scene_from_mesh(two_loops, name="bad")

    with pytest.raises(TypeError, match="trimesh.Scene or a path"):
        scene_from_mesh(trimesh.creation.box((1, 1, 1)), name="bad")
