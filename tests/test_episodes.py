"""eval.world.episodes and eval.world.habitat_io: view points, geodesic goal fields (against scikit-fmm and
hand-worked corridors), the episode sampler, and Habitat ObjectNav json.gz files."""

import gzip
import json
import math
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from eval.world import episodes as E
from eval.world import habitat_io as H
from eval.bench import reference_planner as ref
from eval.world.scenes import Door, Room, Scene, SceneObject, Wall
from mvpnav_jax import GridSpec

ROOT = Path(__file__).resolve().parents[1]
PROCTHOR = ROOT.parent / "shared" / "scenes" / "procthor"
CELL = 0.05
# cell centres sit at -0.375 + 0.05 k in both axes: no box edge below falls on one
GRID = GridSpec((128, 128), CELL, (-0.4, -0.4))


def box(category, x, y, sx, sy, height=0.9, yaw=0.0):
    return SceneObject(category, (x, y, 0.5 * height), (sx, sy, height), yaw)


@lru_cache(maxsize=None)
def corridor() -> Scene:
    """A 6 m x 1 m corridor; a chair spans its width at the far end, x in [5.5, 6]."""
    rooms = [Room(0, "hall", [(0, 0), (6, 0), (6, 1), (0, 1)])]
    return Scene.build("corridor", rooms, [], [], [box("chair", 5.75, 0.5, 0.5, 1.0)], grid=GRID)


@lru_cache(maxsize=None)
def l_corridor() -> Scene:
    """An L of 1 m wide arms: x in [0, 5] along y in [0, 1], then up x in [4, 5] to y = 5, where a
    bed spans the arm's width, y in [4.6, 5]."""
    rooms = [Room(0, "hall", [(0, 0), (5, 0), (5, 5), (4, 5), (4, 1), (0, 1)])]
    return Scene.build("l_corridor", rooms, [], [], [box("bed", 4.5, 4.8, 1.0, 0.4, 0.6)],
                       grid=GRID)


@lru_cache(maxsize=None)
def two_rooms() -> Scene:
    """Room A (4 x 3 m, a chair) and room B (2 x 3 m, a plant), a wall between them, no door."""
    rooms = [Room(0, "a", [(0, 0), (4, 0), (4, 3), (0, 3)]),
             Room(1, "b", [(4, 0), (6, 0), (6, 3), (4, 3)])]
    walls = [Wall((0, 0), (6, 0)), Wall((6, 0), (6, 3)), Wall((6, 3), (0, 3)),
             Wall((0, 3), (0, 0)), Wall((4, 0), (4, 3))]
    objects = [box("chair", 1.0, 1.5, 0.5, 0.5), box("plant", 5.0, 1.5, 0.4, 0.4, 1.0)]
    return Scene.build("two_rooms", rooms, walls, [], objects, grid=GRID)


@lru_cache(maxsize=None)
def house() -> Scene:
    """Living room, bedroom and bathroom joined by doors; a closet with a plant and no door."""
    rooms = [Room(0, "living_room", [(0, 0), (5, 0), (5, 4), (0, 4)]),
             Room(1, "bedroom", [(5, 0), (8, 0), (8, 4), (5, 4)]),
             Room(2, "bathroom", [(0, 4), (3, 4), (3, 6), (0, 6)]),
             Room(3, "closet", [(3, 4), (5, 4), (5, 6), (3, 6)])]
    walls = [Wall((0, 0), (8, 0)), Wall((8, 0), (8, 4)), Wall((8, 4), (5, 4)),
             Wall((5, 4), (0, 4)), Wall((0, 0), (0, 6)), Wall((0, 6), (5, 6)),
             Wall((5, 6), (5, 0)), Wall((3, 4), (3, 6))]
    doors = [Door((5, 1.5), (5, 2.5), rooms=(0, 1)), Door((1, 4), (2, 4), rooms=(0, 2))]
    objects = [box("sofa", 2.5, 0.6, 2.0, 0.9, 0.8), box("chair", 4.0, 3.0, 0.5, 0.5, yaw=0.3),
               box("chair", 1.0, 3.2, 0.5, 0.5), box("tv_monitor", 0.3, 2.0, 0.1, 1.0, yaw=1.2),
               box("bed", 6.8, 2.0, 2.0, 1.6, 0.6), box("toilet", 0.5, 5.5, 0.4, 0.6, 0.8),
               box("plant", 4.0, 5.0, 0.4, 0.4, 1.0)]
    return Scene.build("test_house", rooms, walls, doors, objects)


