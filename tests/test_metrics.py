"""eval.world.metrics: Habitat's ObjectNav metrics on hand-worked cases, batching, aggregation."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.world import episodes as E
from eval.world import metrics as M
from eval.world.scenes import Room, Scene, SceneObject
from mvpnav_jax import GridSpec

GRID = GridSpec((4, 5), 1.0, (10.0, 20.0))  # cell (i, j): x in [10 + j, 11 + j), y in [20 + i, ...)
FIELD = np.arange(20, dtype=np.float32).reshape(4, 5)


def test_distance_to_goal_reads_the_containing_cell():
    xy = np.array([[10.0, 20.0], [10.99, 20.99], [11.0, 20.5], [14.5, 23.9], [12.5, 22.5]])
    np.testing.assert_array_equal(M.distance_to_goal(FIELD, xy, GRID), [0, 0, 1, 19, 12])
    off = np.array([[9.99, 20.5], [15.0, 20.5], [12.0, 19.9], [12.0, 24.0]])
    assert np.all(np.isinf(M.distance_to_goal(FIELD, off, GRID)))
    assert M.distance_to_goal(FIELD, jnp.array([13.2, 21.7]), GRID).shape == ()


def test_success_threshold_and_stop():
    d = np.array([0.09, 0.11, 0.1, 0.09, 0.0, np.inf])
    stop = np.array([True, True, True, False, False, True])
    np.testing.assert_array_equal(M.success(d, stop), [1, 0, 0, 0, 0, 0])  # d < 0.1, strict
    np.testing.assert_array_equal(M.success(d, stop, success_distance=1.0), [1, 1, 1, 0, 0, 0])
    assert M.SUCCESS_DISTANCE == 0.1


def test_spl_hand_worked():
    s = np.array([1.0, 1.0, 0.0, 1.0])
    l = np.array([5.0, 5.0, 5.0, 2.0])
    p = np.array([10.0, 3.0, 5.0, 2.0])  # p < l (a cell-rounded start) clips to 1
    np.testing.assert_allclose(M.spl(s, l, p), [0.5, 1.0, 0.0, 1.0])


def test_soft_spl_hand_worked():
    d = np.array([1.0, 0.0, 5.0, 7.0, np.inf, 2.0])
    l = np.array([4.0, 4.0, 4.0, 4.0, 4.0, 4.0])
    p = np.array([8.0, 4.0, 2.0, 8.0, 8.0, 4.0])
    want = [0.75 * 0.5, 1.0, 0.0, 0.0, 0.0, 0.5]  # max(0, 1 - d/l) * l / max(l, p)
    np.testing.assert_allclose(M.soft_spl(d, l, p), want)
    # no STOP: success and SPL are 0, Soft-SPL is not
    m = M.metrics_from_distance(jnp.float32(1.0), False, jnp.float32(4.0), jnp.float32(8.0))
    assert (float(m.success), float(m.spl), float(m.soft_spl)) == (0.0, 0.0, 0.375)


def test_zero_start_distance_takes_the_limit():
    # l -> 0+ with d and p fixed: l / max(l, p) -> 1 iff p = 0; 1 - d / l -> 1 iff d = 0
    np.testing.assert_array_equal(M.spl(np.ones(2), np.zeros(2), np.array([0.0, 2.0])), [1, 0])
    np.testing.assert_array_equal(
        M.soft_spl(np.array([0.0, 0.5, 0.0]), np.zeros(3), np.array([0.0, 0.0, 2.0])), [1, 0, 0])
    assert np.all(np.isfinite(M.soft_spl(np.zeros(1), np.zeros(1), np.zeros(1))))


def test_path_length():
    traj = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0], [9.0, 9.0]])
    assert float(M.path_length(traj)) == pytest.approx(5.0 + 1.0 + math.hypot(6, 4))
    valid = np.array([True, True, True, False])
    assert float(M.path_length(traj, valid)) == pytest.approx(6.0)
    both = M.path_length(np.stack([traj, traj]), np.stack([valid, np.ones(4, bool)]))
    np.testing.assert_allclose(both, [6.0, 6.0 + math.hypot(6, 4)], rtol=1e-6)


def random_batch(seed, b=16):
    rng = np.random.default_rng(seed)
    fields = rng.uniform(0, 3, (3, 4, 5)).astype(np.float32)
    fields[:, 0, 0] = 0.0
    fields[1, 2, 2] = np.inf
    xy = np.stack([rng.uniform(9.5, 15.5, b), rng.uniform(19.5, 24.5, b)], -1).astype(np.float32)
    xy[:3] = [[10.5, 20.5], [12.5, 22.5], [10.2, 20.7]]
    index = rng.integers(0, 3, b).astype(np.int32)
    index[1] = 1
    stopped = rng.random(b) < 0.7
    start = rng.uniform(0.5, 4, b).astype(np.float32)
    path = rng.uniform(0, 8, b).astype(np.float32)
    return fields, index, xy, stopped, start, path


def test_vmap_and_batch_equal_a_loop():
    fields, index, xy, stopped, start, path = random_batch(0)
    one = functools.partial(M.episode_metrics, grid=GRID, success_distance=0.5)
    loop = [one(fields[index[k]], xy[k], stopped[k], start[k], path[k]) for k in range(len(xy))]
    loop = M.EpisodeMetrics(*(np.stack([np.asarray(getattr(m, f)) for m in loop])
                              for f in M.EpisodeMetrics._fields))
    vmapped = jax.jit(jax.vmap(one))(fields[index], xy, stopped, start, path)
    origins = np.tile(np.float32(GRID.origin), (3, 1))
    batch = M.batch_metrics(fields, origins, index, xy, stopped, start, path,
                            cell_size=GRID.cell_size, success_distance=0.5)
    for got in (vmapped, batch):
        for f in M.EpisodeMetrics._fields:
            np.testing.assert_array_equal(np.asarray(getattr(got, f)), getattr(loop, f), err_msg=f)
    assert np.isinf(batch.distance_to_goal[1]) and batch.soft_spl[1] == 0
    assert loop.success[0] == float(stopped[0])  # field 0 at its cell, so success iff STOP


def test_batch_over_scenes_with_their_own_origins():
    fields, index, xy, stopped, start, path = random_batch(1)
    moved = GridSpec(GRID.shape, GRID.cell_size, (-3.0, 5.0))  # field 2 belongs to another scene
    origins = np.float32([GRID.origin, GRID.origin, moved.origin])
    xy = np.where((index == 2)[:, None], xy - np.float32(GRID.origin) + np.float32(moved.origin),
                  xy)
    batch = M.batch_metrics(fields, origins, index, xy, stopped, start, path, cell_size=1.0)
    want = [M.distance_to_goal(fields[k], p, moved if k == 2 else GRID) for k, p in zip(index, xy)]
    np.testing.assert_array_equal(batch.distance_to_goal, np.stack(want))
    assert np.isfinite(batch.distance_to_goal[index == 2]).any()


def test_metrics_on_a_scene_goal_field():
    """A 6 x 1 m corridor with a chair across its end: the view points begin at x = 4.525."""
    rooms = [Room(0, "hall", [(0, 0), (6, 0), (6, 1), (0, 1)])]
    chair = SceneObject("chair", (5.75, 0.5, 0.45), (0.5, 1.0, 0.9))
    scene = Scene.build("corridor", rooms, [], [], [chair], grid=GridSpec((32, 128), 0.05,
                                                                           (-0.4, -0.4)))
    field = E.goal_distance_field(scene, "chair")
    (ep,) = E.sample_episodes(scene, 1, seed=0, easy_ratio=None)
    start = np.array(ep.start_position)
    ends = np.array([start, [4.53, 0.5], [4.42, 0.5], [4.47, 0.5]])
    d = np.asarray(M.distance_to_goal(field, ends, scene.grid))
    np.testing.assert_allclose(d, [ep.geodesic_distance, 0.0, 0.1, 0.05], atol=1e-5)
    l = np.full(4, ep.geodesic_distance, np.float32)
    p = np.full(4, ep.geodesic_distance + 1.0, np.float32)
    m = M.metrics_from_distance(d, np.ones(4, bool), l, p)
    np.testing.assert_array_equal(m.success, [0, 1, 0, 1])
    np.testing.assert_allclose(m.spl, [0, *(l[1:] / p[1:] * [1, 0, 1])], rtol=1e-6)
    np.testing.assert_allclose(m.soft_spl, np.maximum(0, 1 - d / l) * l / p, rtol=1e-6)


def test_aggregate():
    m = M.EpisodeMetrics(distance_to_goal=np.array([0.0, 2.0, 1.0, 3.0]),
                         success=np.array([1.0, 0.0, 1.0, 0.0]),
                         spl=np.array([0.5, 0.0, 1.0, 0.0]),
                         soft_spl=np.array([0.5, 0.2, 1.0, 0.1]))
    out = M.aggregate(m, ["chair", "bed", "chair", "chair"])
    assert out["episodes"] == 4 and out["success"] == 0.5 and out["spl"] == 0.375
    assert out["soft_spl"] == pytest.approx(0.45) and out["distance_to_goal"] == 1.5
    assert list(out["by_category"]) == ["chair", "bed"]
    chair = out["by_category"]["chair"]
    assert chair["episodes"] == 3 and chair["success"] == pytest.approx(2 / 3)
    assert chair["spl"] == 0.5 and chair["distance_to_goal"] == pytest.approx(4 / 3)
    assert out["by_category"]["bed"] == {"episodes": 1, "distance_to_goal": 2.0, "success": 0.0,
                                         "spl": 0.0, "soft_spl": 0.2}
    with pytest.raises(ValueError, match="B categories"):
        M.aggregate(m, ["chair"])
    empty = M.EpisodeMetrics(*(np.zeros(0),) * 4)
    with pytest.raises(ValueError, match="B > 0"):
        M.aggregate(empty, [])


def test_host_distance_to_goal_reads_the_same_cell_as_the_jax_one():
    from eval.world.metrics import distance_to_goal, distance_to_goal_host

    grid = GridSpec((7, 9), 0.5, (-1.0, 2.0))
    field = np.arange(63, dtype=np.float32).reshape(7, 9)
    rng = np.random.default_rng(0)
    for xy in rng.uniform([-2.0, 1.0], [4.0, 6.5], size=(40, 2)).astype(np.float32):
        assert distance_to_goal_host(field, xy, grid) == float(distance_to_goal(field, xy, grid))
