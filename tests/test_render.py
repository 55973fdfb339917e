"""Tests for eval.world.sim.render: the first-person renderer against embree ray casting on the scene's
mesh, its camera conventions, hand-worked views, batching and compilation."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from eval.world.scenes import Room, Scene, SceneObject, Wall
from eval.world.scenes.mesh import node_category, scene_to_mesh
from eval.world.scenes.vocabulary import DOOR, FLOOR, VOID, WALL, category_id, palette
from eval.world.sim.render import CameraConfig, camera_pose, render, render_batch
from eval.world.sim.scene_arrays import stack_scenes

from .conftest import PROCTHOR
from .test_mesh import two_rooms

CAMERA = CameraConfig()
PITCHED = CameraConfig(pitch_deg=20.0)
BATCH = 3


def box_room() -> Scene:
    """An empty 4 x 3 m room (walls 0.1 thick, 2.5 high, on cell boundaries) with a box 0.5 m high
    whose front face is 1.8 m ahead of an agent at (1, 1.5) facing +x."""
    room = Room(0, "office", np.array([[0, 0], [4, 0], [4, 3], [0, 3.0]]))
    walls = [Wall((0, 0), (4, 0)), Wall((4, 0), (4, 3)), Wall((4, 3), (0, 3)), Wall((0, 3), (0, 0))]
    box = SceneObject("cabinet", (3.0, 1.5, 0.25), (0.4, 0.4, 0.5))
    return Scene.build("box_room", [room], walls, [], [box])


def load_houses(cell_size: float) -> list[Scene]:
    """Procedural and (when the data is there) ProcTHOR houses."""
    from eval.world.scenes.procedural import generate_house

    scenes = [generate_house(seed, cell_size=cell_size) for seed in (1, 2)]
    if (PROCTHOR / "asset-database.json").is_file():
        from eval.world.scenes.procthor import load_procthor

        for k in (0, 13):
            (scene,), _ = load_procthor(PROCTHOR / "dev" / f"house_{k}.json",
                                        PROCTHOR / "asset-database.json", cell_size=cell_size)
            scenes.append(scene)
    return scenes


@pytest.fixture(scope="module")
def houses() -> list[Scene]:
    """The hand-built houses, then the others, at 5 cm."""
    return [box_room(), two_rooms(), *load_houses(0.05)]


@pytest.fixture(scope="module")
def arrays(houses):
    return stack_scenes(houses)


def navigable_poses(scene: Scene, n: int, seed: int) -> list[tuple[float, float, float]]:
    """``n`` poses on navigable cells, facing random ways."""
    rng = np.random.default_rng(seed)
    ii, jj = np.nonzero(scene.navigable)
    picks = rng.choice(len(ii), n, replace=False)
    xy = np.asarray(scene.grid.cell_to_world(np.stack([ii[picks], jj[picks]], -1)))
    return [(float(x), float(y), float(rng.uniform(-math.pi, math.pi))) for x, y in xy]


def pixel_rays(pose, camera: CameraConfig):
    """The camera's pixel rays in the world: origin f64[3], directions f64[h, w, 3] scaled to unit
    z-depth (so a point at z-depth d is origin + d * direction)."""
    T = np.asarray(camera_pose(jnp.asarray(pose, jnp.float32), camera), np.float64)
    K = camera.intrinsics().astype(np.float64)
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
    return T[:3, 3], pix @ np.linalg.inv(K).T @ T[:3, :3].T


class EmbreeCamera:
    """The same camera cast with trimesh's embree ray caster against ``scene_to_mesh(scene)``."""

    def __init__(self, scene: Scene):
        mesh = scene_to_mesh(scene)
        names = list(mesh.graph.nodes_geometry)
        parts = [mesh.geometry[n] for n in names]
        self.face_category = np.concatenate([np.full(len(p.faces), node_category(n))
                                             for n, p in zip(names, parts)])
        self.caster = trimesh.ray.ray_pyembree.RayMeshIntersector(trimesh.util.concatenate(parts))

    def view(self, pose, camera: CameraConfig):
        """(z-depth f64[h, w], 0 where nothing within max_depth; category i32[h, w])."""
        origin, dirs = pixel_rays(pose, camera)
        dirs = dirs.reshape(-1, 3)
        unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(origin, unit.shape)
        hit, ray, tri = self.caster.intersects_location(origins, unit, multiple_hits=False)
        depth = np.zeros(len(unit))
        category = np.zeros(len(unit), np.int32)
        depth[ray] = np.linalg.norm(hit - origin, axis=1) / np.linalg.norm(dirs[ray], axis=1)
        category[ray] = self.face_category[tri]
        far = depth > camera.max_depth
        depth[far], category[far] = 0.0, VOID
        shape = (camera.height, camera.width)
        return depth.reshape(shape), category.reshape(shape)


