"""Tests for perception's geometry: back-projection, BEV occupancy (on rendered houses, with the
renderer's depth and poses as oracle perception), the Sim(3) alignment and the stage buffer."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from eval.world.scenes.procedural import generate_house
from eval.world.scenes.vocabulary import FLOOR
from eval.world.sim import render_batch, stack_scenes
from perception.alignment import align_stage, mean_rotation, to_world, umeyama
from perception.backproject import backproject, backproject_pixels
from perception import free_space
from perception.occupancy import (MIN_HITS, OBSTACLE_BAND, empty, inflate, occupied_cells,
                                  planner_inputs, update, update_from_depth)
from perception.stage import StageBuffer
from perception.types import MAX_STAGE_FRAMES, GeometryPrediction, StageFrames

from .conftest import PROCTHOR, procthor_available

SCAN, WALK, STEP = 12, 8, 0.25  # a 360 degree scan in 30 degree turns, then 8 steps of 0.25 m


def random_rotations(gen: torch.Generator, B: int, dtype=torch.float64) -> torch.Tensor:
    """f[B, 3, 3] rotations (QR of Gaussian matrices, signs fixed to det +1)."""
    Q, Rq = torch.linalg.qr(torch.randn(B, 3, 3, generator=gen, dtype=dtype))
    Q = Q * torch.sign(torch.diagonal(Rq, dim1=-2, dim2=-1))[:, None, :]
    return Q * torch.linalg.det(Q)[:, None, None]


def apply(s, R, t, x):
    """s R x + t for x f[B, N, 3]."""
    return s[:, None, None] * x @ R.transpose(-1, -2) + t[:, None]


def rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


def rotation_error(Ra, Rb) -> torch.Tensor:
    return (Ra - Rb).flatten(1).norm(dim=-1)


# ------------------------------------------------------------------------------ rendered houses


def scene_list():
    scenes = [generate_house(1)]
    if procthor_available():
        from eval.world.scenes.procthor import load_procthor

        (house,), _ = load_procthor(PROCTHOR / "dev" / "house_0.json",
                                    PROCTHOR / "asset-database.json")
        scenes.append(house)
    return scenes


def scan_and_walk(scene, seed: int = 0) -> np.ndarray:
    """f32[SCAN + WALK, 3] poses: a scan at a roomy navigable cell, then a straight walk along the
    first scan direction that stays navigable."""
    rng = np.random.default_rng(seed)
    clearance = ndimage.distance_transform_edt(scene.navigable)
    ii, jj = np.nonzero(clearance >= np.quantile(clearance[scene.navigable], 0.9))
    k = rng.integers(len(ii))
    xy = np.asarray(scene.grid.cell_to_world(np.stack([ii[k], jj[k]])), np.float64)
    yaws = np.arange(SCAN) * 2 * np.pi / SCAN
    for yaw in yaws:
        path = xy + STEP * np.arange(1, WALK + 1)[:, None] * [np.cos(yaw), np.sin(yaw)]
        rc = np.asarray(scene.grid.world_to_cell(path))
        if scene.navigable[rc[:, 0], rc[:, 1]].all():
            break
    else:
        raise AssertionError(f"{scene.name}: no straight walk from {xy}")
    poses = [(*xy, a) for a in yaws] + [(*p, yaw) for p in path]
    return np.array(poses, np.float32)


@pytest.fixture(scope="module")
def rendered():
    """(scenes, frames): every scene's scan and walk rendered, as torch tensors [S, T, ...]:
    depth, K, pose (world-from-camera) and the floor mask (oracle perception)."""
    scenes = scene_list()
    poses = np.stack([scan_and_walk(s) for s in scenes])
    S, T = poses.shape[:2]
    obs = render_batch(stack_scenes(scenes), np.repeat(np.arange(S), T).astype(np.int32),
                       poses.reshape(S * T, 3))
    grab = lambda a: torch.from_numpy(np.array(a)).reshape((S, T) + a.shape[1:])  # noqa: E731
    frames = dict(depth=grab(obs.depth), K=grab(obs.K), pose=grab(obs.camera_pose),
                  floor=grab(obs.category) == FLOOR)
    return scenes, frames


def occupancy(scenes, frames, stride: int = 1, episodes=None):
    """The accumulated map of ``episodes`` (all by default) from their rendered frames."""
    idx = list(range(len(scenes))) if episodes is None else episodes
    f = {k: v[idx] for k, v in frames.items()}
    points, valid = backproject(f["depth"], f["K"], f["pose"], stride=stride)
    origin = torch.tensor([scenes[i].grid.origin for i in idx])
    H = max(s.grid.shape[0] for s in scenes)
    W = max(s.grid.shape[1] for s in scenes)
    state = empty(len(idx), (H, W), origin, scenes[0].grid.cell_size)
    return update(state, points, valid, f["floor"][..., ::stride, ::stride],
                  eye=f["pose"][:, :, None, None, :3, 3])


def padded(a: np.ndarray, shape) -> np.ndarray:
    out = np.zeros(shape, a.dtype)
    out[: a.shape[0], : a.shape[1]] = a
    return out


# ------------------------------------------------------------------------------ back-projection


def test_backproject_round_trip():
    gen = torch.Generator().manual_seed(0)
    B, T, h, w = 2, 3, 12, 16
    f = 10.0 + 20.0 * torch.rand(B, T, generator=gen, dtype=torch.float64)
    K = torch.zeros(B, T, 3, 3, dtype=torch.float64)
    K[..., 0, 0], K[..., 1, 1], K[..., 2, 2] = f, 1.1 * f, 1.0
    K[..., 0, 2], K[..., 1, 2] = 7.5, 5.5
    pose = torch.eye(4, dtype=torch.float64).repeat(B, T, 1, 1)
    pose[..., :3, :3] = random_rotations(gen, B * T).reshape(B, T, 3, 3)
    pose[..., :3, 3] = torch.randn(B, T, 3, generator=gen, dtype=torch.float64)
    # known world points: each pixel's, at a random depth; projecting them must give that pixel
    depth = 0.5 + 5 * torch.rand(B, T, h, w, generator=gen, dtype=torch.float64)
    v, u = torch.meshgrid(*(torch.arange(n, dtype=torch.float64) for n in (h, w)), indexing="ij")
    cam = torch.stack([(u - K[..., 0, 2, None, None]) / K[..., 0, 0, None, None],
                       (v - K[..., 1, 2, None, None]) / K[..., 1, 1, None, None],
                       torch.ones(B, T, h, w, dtype=torch.float64)], -1) * depth[..., None]
    rot, centre = pose[..., :3, :3], pose[:, :, None, None, :3, 3]
    world = torch.einsum("btij,bthwj->bthwi", rot, cam) + centre
    back = torch.einsum("btji,bthwj->bthwi", rot, world - centre)
    pix = torch.einsum("btij,bthwj->bthwi", K, back)
    assert torch.allclose(pix[..., 0] / pix[..., 2], u.expand_as(depth), atol=1e-9)
    assert torch.allclose(pix[..., 1] / pix[..., 2], v.expand_as(depth), atol=1e-9)
    assert torch.allclose(pix[..., 2], depth, atol=1e-9)

    points, valid = backproject(depth, K, pose)
    assert valid.all() and points.shape == (B, T, h, w, 3)
    assert torch.allclose(points, world, atol=1e-9)
    points2, valid2 = backproject(depth.float(), K.float(), pose.float(), stride=3)
    assert points2.shape == (B, T, 4, 6, 3) and valid2.all()
    assert torch.allclose(points2.double(), world[:, :, ::3, ::3], atol=1e-4)


def test_backproject_invalid_depth_dropped():
    depth = torch.full((1, 1, 2, 4), 2.0)
    depth[0, 0, 0] = torch.tensor([math.nan, 0.0, -1.0, 0.05])
    depth[0, 0, 1, 0], depth[0, 0, 1, 1] = 10.5, math.inf
    K = torch.tensor([[2.0, 0, 1.5], [0, 2.0, 0.5], [0, 0, 1]]).expand(1, 1, 3, 3)
    points, valid = backproject(depth, K, torch.eye(4).expand(1, 1, 4, 4))
    expected = torch.tensor([[False] * 4, [False, False, True, True]])
    assert torch.equal(valid[0, 0], expected)
    assert torch.isfinite(points).all() and (points[~valid] == 0).all()


def test_backproject_rendered_floor_and_camera(rendered):
    """The renderer's floor pixels land on z = 0, every point is below the walls' top."""
    scenes, f = rendered
    points, valid = backproject(f["depth"], f["K"], f["pose"])
    floor = valid & f["floor"]
    assert floor.sum() > 1000
    assert points[..., 2][floor].abs().max() < 1e-3
    assert points[..., 2][valid].max() < max(s.wall_height for s in scenes) + 1e-3



def test_backproject_planar_layout_and_chosen_pixels(rendered):
    """The planar layout holds the same points; ``backproject_pixels`` gives the same points, to
    the last bit, for chosen pixels (one frame entry broadcast over a row of pixels)."""
    _, f = rendered
    depth = f["depth"].clone()
    depth[0, 0, :3] = math.nan  # invalid pixels come out as 0 either way
    points, valid = backproject(depth, f["K"], f["pose"], stride=2)
    planar, valid2 = backproject(depth, f["K"], f["pose"], stride=2, planar=True)
    assert torch.equal(points, planar) and torch.equal(valid, valid2)
    assert planar.movedim(-1, 0).is_contiguous() and points.is_contiguous()
    full, ok = backproject(depth, f["K"], f["pose"])
    S, T, h, w = depth.shape
    gen = torch.Generator().manual_seed(0)
    frame = torch.randint(0, S * T, (50, 1), generator=gen)
    pixel = torch.randint(0, h * w, (50, 40), generator=gen)
    pixel[0, :5] = torch.arange(5)  # the NaN pixels
    chosen, chosen_ok = backproject_pixels(depth, f["K"], f["pose"], frame, pixel)
    assert torch.equal(chosen, full.reshape(S * T, h * w, 3)[frame, pixel])
    assert torch.equal(chosen_ok, ok.reshape(S * T, h * w)[frame, pixel])

# ------------------------------------------------------------------------------ occupancy


def test_occupancy_matches_rendered_houses(rendered):
    """Oracle perception (true depth, poses and floor mask) on a scan and a short walk: the
    obstacle and free-floor maps agree with the scene over seen cells, and the complement of the
    inflated obstacles matches the scene's navigable map (IoU over seen cells >= 0.9)."""
    scenes, f = rendered
    state = occupancy(scenes, f)
    obstacle, unknown, floor = planner_inputs(state, agent_radius=0.18)
    for b, scene in enumerate(scenes):
        shape = state.shape
        seen = ~unknown[b].numpy()
        truth_obstacle = padded(scene.obstacle, shape)
        truth_nav = padded(scene.navigable, shape)
        occupied = (state.obstacle[b] >= MIN_HITS).numpy()
        precision = (occupied & truth_obstacle).sum() / occupied.sum()
        recall = (occupied & truth_obstacle & seen).sum() / (truth_obstacle & seen).sum()
        free = floor[b].numpy()
        free_precision = (free & padded(scene.free, shape)).sum() / free.sum()
        nav = ~obstacle[b].numpy()
        iou = (nav & truth_nav & seen).sum() / ((nav | truth_nav) & seen).sum()
        assert seen.sum() > 4000, scene.name
        assert precision > 0.95 and recall > 0.7, (scene.name, precision, recall)
        assert free_precision > 0.99, (scene.name, free_precision)
        assert iou >= 0.9, (scene.name, iou)