def cells_of(scene, xy):
    """i64[..., 2] (row, col) of the cells containing world points f[..., 2]."""
    g = scene.grid
    xy = np.asarray(xy, np.float64)
    return np.floor((xy[..., ::-1] - np.array(g.origin[::-1])) / g.cell_size).astype(int)


def cell_of(scene, x, y):
    return tuple(int(v) for v in cells_of(scene, (x, y)))


def mask_of(scene, points):
    mask = np.zeros(scene.grid.shape, bool)
    rc = cells_of(scene, points).reshape(-1, 2)
    mask[rc[:, 0], rc[:, 1]] = True
    return mask


def skfmm_field(scene, category, radius=1.0):
    sources = mask_of(scene, E.view_points(scene, category, radius))
    return ref.travel_time(scene.navigable, sources, scene.grid.cell_size, order=1)


def assert_fields_match(got, want, name=""):
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want), err_msg=name)
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-4, atol=1e-4, err_msg=name)


def box_distance_reference(obj, xy):
    """Distance from points f64[N, 2] to the object's footprint polygon (0 inside)."""
    corners = obj.footprint()
    a, b = corners, np.roll(corners, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", xy[:, None] - a, ab) / np.sum(ab * ab, 1), 0, 1)
    edge = np.linalg.norm(xy[:, None] - (a + t[..., None] * ab), axis=-1).min(1)
    cross = ab[:, 0] * (xy[:, None, 1] - a[:, 1]) - ab[:, 1] * (xy[:, None, 0] - a[:, 0])
    inside = np.all(cross >= 0, axis=1)  # corners are counter-clockwise
    return np.where(inside, 0.0, edge)


# ---------------------------------------------------------------------------------- view points


@pytest.mark.parametrize("category", ["chair", "tv_monitor", "bed"])
def test_view_points_are_the_navigable_cells_within_radius(category):
    scene = house()
    xs, ys = (np.asarray(a, np.float64) for a in scene.grid.cell_centers())
    centres = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    dist = np.min([box_distance_reference(scene.objects[k - 1], centres)
                   for k in scene.instances_of(category)], axis=0).reshape(scene.grid.shape)
    for radius in (0.5, 1.0):
        goals = E.goal_set(scene, category, radius)
        want = scene.navigable & (dist <= radius + 1e-9)
        assert len(goals.view_points) == want.sum() > 0
        np.testing.assert_array_equal(mask_of(scene, goals.view_points), want)
    inner, outer = E.view_points(scene, category, 0.5), E.view_points(scene, category, 1.0)
    assert {tuple(p) for p in inner} < {tuple(p) for p in outer}


def test_goal_set_groups_view_points_by_nearest_instance():
    scene = house()
    goals = E.goal_set(scene, "chair")
    assert goals.instance_ids == (2, 3) and goals.scene_id == "test_house"
    np.testing.assert_allclose(goals.centers[:, :2], [[4.0, 3.0], [1.0, 3.2]], rtol=1e-7)
    assert set(goals.view_instance) == {2, 3}
    assert np.all(np.diff(goals.view_instance) >= 0)
    for (x, y), owner in zip(goals.view_points.astype(float), goals.view_instance):
        d = [box_distance_reference(scene.objects[k - 1], np.array([[x, y]]))[0] for k in (2, 3)]
        assert owner == (2, 3)[int(np.argmin(d))]


def test_view_points_of_tiny_and_absent_objects():
    rooms = [Room(0, "r", [(0, 0), (3, 0), (3, 3), (0, 3)])]
    tiny = SceneObject("plant", (1.5, 1.5, 0.5), (0.02, 0.02, 1.0))  # covers no cell centre
    scene = Scene.build("tiny", rooms, [], [], [tiny], grid=GRID)
    pts = E.view_points(scene, "plant", 0.5)
    assert len(pts) > 0 and np.all(np.hypot(pts[:, 0] - 1.5, pts[:, 1] - 1.5) <= 0.5 + 0.01 + 1e-6)
    assert E.view_points(scene, "bed").shape == (0, 2)
    assert np.all(np.isinf(E.goal_distance_field(scene, "bed")))
    with pytest.raises(KeyError, match="unknown category"):
        E.view_points(scene, "spaceship")
    with pytest.raises(ValueError, match="radius"):
        E.view_points(scene, "plant", -1.0)


def test_sight_cells_see_the_goal_through_doors_not_walls():
    """The bed (6.8, 2) in the bedroom; the door to the living room spans y in [1.5, 2.5] on
    x = 5. Hand-worked lines of sight."""
    scene = house()
    seen = E.sight_cells(scene, "bed", 5.0)
    assert not np.any(seen & ~scene.navigable)
    for x, y in [(5.5, 0.5), (7.5, 3.5), (4.5, 2.0), (1.0, 2.0), (3.0, 2.2)]:
        assert seen[cell_of(scene, x, y)], (x, y)  # the bedroom, and the door's cone
    for x, y in [(4.5, 0.5), (4.5, 3.5), (1.0, 5.0), (4.0, 5.5)]:
        assert not seen[cell_of(scene, x, y)], (x, y)  # walls between, the closet
    assert not E.sight_cells(scene, "bed", 4.0)[cell_of(scene, 1.0, 2.0)]  # 4.8 m from its box
    assert not E.sight_cells(scene, "stool", 5.0).any()  # absent
    with pytest.raises(KeyError, match="unknown category"):
        E.sight_cells(scene, "spaceship", 5.0)


# ---------------------------------------------------------------------------------- geodesics


def test_corridor_geodesic_is_the_distance_along_it():
    scene = corridor()
    field = E.goal_distance_field(scene, "chair")
    assert_fields_match(field, skfmm_field(scene, "chair"), "corridor")
    xs, _ = (np.asarray(a, np.float64) for a in scene.grid.cell_centers())
    first_view = -0.375 + 98 * CELL  # 4.525, the first cell centre within 1 m of x = 5.5
    rows = np.nonzero(scene.navigable.any(1))[0]
    for i in rows:
        cols = np.nonzero(scene.navigable[i])[0]
        cols = cols[xs[cols] < first_view]
        np.testing.assert_allclose(field[i, cols], first_view - xs[cols], atol=2e-5)
    assert np.all(field[scene.navigable & (field < 1e9)] >= 0)
    assert np.all(np.isinf(field[~scene.navigable]))


def test_l_corridor_geodesic_goes_round_the_corner():
    scene = l_corridor()
    field = E.goal_distance_field(scene, "bed")
    assert_fields_match(field, skfmm_field(scene, "bed"), "l_corridor")
    start = np.array([0.475, 0.475])
    geo = field[cell_of(scene, *start)]
    # Hand-worked: straight to the tangent of the eroded inner corner (a quarter circle of the
    # agent radius about (4, 1)), round it, then up x = 4.18 to the first view point row.
    o, r, first_view_y = np.array([4.0, 1.0]), 0.18, -0.375 + 80 * CELL  # 3.625
    d = np.linalg.norm(start - o)
    phi_s = math.atan2(*(start - o)[::-1])
    phi_t = phi_s + math.acos(r / d)  # the tangent point below the corner, about -84 degrees
    hand = math.sqrt(d * d - r * r) + r * (0.0 - phi_t) + (first_view_y - o[1])
    assert 6.4 < hand < 6.5
    # First order over-estimates the front bending round the corner by a cell or two; second
    # order lands on the hand-worked length.
    assert hand < geo < hand + 0.12, (geo, hand)
    second = ref.travel_time(scene.navigable, mask_of(scene, E.view_points(scene, "bed")), CELL,
                             order=2)[cell_of(scene, *start)]
    assert abs(second - hand) < 0.05, (second, hand)
    euclid = np.min(np.linalg.norm(E.view_points(scene, "bed") - start, axis=1))
    assert geo > euclid + 1.0


def test_unreachable_room_is_infinite_and_cannot_host_episodes():
    scene = two_rooms()
    field = E.goal_distance_field(scene, "plant")
    assert np.isfinite(field).any()
    room_a = scene.navigable & (scene.room == 0)
    assert room_a.sum() > (scene.navigable & (scene.room == 1)).sum()
    assert np.all(np.isinf(field[room_a]))
    assert_fields_match(field, skfmm_field(scene, "plant"), "two_rooms")
    with pytest.raises(E.EpisodeSamplingError, match="'two_rooms'.*plant: its view points are cut"):
        E.sample_episodes(scene, 3, 0, categories=("plant",))
    eps = E.sample_episodes(scene, 10, 0, min_geodesic=0.5)
    assert {e.object_category for e in eps} == {"chair"}


def test_house_fields_match_skfmm():
    scene = house()
    for category in ("chair", "bed", "toilet", "tv_monitor", "plant"):
        assert_fields_match(E.goal_distance_field(scene, category), skfmm_field(scene, category),
                            category)


def test_geodesic_distance_matches_skfmm_on_a_procedural_house():
    from eval.world.scenes.procedural import generate_house

    fp = generate_house(3)
    free = fp.free
    cells = np.argwhere(free)
    centre = cells[np.random.default_rng(0).integers(len(cells))]
    ii, jj = np.indices(free.shape)
    sources = free & (np.hypot(ii - centre[0], jj - centre[1]) <= 20)  # a 1 m view point disc
    got = E.geodesic_distance(free, sources, fp.grid.cell_size)
    assert_fields_match(got, ref.travel_time(free, sources, fp.grid.cell_size, order=1), fp.name)


def test_largest_component_is_four_connected():
    nav = np.zeros((6, 6), bool)
    nav[0, :3] = True  # 3 cells
    nav[1, 3] = nav[2, 4] = nav[3, 5] = True  # diagonal chain: 3 separate cells
    nav[4:, :2] = True  # 4 cells
    np.testing.assert_array_equal(E.largest_component(nav), np.pad(np.ones((2, 2), bool),
                                                                   ((4, 0), (0, 4))))
    assert not E.largest_component(np.zeros((3, 3), bool)).any()


# ---------------------------------------------------------------------------------- sampler


def check_episodes(scene, eps, lo=1.0, hi=30.0, radius=1.0):
    component = E.largest_component(scene.navigable)
    fields = {}
    for k, e in enumerate(eps):
        assert e.episode_id == str(k) and e.scene_id == scene.name
        cat = e.object_category
        assert cat in scene.categories_present()
        if cat not in fields:
            fields[cat] = (E.goal_distance_field(scene, cat, radius),
                           E.goal_set(scene, cat, radius))
        field, goals = fields[cat]
        i, j = cell_of(scene, *e.start_position)
        assert scene.navigable[i, j] and component[i, j], e
        np.testing.assert_allclose(e.start_position, scene.grid.cell_to_world(np.array([i, j])),
                                   atol=1e-6)
        assert lo <= e.geodesic_distance <= hi and e.geodesic_distance == float(field[i, j])
        euclid = np.min(np.linalg.norm(goals.view_points - np.array(e.start_position), axis=1))
        assert e.euclidean_distance == pytest.approx(euclid, abs=1e-5)
        assert e.euclidean_distance <= e.geodesic_distance * 1.001 + 1e-4
        assert e.closest_goal_id in goals.instance_ids
        assert -math.pi <= e.start_yaw < math.pi


def test_sampler_constraints_on_a_hand_built_house():
    scene = house()
    eps = E.sample_episodes(scene, 40, seed=3)
    check_episodes(scene, eps)
    # every category with a reachable view point turns up; the closet's plant never does
    assert {e.object_category for e in eps} == {"chair", "bed", "toilet", "tv_monitor", "sofa"}
    eps = E.sample_episodes(scene, 10, seed=3, categories=("bed",), min_geodesic=4.0,
                            max_geodesic=6.0, view_point_radius=0.5)
    check_episodes(scene, eps, 4.0, 6.0, 0.5)


def test_closest_goal_is_the_instance_the_geodesic_reaches():
    scene = house()
    eps = E.sample_episodes(scene, 15, seed=5, categories=("chair",), min_geodesic=0.3)
    goals = E.goal_set(scene, "chair")
    chairs = goals.instance_ids
    fields = [E.geodesic_distance(scene.navigable,
                                  mask_of(scene, goals.view_points[goals.view_instance == gid]),
                                  CELL) for gid in chairs]
    for e in eps:
        per_instance = [f[cell_of(scene, *e.start_position)] for f in fields]
        assert min(per_instance) == pytest.approx(e.geodesic_distance, abs=1e-4)
        if abs(per_instance[0] - per_instance[1]) > 0.05:
            assert e.closest_goal_id == chairs[int(np.argmin(per_instance))]


def test_sampler_is_deterministic_from_scene_and_seed():
    scene = house()
    a = E.sample_episodes(scene, 12, seed=7)
    assert a == E.sample_episodes(scene, 12, seed=7)
    assert a == E.sample_episodes(Scene.from_dict(scene.to_dict()), 12, seed=7)
    assert a != E.sample_episodes(scene, 12, seed=8)
    renamed = Scene.from_dict({**scene.to_dict(), "name": "other_house"})
    b = E.sample_episodes(renamed, 12, seed=7)
    assert [e.start_position for e in b] != [e.start_position for e in a]
    # the same in a fresh process with another hash seed
    code = ("import sys; sys.path.insert(0, %r); from tests.test_episodes import house; "
            "from eval.world.episodes import sample_episodes; "
            "print(repr([tuple(vars(e).values()) for e in sample_episodes(house(), 12, 7)]))"
            % str(ROOT))
    env = {**os.environ, "PYTHONHASHSEED": "12345", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120, check=True).stdout
    assert out.strip() == repr([tuple(vars(e).values()) for e in a])


def test_straight_episodes_are_thinned():
    scene = corridor()  # every start sees its nearest view point straight ahead: ratio 1
    eps = E.sample_episodes(scene, 5, 0, easy_ratio=None)
    assert all(e.geodesic_distance == pytest.approx(e.euclidean_distance, abs=1e-4) for e in eps)
    with pytest.raises(E.EpisodeSamplingError,
                       match=r"'corridor': kept 0 of 5 episodes in 50 draws \(50 thinned"):
        E.sample_episodes(scene, 5, 0, easy_keep=lambda ratio: 0.0, max_tries=50)
    seen = []
    kept = E.sample_episodes(scene, 3, 0, easy_keep=lambda ratio: seen.append(ratio) or 0.5)
    assert len(kept) == 3 and all(r == pytest.approx(1.0, abs=1e-4) for r in seen)
    assert len(seen) >= 3
    assert E.habitat_keep_rate(1.0) == pytest.approx(0.008)
    assert E.habitat_keep_rate(1.05) == pytest.approx(0.098)
    assert E.habitat_keep_rate(0.5) == 1.0


def test_sampler_errors():
    scene = house()
    with pytest.raises(E.EpisodeSamplingError,
                       match=r"'test_house': no ObjectNav episode.*fireplace: absent"):
        E.sample_episodes(scene, 2, 0, categories=("fireplace",))
    with pytest.raises(E.EpisodeSamplingError, match="bed: no start .* \\[20.0, 30.0\\]"):
        E.sample_episodes(scene, 2, 0, categories=("bed",), min_geodesic=20.0)
    with pytest.raises(ValueError, match="min_geodesic"):
        E.sample_episodes(scene, 2, 0, min_geodesic=5.0, max_geodesic=1.0)
    with pytest.raises(ValueError, match="seed"):
        E.sample_episodes(scene, 2, -1)
    with pytest.raises(KeyError, match="unknown category"):
        E.sample_episodes(scene, 2, 0, categories=("spaceship",))
    assert E.sample_episodes(scene, 0, 0) == []


@pytest.mark.skipif(not (PROCTHOR / "asset-database.json").is_file(),
                    reason=f"ProcTHOR houses not found under {PROCTHOR}")
def test_on_a_procthor_house():
    from eval.world.scenes.procthor import load_procthor

    (scene,), _ = load_procthor(PROCTHOR / "dev" / "house_7.json",
                                PROCTHOR / "asset-database.json", shape=(480, 480))
    eps = E.sample_episodes(scene, 12, seed=0)
    check_episodes(scene, eps)
    for category in sorted({e.object_category for e in eps})[:2]:
        assert_fields_match(E.goal_distance_field(scene, category), skfmm_field(scene, category),
                            f"{scene.name} {category}")


# ---------------------------------------------------------------------------------- habitat files


def test_frame_conversion_hand_worked():
    assert H.to_habitat_position((1.0, 2.0), 0.5) == [1.0, 0.5, -2.0]
    assert H.from_habitat_position([1.0, 0.5, -2.0]) == (1.0, 2.0, 0.5)
    s = math.sqrt(0.5)
    # rotation theta about +y -> facing; habitat forward (-sin t, 0, -cos t) -> project yaw
    cases = [([0, 0, 0, 1], math.pi / 2),  # theta 0: habitat -z = project +y
             ([0, s, 0, s], -math.pi),  # theta pi/2: habitat -x = project -x (yaw pi, wrapped)
             ([0, -s, 0, s], 0.0),  # theta -pi/2: habitat +x = project +x
             ([0, 1, 0, 0], -math.pi / 2)]  # theta pi: habitat +z = project -y
    for q, yaw in cases:
        assert H.quaternion_to_yaw(q) == pytest.approx(yaw, abs=1e-12)
        assert H.quaternion_to_yaw([-v for v in q]) == pytest.approx(yaw, abs=1e-12)
        np.testing.assert_allclose(np.abs(H.yaw_to_quaternion(yaw)), np.abs(q), atol=1e-12)
    assert H.quaternion_to_yaw([0, 2, 0, 2]) == pytest.approx(-math.pi)  # not normalised
    # a pitched agent keeps its heading: yaw about +y by t, then pitch about its local x
    t, p = 0.7, 0.4
    qy = np.array([0, math.sin(t / 2), 0, math.cos(t / 2)])
    qx = np.array([math.sin(p / 2), 0, 0, math.cos(p / 2)])
    (x1, y1, z1, w1), (x2, y2, z2, w2) = qy, qx
    q = [w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2]
    assert H.quaternion_to_yaw(q) == pytest.approx(t + math.pi / 2)
    for yaw in np.linspace(-math.pi, math.pi, 13, endpoint=False):
        assert H.quaternion_to_yaw(H.yaw_to_quaternion(yaw)) == pytest.approx(yaw, abs=1e-12)
    with pytest.raises(ValueError, match="rotation quaternion"):
        H.quaternion_to_yaw([0, 0, 0, 0])
    with pytest.raises(ValueError, match="straight up"):
        H.quaternion_to_yaw([s, 0, 0, s])


def written_dataset(tmp_path, name="episodes.json.gz"):
    scene = house()
    eps = E.sample_episodes(scene, 10, seed=1)
    goals = [E.goal_set(scene, c) for c in sorted({e.object_category for e in eps})]
    return eps, goals, H.write_objectnav(tmp_path / name, eps, goals)


def test_habitat_round_trip(tmp_path):
    eps, goals, path = written_dataset(tmp_path)
    assert path.read_bytes()[:2] == b"\x1f\x8b"
    data = json.loads(gzip.decompress(path.read_bytes()))
    ep = data["episodes"][0]
    assert set(ep) >= {"episode_id", "scene_id", "start_position", "start_rotation",
                       "object_category", "info"}
    assert set(ep["info"]) == {"geodesic_distance", "euclidean_distance", "closest_goal_object_id"}
    assert ep["start_position"] == [eps[0].start_position[0], 0.0, -eps[0].start_position[1]]
    goal = data["goals_by_category"][f"test_house_{eps[0].object_category}"][0]
    assert set(goal) >= {"object_id", "object_category", "position", "view_points"}
    assert set(goal["view_points"][0]) == {"agent_state", "iou"}
    assert set(data["category_to_task_category_id"]) == {g.category for g in goals}

    back, back_goals = H.read_objectnav(path)
    assert len(back) == len(eps)
    for a, b in zip(eps, back):
        assert math.isclose(a.start_yaw, b.start_yaw, abs_tol=1e-12)
        assert vars(a) | {"start_yaw": 0} == vars(b) | {"start_yaw": 0}
    assert set(back_goals) == {H.goals_key(g.scene_id, g.category) for g in goals}
    for g in goals:
        b = back_goals[H.goals_key(g.scene_id, g.category)]
        assert (b.scene_id, b.category, b.instance_ids) == (g.scene_id, g.category, g.instance_ids)
        for field in ("centers", "view_points", "view_instance"):
            np.testing.assert_array_equal(getattr(b, field), getattr(g, field), err_msg=field)
            assert getattr(b, field).dtype == getattr(g, field).dtype
    # plain JSON, a floor height and habitat-lab's older layout (goals inline) read the same
    plain = H.write_objectnav(tmp_path / "plain.json", eps, goals, floor_height=1.5)
    assert json.loads(plain.read_text())["episodes"][0]["start_position"][1] == 1.5
    assert H.read_objectnav(plain, floor_height=1.5)[0] == back
    inline = {"episodes": [{**e, "goals": data["goals_by_category"][
        H.goals_key(e["scene_id"], e["object_category"])]} for e in data["episodes"]]}
    for e in inline["episodes"][::2]:
        del e["object_category"]  # older files leave it to the goals
    (tmp_path / "inline.json").write_text(json.dumps(inline))
    back_inline, goals_inline = H.read_objectnav(tmp_path / "inline.json")
    assert back_inline == back and set(goals_inline) == set(back_goals)


def test_habitat_errors(tmp_path):
    eps, goals, path = written_dataset(tmp_path)
    data = json.loads(gzip.decompress(path.read_bytes()))

    def broken(edit, name):
        d = json.loads(json.dumps(data))
        edit(d)
        p = tmp_path / name
        p.write_bytes(gzip.compress(json.dumps(d).encode()))
        return p

    p = broken(lambda d: d["episodes"][2].pop("start_rotation"), "no_rot.json.gz")
    with pytest.raises(ValueError, match=r"no_rot\.json\.gz: episodes\[2\]: missing key "
                                         r"'start_rotation'"):
        H.read_objectnav(p)
    p = broken(lambda d: d["episodes"][4]["info"].pop("geodesic_distance"), "no_geo.json.gz")
    with pytest.raises(ValueError, match=r"no_geo\.json\.gz: episodes\[4\]\.info: missing key "
                                         r"'geodesic_distance'"):
        H.read_objectnav(p)
    p = broken(lambda d: d["episodes"][1].update(start_position=[1.0, 2.0]), "short.json.gz")
    with pytest.raises(ValueError, match=r"short\.json\.gz: episodes\[1\]: start_position must"):
        H.read_objectnav(p)
    key = H.goals_key(eps[0].scene_id, eps[0].object_category)
    p = broken(lambda d: d["goals_by_category"][key][0]["view_points"][0].pop("agent_state"),
               "no_state.json.gz")
    with pytest.raises(ValueError, match=r"no_state\.json\.gz: goals_by_category\['"
                       + key + r"'\]\[0\]\.view_points\[0\]: missing key 'agent_state'"):
        H.read_objectnav(p)
    p = broken(lambda d: d["goals_by_category"].pop(key), "no_goals.json.gz")
    with pytest.raises(ValueError,
                       match=r"no_goals\.json\.gz: episodes\[0\]: no goals_by_category"):
        H.read_objectnav(p)
    (tmp_path / "junk.json.gz").write_bytes(b"\x1f\x8b not gzip")
    with pytest.raises(ValueError, match=r"junk\.json\.gz: not a \(gzipped\) JSON"):
        H.read_objectnav(tmp_path / "junk.json.gz")
    with pytest.raises(ValueError, match="episode 0 .*no goal set"):
        H.write_objectnav(tmp_path / "x.json.gz", eps, [])