def test_parity_with_embree(houses, arrays):
    """Over views in several houses at the default 5 cm cells (pitched ones in the hand-built
    houses): median |z-depth difference| <= 2 cm and categories agree on >= 98% of the pixels both
    casters hit. Per house the bounds are looser, 3 cm and 97.5%: ProcTHOR's walls sit at
    arbitrary offsets, so the 5 cm raster alone moves their faces by up to 2.5 cm."""
    errors, agree = [], []
    for s, scene in enumerate(houses):
        e, a = _parity(scene, arrays, s, pitched=s < 2)
        assert np.median(e) <= 0.03 and a.mean() >= 0.975, (scene.name, np.median(e), a.mean())
        errors.append(e)
        agree.append(a)
    assert np.median(np.concatenate(errors)) <= 0.02
    assert np.concatenate(agree).mean() >= 0.98


def _parity(scene: Scene, arrays, s: int, pitched: bool):
    """(|z-depth differences| over pixels hit by both casters, category agreement there)."""
    embree = EmbreeCamera(scene)
    views = [(pose, CAMERA) for pose in navigable_poses(scene, 8, seed=s)]
    if pitched:
        views += [(pose, PITCHED) for pose in navigable_poses(scene, 2, seed=10 + s)]
    errors, agree = [], []
    for pose, camera in views:
        obs = render(arrays, s, jnp.asarray(pose, jnp.float32), camera)
        depth, category = np.asarray(obs.depth), np.asarray(obs.category)
        ref_depth, ref_category = embree.view(pose, camera)
        both = (depth > 0) & (ref_depth > 0)
        # nearly every pixel is hit by both or by neither
        assert (both | ((depth == 0) & (ref_depth == 0))).mean() > 0.97, (scene.name, pose)
        errors.append(np.abs(depth - ref_depth)[both])
        agree.append(category[both] == ref_category[both])
    return np.concatenate(errors), np.concatenate(agree)


def test_back_projected_depth_lands_on_the_surfaces(houses, arrays):
    """Every hit pixel, back-projected with K and camera_pose, lies on a surface of what it shows:
    floor points at z = 0 on floor cells; a millimetre further along the ray, inside a wall cell,
    a door's lintel or a band of the object it names."""
    L = arrays.band_instance.shape[1]
    for s in (1, 2, len(houses) - 1):
        scene = houses[s]
        for pose in navigable_poses(scene, 2, seed=30 + s):
            for camera in (CAMERA, PITCHED):
                obs = render(arrays, s, jnp.asarray(pose, jnp.float32), camera)
                depth, category, instance = (np.asarray(a) for a in obs[:3])
                K, T = np.asarray(obs.K, np.float64), np.asarray(obs.camera_pose, np.float64)
                u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
                cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T * depth[..., None]
                points = cam @ T[:3, :3].T + T[:3, 3]
                hit = depth > 0
                floor = hit & (category == FLOOR)
                assert np.abs(points[floor][:, 2]).max(initial=0) < 1e-4

                rays = points - T[:3, 3]  # zero where nothing was hit
                length = np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-9)
                inner = points + 1e-3 * rays / length
                grid = scene.grid
                ij = np.floor((inner[..., 1::-1] - grid.origin[::-1]) / grid.cell_size).astype(int)
                i, j = ij[..., 0].clip(0, grid.shape[0] - 1), ij[..., 1].clip(0, grid.shape[1] - 1)
                z = inner[..., 2]
                ok = np.zeros(depth.shape, bool)
                ok |= (category == WALL) & scene.wall[i, j] & (z >= 0) & (z <= scene.wall_height)
                ok |= (category == DOOR) & scene.door[i, j] & (z >= scene.door_top[i, j] - 1e-4)
                for layer in range(L):
                    ok |= ((instance == scene.band_instance[layer, i, j]) & (instance > 0)
                           & (z >= scene.band_lo[layer, i, j] - 1e-4)
                           & (z <= scene.band_hi[layer, i, j] + 1e-4))
                solid = hit & ~floor
                assert solid.any()
                # a ray through a cell's corner may land in the neighbouring cell
                assert ok[solid].mean() > 0.995, (scene.name, pose, camera.pitch_deg, ok[solid].mean())