def test_occupancy_batch_equals_loop(rendered):
    scenes, f = rendered
    together = occupancy(scenes, f, stride=2)
    for b in range(len(scenes)):
        alone = occupancy(scenes, f, stride=2, episodes=[b])
        for field in ("obstacle", "floor", "explored"):
            assert torch.equal(getattr(together, field)[b], getattr(alone, field)[0]), field


@pytest.mark.parametrize("stride", [1, 2])
def test_occupancy_from_depth_matches_update(rendered, stride):
    """``update_from_depth`` bins each ray straight from the depth: the map of the points, up to
    the points within a rounding of a cell edge; missing frames (garbage cameras) are skipped, and
    a camera off its map takes the points' path."""
    scenes, f = rendered
    f = {k: v.clone() for k, v in f.items()}
    S, T = f["depth"].shape[:2]
    frame_valid = torch.ones(S, T, dtype=torch.bool)
    frame_valid[0, -2:] = False
    f["K"][0, -2:] = 0.0
    f["pose"][0, -1] = math.nan
    origin = torch.tensor([s.grid.origin for s in scenes])
    H = max(s.grid.shape[0] for s in scenes)
    W = max(s.grid.shape[1] for s in scenes)
    state = empty(S, (H, W), origin, scenes[0].grid.cell_size)
    points, valid = backproject(f["depth"], f["K"], f["pose"], stride=stride)
    valid &= frame_valid[:, :, None, None]
    want = update(state, points, valid, f["floor"][..., ::stride, ::stride],
                  eye=f["pose"][:, :, None, None, :3, 3])
    got = update_from_depth(state, f["depth"], f["K"], f["pose"], frame_valid=frame_valid,
                            floor_mask=f["floor"], stride=stride)
    # the same points, cells and heights: only a nudged cell may differ, for a point within a
    # rounding of a cell edge after the nudge (the oracle's faces lie on cell edges)
    assert torch.equal(want.floor, got.floor) and torch.equal(want.explored, got.explored)
    assert (want.obstacle - got.obstacle).abs().sum() <= 1e-4 * want.obstacle.sum()
    # a camera off the map: the slow path, the same map as update exactly
    # the map's corner just past every camera in x: the cameras off it, points ahead on it
    cam_x = torch.where(frame_valid, f["pose"][:, :, 0, 3], -math.inf)
    corner = torch.stack([cam_x.amax(1) + 0.5, origin[:, 1]], -1)
    shifted = empty(S, (H, W), corner, scenes[0].grid.cell_size)
    points, valid = backproject(f["depth"], f["K"], f["pose"], stride=stride, planar=True)
    valid &= frame_valid[:, :, None, None]
    want = update(shifted, points, valid, f["floor"][..., ::stride, ::stride],
                  eye=torch.where(frame_valid[:, :, None], f["pose"][..., :3, 3],
                                  torch.zeros(3))[:, :, None, None])
    got = update_from_depth(shifted, f["depth"], f["K"], f["pose"], frame_valid=frame_valid,
                            floor_mask=f["floor"], stride=stride)
    assert want.explored.sum() > 500
    for field in ("obstacle", "floor", "explored"):
        assert torch.equal(getattr(want, field), getattr(got, field)), field