def test_facing_a_wall_and_a_low_box(arrays):
    """box_room from (1, 1.5) facing +x: the box's front at 1.8 m, its top face 0.5 m high, the
    wall's face at 2.95 m, the horizon between rows 59 and 60."""
    obs = render(arrays, 0, jnp.array([1.0, 1.5, 0.0]), CAMERA)
    depth, category = np.asarray(obs.depth), np.asarray(obs.category)
    f, cy = CAMERA.focal, CAMERA.intrinsics()[1, 2]
    h = CAMERA.camera_height
    centre = [79, 80]
    rows = np.arange(CAMERA.height)
    yn = (rows - cy) / f

    box_top = math.ceil(cy + f * (h - 0.5) / 2.2)  # the top face's far edge
    box_front = math.ceil(cy + f * (h - 0.5) / 1.8)  # the front face's top edge
    floor_from = math.ceil(cy + f * h / 1.8)  # rays reaching the floor before the box
    cabinet = category_id("cabinet")
    for u in centre:
        col_cat, col_depth = category[:, u], depth[:, u]
        assert (col_cat[:box_top] == np.where(yn[:box_top] < -(2.5 - h) / 2.95, VOID, WALL)).all()
        wall = col_cat == WALL
        np.testing.assert_allclose(col_depth[wall], 2.95, atol=1e-4)
        assert (col_cat[box_top:floor_from] == cabinet).all()
        # the top face: z-depth (h - 0.5) / yn; the front face: 1.8
        top = slice(box_top, box_front)
        np.testing.assert_allclose(col_depth[top], (h - 0.5) / yn[top], rtol=1e-5)
        np.testing.assert_allclose(col_depth[box_front:floor_from], 1.8, atol=1e-4)
        assert (col_cat[floor_from:] == FLOOR).all()
        np.testing.assert_allclose(col_depth[floor_from:], h / yn[floor_from:], rtol=1e-5)
    # the floor lies below the horizon only; pitched down, the horizon rises by f tan(pitch)
    assert not (category[: int(cy) + 1] == FLOOR).any()
    assert (category[floor_from, 40:120] == FLOOR).all()
    pitched = np.asarray(render(arrays, 0, jnp.array([1.0, 1.5, 0.0]), PITCHED).category)
    horizon = cy - f * math.tan(math.radians(PITCHED.pitch_deg))
    assert not (pitched[: math.floor(horizon) + 1] == FLOOR).any()
    assert (pitched[math.floor(horizon) + 1:] == FLOOR).any()


def test_an_object_taller_than_the_walls_shows_over_a_wall():
    """Walks stop at a wall that hides everything behind it, but not where an object stands taller
    than the walls: a 4.5 m shelf 2 m behind a 2.5 m partition 3 m ahead, across the whole view,
    shows above it, as embree sees it; the same shelf 2 m high stays hidden."""
    room = Room(0, "office", np.array([[0, 0], [8, 0], [8, 3], [0, 3.0]]))
    walls = [Wall((0, 0), (8, 0)), Wall((8, 0), (8, 3)), Wall((8, 3), (0, 3)), Wall((0, 3), (0, 0)),
             Wall((4.0, 0.0), (4.0, 3.0))]
    shelf = category_id("cabinet")
    pose = (1.0, 1.5, 0.0)
    seen = []
    for height in (4.5, 2.0):
        scene = Scene.build("partition", [room], walls, [],
                            [SceneObject("cabinet", (6.0, 1.5, height / 2), (0.4, 0.4, height))])
        obs = render(stack_scenes([scene]), 0, jnp.asarray(pose, jnp.float32), CAMERA)
        category, depth = np.asarray(obs.category), np.asarray(obs.depth)
        ref_depth, ref_category = EmbreeCamera(scene).view(pose, CAMERA)
        both = (depth > 0) & (ref_depth > 0)
        assert (category[both] == ref_category[both]).mean() > 0.98
        seen.append(int((category == shelf).sum()))
        assert abs(seen[-1] - int((ref_category == shelf).sum())) <= 0.1 * max(seen[-1], 10)
    assert seen[0] > 30 and seen[1] == 0, seen


def test_camera_conventions():
    K = CAMERA.intrinsics()
    assert K.dtype == np.float32
    np.testing.assert_allclose(K, [[CAMERA.focal, 0, 79.5], [0, CAMERA.focal, 59.5], [0, 0, 1]])
    np.testing.assert_allclose(2 * math.degrees(math.atan(80 / K[0, 0])), 79.0)
    assert hash(CAMERA) == hash(CameraConfig())
    T = np.asarray(camera_pose(jnp.array([1.0, 2.0, math.pi / 2]), PITCHED))
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 0.88])
    # x right, y down, z forward: looking along +y, pitched down by 20 degrees
    p = math.radians(20)
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(R[:, 2], [0, math.cos(p), -math.sin(p)], atol=1e-6)
    np.testing.assert_allclose(R[:, 1], [0, -math.sin(p), -math.cos(p)], atol=1e-6)
    with pytest.raises(ValueError, match="pitch"):
        CameraConfig(pitch_deg=90)


def test_rgb_is_the_shaded_palette(arrays):
    obs = render(arrays, 0, jnp.array([0.5, 0.5, 0.6]), CAMERA)
    rgb, category, depth = np.asarray(obs.rgb), np.asarray(obs.category), np.asarray(obs.depth)
    assert rgb.dtype == np.uint8 and rgb.shape == (120, 160, 3)
    assert (rgb[category == VOID] == 0).all()
    colours = palette().astype(float)[category]
    hit = category != VOID
    ratio = rgb[hit].astype(float) / np.maximum(colours[hit], 1)
    bright = ratio.max(-1)
    assert (bright <= 1.0 + 1e-6).all() and (bright > 0.25).all()
    near, far = hit & (category == FLOOR) & (depth < 1.6), hit & (category == FLOOR) & (depth > 2.5)
    assert near.any() and far.any()
    assert rgb[near].mean() > rgb[far].mean()  # darker with distance


def test_batches_equal_a_loop(houses, arrays):
    scenes = [0, 1, 2]  # BATCH episodes; pitched, the two small houses
    poses = [navigable_poses(houses[s], 1, seed=40 + k)[0] for k, s in enumerate(scenes)]
    for camera, n in ((CAMERA, BATCH), (PITCHED, 2)):
        batch = render_batch(arrays, jnp.array(scenes[:n]), jnp.asarray(poses[:n], jnp.float32), camera)
        for k in range(n):
            one = render(arrays, scenes[k], jnp.asarray(poses[k], jnp.float32), camera)
            for a, b in zip(batch, one):
                np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_compiles_once_for_new_poses_and_scenes(arrays):
    from eval.world.sim.render import _render, _render_batch

    render(arrays, 0, [1.0, 1.5, 0.0], CAMERA)
    size = _render._cache_size()
    for k in range(3):
        scene = (k % 2, jnp.int32(k % 2), np.int64(k % 2))[k]
        render(arrays, scene, np.array([1.0 + 0.1 * k, 1.5, 0.2 * k]), CAMERA)
    assert _render._cache_size() == size
    render_batch(arrays, [0] * BATCH, np.ones((BATCH, 3)), CAMERA)
    size = _render_batch._cache_size()
    render_batch(arrays, jnp.ones(BATCH, jnp.int32), jnp.zeros((BATCH, 3)), CAMERA)
    assert _render_batch._cache_size() == size