def test_occupancy_point_classes():
    """What each point counts as, by height and mask (see perception.occupancy)."""
    z = torch.tensor([0.0, 0.04, 0.07, 0.07, 0.5, 0.5, 1.5, -0.3])
    mask = torch.tensor([False, False, False, True, False, True, False, False])
    cols = torch.arange(8, dtype=torch.float32)
    points = torch.stack([0.05 * cols + 0.025, torch.full_like(z, 0.025), z], -1)[None]
    state = update(empty(1, (1, 8), torch.zeros(1, 2), 0.05), points,
                   torch.ones(1, 8, dtype=torch.bool), mask[None])
    assert state.floor[0, 0].tolist() == [1, 1, 0, 1, 0, 0, 0, 0]
    assert state.obstacle[0, 0].tolist() == [0, 0, 0, 0, 1, 0, 0, 0]
    assert state.explored[0, 0].tolist() == [True] * 6 + [False, False]


def test_inflation_follows_the_navigable_rule():
    """Blocked iff the cell's centre is within the radius of an obstacle cell's edge, as
    Scene.navigable erodes free space: centre distance < radius / cell + 1/2."""
    gen = torch.Generator().manual_seed(1)
    obstacle = torch.rand(2, 40, 50, generator=gen) < 0.01
    for radius, cell in ((0.18, 0.05), (0.1, 0.05), (0.3, 0.1)):
        got = inflate(obstacle, radius, cell).numpy()
        for b in range(2):
            dist = ndimage.distance_transform_edt(~obstacle[b].numpy())
            assert np.array_equal(got[b], dist < radius / cell + 0.5 - 1e-6), (radius, cell)


# ------------------------------------------------------------------------------ free space


def level_cameras(positions, yaw: float = 0.0, f: float = 80.0, size=(120, 160)):
    """(K f32[1, T, 3, 3], cam_to_world f32[1, T, 4, 4]) of level cameras at ``positions``
    [(x, y, z)] facing ``yaw`` (camera x right, y down, z forward)."""
    h, w = size
    T = len(positions)
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]).expand(1, T, 3, 3).clone()
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[s, 0, c], [-c, 0, s], [0, -1.0, 0]])  # columns: right, down, forward
    pose = torch.eye(4).repeat(1, T, 1, 1)
    pose[0, :, :3, :3] = R
    pose[0, :, :3, 3] = torch.tensor(positions, dtype=torch.float32)
    return K, pose


def doorway_depth(K, pose, door: float = 0.45, wall: float = 3.0, far: float = 4.5):
    """f32[1, T, h, w]: z-depth of a room with a floor (z = 0), a ceiling (2.5 m), a wall at
    x = ``wall`` with a door |y| < ``door`` and another wall at x = ``far`` beyond it."""
    T = K.shape[1]
    h, w = int(K[0, 0, 1, 2] * 2), int(K[0, 0, 0, 2] * 2)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                          torch.arange(w, dtype=torch.float32), indexing="ij")
    cam = torch.stack([(u - K[0, 0, 0, 2]) / K[0, 0, 0, 0], (v - K[0, 0, 1, 2]) / K[0, 0, 1, 1],
                       torch.ones_like(u)], -1)  # [h, w, 3], camera z = 1
    out = torch.empty(1, T, h, w)
    for t in range(T):
        d = cam @ pose[0, t, :3, :3].T
        p = pose[0, t, :3, 3]
        inf = torch.full_like(u, math.inf)
        floor = torch.where(d[..., 2] < 0, -p[2] / d[..., 2], inf)
        ceiling = torch.where(d[..., 2] > 0, (2.5 - p[2]) / d[..., 2], inf)
        to_wall = torch.where(d[..., 0] > 0, (wall - p[0]) / d[..., 0], inf)
        in_door = (p[1] + to_wall * d[..., 1]).abs() < door
        to_wall = torch.where(in_door, (far - p[0]) / d[..., 0], to_wall)
        out[0, t] = torch.minimum(torch.minimum(floor, ceiling), to_wall)
    return out


def test_free_space_opens_a_doorway_and_keeps_the_wall():
    """Stray obstacle points in a doorway (as flying pixels at its jambs leave) make an obstacle
    of its cell; the rays seen through the door clear it, and the wall beside it stays."""
    K, pose = level_cameras([(1.0, y, 0.88) for y in (-0.6, -0.3, 0.0, 0.3, 0.6)])
    depth = doorway_depth(K, pose)
    state = update_from_depth(empty(1, (60, 120), torch.tensor([[0.0, -1.5]]), 0.05), depth, K,
                              pose, stride=2, max_depth=5.0)
    stray = torch.tensor([[3.52, 0.02, 0.5]]).repeat(1, 15, 1)
    state = update(state, stray, torch.ones(1, 15, dtype=torch.bool))
    clear = free_space.clear_counts(state.shape, state.origin, 0.05, depth, K, pose,
                                    frame_valid=None, band=OBSTACLE_BAND, stride=2,
                                    max_depth=5.0)
    cleared = dataclasses.replace(state, clear=clear)
    door_cell, wall_cell = (30, 70), (46, 60)  # (i, j): (3.52, 0.02) and (3.02, 0.82)
    assert occupied_cells(state)[0][door_cell] and occupied_cells(state)[0][wall_cell]
    assert not occupied_cells(cleared)[0][door_cell]
    assert occupied_cells(cleared)[0][wall_cell]
    # no ray clears the wall beside the door (0.55 m from its centre on) or the cells within
    # the margin before it, nor a cell past the far wall
    assert clear[0, :19, 58:61].sum() == 0 and clear[0, 41:, 58:61].sum() == 0
    assert clear[0, :, 90:].sum() == 0


def test_free_space_skips_what_the_image_cannot_see_below():
    """A level camera sees the band's bottom (0.10 m) only from about 1.08 m on (its last kept
    row falls 0.725 per metre): no cell nearer is cleared, a low object hidden under the image
    keeps its points, while cells ahead from there on are."""
    K, pose = level_cameras([(1.0, 0.0, 0.88)])
    depth = doorway_depth(K, pose)
    clear = free_space.clear_counts((60, 120), torch.tensor([[0.0, -1.5]]), 0.05, depth, K, pose,
                                    frame_valid=None, band=OBSTACLE_BAND, stride=2,
                                    max_depth=5.0)[0]
    ii, jj = torch.nonzero(clear > 0, as_tuple=True)
    distance = torch.hypot((jj + 0.5) * 0.05 - 1.0, (ii + 0.5) * 0.05 - 1.5)
    assert distance.min() >= (0.88 - 0.10) / 0.725 - 0.05
    assert clear[30, 44:58].min() > 0  # x from 2.2 m to 2.9 m straight ahead


def test_free_space_clears_no_obstacle_on_rendered_houses(rendered):
    """On rendered houses, with true depth and with noise growing with range (sigma 0.01 +
    0.01 z^2 m, the simulated model's): no cleared cell is a scene obstacle, and the rays clear
    thousands of cells."""
    scenes, f = rendered
    S = len(scenes)
    origin = torch.tensor([s.grid.origin for s in scenes])
    H = max(s.grid.shape[0] for s in scenes)
    W = max(s.grid.shape[1] for s in scenes)
    gen = torch.Generator().manual_seed(0)
    noisy = f["depth"] + (0.01 + 0.01 * f["depth"] ** 2) * torch.randn(
        f["depth"].shape, generator=gen)
    for depth in (f["depth"], noisy):
        clear = free_space.clear_counts((H, W), origin, scenes[0].grid.cell_size, depth, f["K"],
                                        f["pose"], frame_valid=torch.ones(S, depth.shape[1],
                                                                          dtype=torch.bool),
                                        band=OBSTACLE_BAND, stride=2, max_depth=5.0)
        for b, scene in enumerate(scenes):
            cleared = clear[b].numpy() > 0
            assert cleared.sum() > 3000, scene.name
            assert (cleared & padded(scene.obstacle, (H, W))).sum() == 0, scene.name


# ------------------------------------------------------------------------------ Umeyama


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_umeyama_recovers_similarities(dtype, tol):
    gen = torch.Generator().manual_seed(2)
    B, N = 64, 20
    R = random_rotations(gen, B, dtype)
    s = torch.exp(torch.randn(B, generator=gen, dtype=dtype))
    t = 3 * torch.randn(B, 3, generator=gen, dtype=dtype)
    src = torch.randn(B, N, 3, generator=gen, dtype=dtype)
    s2, R2, t2 = umeyama(src, apply(s, R, t, src))
    assert s2.dtype == dtype
    assert ((s2 - s).abs() / s).max() < tol
    assert rotation_error(R2, R).max() < 10 * tol
    assert ((t2 - t).norm(dim=-1) / s).max() < 10 * tol


def test_umeyama_error_grows_linearly_with_noise():
    gen = torch.Generator().manual_seed(3)
    B, N = 256, 30
    R = random_rotations(gen, B)
    s = torch.exp(torch.randn(B, generator=gen, dtype=torch.float64))
    t = 3 * torch.randn(B, 3, generator=gen, dtype=torch.float64)
    src = torch.randn(B, N, 3, generator=gen, dtype=torch.float64)
    dst = apply(s, R, t, src)
    noise = torch.randn(B, N, 3, generator=gen, dtype=torch.float64) * s[:, None, None]
    sigmas = [1e-3, 1e-2, 1e-1]
    errors = []
    for sigma in sigmas:
        s2, R2, t2 = umeyama(src, dst + sigma * noise)
        errors.append(torch.stack([((s2 - s).abs() / s).mean(), rotation_error(R2, R).mean(),
                                   ((t2 - t).norm(dim=-1) / s).mean()]))
    errors = torch.stack(errors)  # [noise level, (scale, rotation, translation)]
    ratio = errors[1:] / errors[:-1]
    assert ((ratio > 5) & (ratio < 20)).all(), errors  # 10x noise, ~10x error
    # about sigma sqrt(3 / N) = 0.32 sigma for the translation
    assert (errors / torch.tensor(sigmas, dtype=torch.float64)[:, None] < 0.5).all(), errors


def test_umeyama_reflection_and_planar_points():
    gen = torch.Generator().manual_seed(4)
    B, N = 8, 10
    src = torch.randn(B, N, 3, generator=gen, dtype=torch.float64)
    mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    _, R, _ = umeyama(src, mirrored)
    assert torch.allclose(torch.linalg.det(R), torch.ones(B, dtype=torch.float64))
    # planar points: the SVD leaves the normal's sign free; the fix must pick the rotation
    flat = src * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    R_true = random_rotations(gen, B)
    s2, R2, _ = umeyama(flat, apply(torch.ones(B, dtype=torch.float64), R_true,
                                    torch.zeros(B, 3, dtype=torch.float64), flat))
    assert rotation_error(R2, R_true).max() < 1e-9 and torch.allclose(s2, torch.ones_like(s2))


def test_umeyama_mask_and_batch():
    gen = torch.Generator().manual_seed(5)
    B, N = 4, 12
    R = random_rotations(gen, B)
    s, t = torch.rand(B, dtype=torch.float64) + 0.5, torch.randn(B, 3, dtype=torch.float64)
    src = torch.randn(B, N, 3, generator=gen, dtype=torch.float64)
    dst = apply(s, R, t, src) + 0.01 * torch.randn(B, N, 3, generator=gen, dtype=torch.float64)
    mask = torch.rand(B, N, generator=gen) < 0.7
    mask[:, :4] = True
    garbage = torch.where(mask[..., None], dst, torch.full_like(dst, 1e6))
    together = umeyama(src, garbage, mask)
    for b in range(B):
        alone = umeyama(src[b, mask[b]][None], dst[b, mask[b]][None])
        for x, y in zip(together, alone):
            assert torch.allclose(x[b], y[0], atol=1e-12)


def test_mean_rotation():
    gen = torch.Generator().manual_seed(6)
    R = random_rotations(gen, 3)
    same = R[:, None].expand(3, 5, 3, 3)
    assert rotation_error(mean_rotation(same), R).max() < 1e-12
    # +-10 degrees about z average back to the centre rotation (the third is masked out)
    a = math.radians(10)
    spread = torch.stack([R[0] @ rotation_z(x) for x in (a, -a, 1.0)])[None]
    got = mean_rotation(spread, torch.tensor([[True, True, False]]))
    assert rotation_error(got, R[:1]).max() < 1e-12


# ------------------------------------------------------------------------------ stage alignment


def model_frame(f, s, R, t, sel):
    """The rendered frames ``sel`` (a slice of T) as a geometry model would see them: world
    x_w = s R x_m + t, so depth_m = depth / s and cam_to_model = [R^T R_c, R^T (c - t) / s]."""
    pose = f["pose"][:, sel].double()
    cam_to_model = pose.clone()
    cam_to_model[..., :3, :3] = torch.einsum("bji,btjk->btik", R, pose[..., :3, :3])
    cam_to_model[..., :3, 3] = torch.einsum("bji,btj->bti", R, pose[..., :3, 3] - t[:, None]) \
        / s[:, None, None]
    return GeometryPrediction((f["depth"][:, sel].double() / s[:, None, None, None]).float(),
                              f["K"][:, sel], cam_to_model.float())


def stage_frames(f, sel, valid=None) -> StageFrames:
    pose = f["pose"][:, sel]
    B, T = pose.shape[:2]
    return StageFrames(rgb=torch.zeros(B, T, 1, 1, 3, dtype=torch.uint8), cam_to_world=pose,
                       valid=torch.ones(B, T, dtype=torch.bool) if valid is None else valid,
                       camera_height=torch.full((B,), 0.88))


def random_similarity(B: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    return (torch.exp(torch.randn(B, generator=gen, dtype=torch.float64)), random_rotations(gen, B),
            torch.randn(B, 3, generator=gen, dtype=torch.float64))


def check_alignment(al, s, R, t, tol):
    assert ((al.scale.double() - s).abs() / s).max() < tol, (al.scale, s)
    assert rotation_error(al.R.double(), R).max() < 10 * tol
    assert (al.t.double() - t).norm(dim=-1).max() < 10 * tol


@pytest.mark.parametrize("with_mask", [True, False])
def test_camera_height_fallback_on_a_scan(rendered, with_mask):
    """A rotation-only 360 degree scan: no baseline, so the scale comes from the camera height
    above the predicted floor (the floor mask's points, or without one the lowest points)."""
    scenes, f = rendered
    scan = slice(0, SCAN)
    s, R, t = random_similarity(len(scenes), 7)
    pred = model_frame(f, s, R, t, scan)
    frames = stage_frames(f, scan)
    al = align_stage(pred, frames, floor_mask=f["floor"][:, scan] if with_mask else None)
    assert al.method == ("camera_height",) * len(scenes)
    assert (al.baseline < 1e-5).all()
    check_alignment(al, s, R, t, 1e-3)
    depth_m, cam_to_world = to_world(pred, al)
    valid = f["depth"][:, scan] > 0
    assert (depth_m - f["depth"][:, scan])[valid].abs().max() < 1e-2
    assert (cam_to_world - f["pose"][:, scan]).abs().max() < 1e-3


def test_align_stage_chooses_by_baseline(rendered):
    """Episode 0 walks straight ahead (collinear centres, optical axes along the line: Umeyama
    needs the camera axis points), episode 1 only turns; missing frames hold garbage."""
    scenes, f = rendered
    f = {k: v[:1].expand(2, *v.shape[1:]) for k, v in f.items()}  # one house, two episodes
    sel = torch.tensor([list(range(SCAN, SCAN + WALK)) + [0, 1], list(range(WALK + 2))])
    f = {k: torch.stack([v[b, sel[b]] for b in range(2)]) for k, v in f.items()}
    valid = torch.ones(2, sel.shape[1], dtype=torch.bool)
    valid[0, WALK:] = False
    f["depth"][0, WALK:] = math.nan
    f["K"][0, WALK:] = 0.0
    s, R, t = random_similarity(2, 8)
    pred = model_frame(f, s, R, t, slice(None))
    pred.cam_to_model[0, WALK:] = math.nan
    al = align_stage(pred, stage_frames(f, slice(None), valid), floor_mask=f["floor"])
    assert al.method == ("umeyama", "camera_height")
    assert abs(al.baseline[0] - STEP * (WALK - 1)) < 1e-4 and al.baseline[1] < 1e-5
    check_alignment(al, s, R, t, 1e-3)
    # a shorter threshold than the walk's baseline would not matter; a longer one switches it
    assert align_stage(pred, stage_frames(f, slice(None), valid), floor_mask=f["floor"],
                       min_baseline=2.0).method == ("camera_height", "camera_height")


def test_align_stage_umeyama_with_noisy_cameras():
    """Synthetic walk, noisy predicted centres: the recovered scale degrades gracefully."""
    gen = torch.Generator().manual_seed(9)
    B, T = 16, 10
    yaw = torch.rand(B, T, generator=gen) * 2 * math.pi
    pose = torch.eye(4).repeat(B, T, 1, 1)
    c, si = torch.cos(yaw), torch.sin(yaw)
    pose[..., :3, 0] = torch.stack([si, -c, torch.zeros_like(c)], -1)
    pose[..., :3, 1] = torch.tensor([0.0, 0.0, -1.0])
    pose[..., :3, 2] = torch.stack([c, si, torch.zeros_like(c)], -1)
    pose[..., :2, 3] = torch.cumsum(0.25 * torch.randn(B, T, 2, generator=gen), 1)
    pose[..., 2, 3] = 0.88
    f = dict(pose=pose, depth=torch.ones(B, T, 4, 4), K=torch.eye(3).expand(B, T, 3, 3))
    s, R, t = random_similarity(B, 10)
    pred = model_frame(f, s, R, t, slice(None))
    frames = stage_frames(f, slice(None))
    errors = []
    for sigma in (0.0, 0.01, 0.05):
        noisy = GeometryPrediction(pred.depth, pred.K, pred.cam_to_model.clone())
        noise = sigma * torch.randn(B, T, 3, generator=gen)  # metres
        noisy.cam_to_model[..., :3, 3] += noise / s[:, None, None]
        al = align_stage(noisy, frames)
        assert al.method == ("umeyama",) * B
        errors.append(((al.scale.double() - s).abs() / s).mean().item())
    assert errors[0] < 1e-4 and errors[0] < errors[1] < errors[2] < 0.1, errors


# ------------------------------------------------------------------------------ stage buffer


def test_stage_buffer_limit_and_take():
    B, h, w = 3, 2, 2
    buf = StageBuffer(torch.tensor([0.88, 0.88, 1.2]))
    active = torch.tensor([True, True, False])
    for k in range(MAX_STAGE_FRAMES):
        buf.add(torch.full((B, h, w, 3), k, dtype=torch.uint8), torch.eye(4).repeat(B, 1, 1),
                active if k < MAX_STAGE_FRAMES - 1 else torch.tensor([True, False, False]),
                depth=torch.full((B, h, w), float(k)))
    assert buf.full.tolist() == [True, False, False]
    with pytest.raises(ValueError, match="at most 30"):
        buf.add(torch.zeros(B, h, w, 3, dtype=torch.uint8), torch.eye(4).repeat(B, 1, 1))
    frames, obs = buf.take()
    assert frames.rgb.shape == (B, MAX_STAGE_FRAMES, h, w, 3)
    assert frames.valid.sum(1).tolist() == [30, 29, 0]
    assert obs["depth"][1, :29, 0, 0].tolist() == list(map(float, range(29)))
    assert frames.camera_height.tolist() == pytest.approx([0.88, 0.88, 1.2])
    assert buf.count.tolist() == [0, 0, 0]
    buf.add(torch.zeros(B, h, w, 3, dtype=torch.uint8), torch.eye(4).repeat(B, 1, 1))
    buf.reset(torch.tensor([False, True, False]))
    frames, obs = buf.take()
    assert frames.valid.tolist() == [[True], [False], [True]] and obs == {}
    with pytest.raises(ValueError, match="at most 30|1..30"):
        StageBuffer(0.88, batch_size=2, capacity=MAX_STAGE_FRAMES + 1)


def test_stage_buffer_takes_some_episodes_and_keeps_the_others():
    B, h, w = 3, 2, 2
    buf = StageBuffer(torch.tensor([0.88, 1.0, 1.2]))
    for k in range(4):
        buf.add(torch.full((B, h, w, 3), k, dtype=torch.uint8), torch.eye(4).repeat(B, 1, 1),
                torch.tensor([True, k < 2, True]), depth=torch.full((B, h, w), float(k)))
    frames, obs = buf.take(torch.tensor([False, True, True]))
    assert frames.valid.tolist() == [[True, True, False, False], [True] * 4]
    assert frames.camera_height.tolist() == pytest.approx([1.0, 1.2])
    assert obs["depth"][1, :, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert buf.count.tolist() == [4, 0, 0]
    frames, obs = buf.take(torch.tensor([True, False, False]))
    assert frames.valid.shape == (1, 4) and obs["depth"][0, 3, 0, 0].item() == 3.0
    with pytest.raises(ValueError, match="no episode"):
        buf.take(torch.zeros(3, dtype=torch.bool))


def test_stage_buffer_latest_frames_of_one_episode():
    B, h, w = 2, 2, 2
    buf = StageBuffer(0.88, batch_size=B)
    for k in range(5):
        buf.add(torch.full((B, h, w, 3), k, dtype=torch.uint8), torch.eye(4).repeat(B, 1, 1),
                torch.tensor([True, k < 2]), depth=torch.full((B, h, w), float(k)))
    assert buf.latest(0, "depth", 3)[:, 0, 0].tolist() == [2.0, 3.0, 4.0]
    assert buf.latest(1, "rgb", 3)[:, 0, 0, 0].tolist() == [0, 1]  # it holds only two
    assert buf.count.tolist() == [5, 2]  # nothing is dropped
    with pytest.raises(KeyError, match="'category'"):
        buf.latest(0, "category", 3)
