"""The low-level loop and the whole planning step: hand cases, reference parity, batching."""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvpnav_jax as mj
from eval.bench import reference_planner as ref
from eval.bench.planner_maps import random_entities

P = mj.PlannerParams()


def test_descent_path_reaches_the_source_and_then_stays():
    trav = np.ones((30, 30), bool)
    trav[10, 0:25] = False
    src = np.zeros_like(trav)
    src[2, 3] = True
    field = mj.eikonal_distance(trav, src, 1.0)
    path = np.asarray(jax.jit(mj.descent_path, static_argnums=2)(field, jnp.array([20, 5]), 80))
    assert tuple(path[0]) == (20, 5) and tuple(path[-1]) == (2, 3)
    f = np.asarray(field)
    vals = f[path[:, 0], path[:, 1]]
    assert np.all(np.diff(vals) <= 0)  # never climbs
    assert np.all(trav[path[:, 0], path[:, 1]])  # never crosses the wall
    assert np.all(np.abs(np.diff(path, axis=0)).max(axis=1) <= 1)  # 8-connected
    # Unreachable start: the path stays put.
    stuck = np.asarray(mj.descent_path(jnp.full((5, 5), jnp.inf), jnp.array([2, 2]), 4))
    assert np.all(stuck == 2)


def test_window_exit():
    path = jnp.array([[10, 10], [11, 11], [12, 12], [13, 12], [14, 12], [14, 12]])
    np.testing.assert_array_equal(mj.window_exit(path, jnp.array([10, 10]), 3), [13, 12])
    np.testing.assert_array_equal(mj.window_exit(path, jnp.array([10, 10]), 9), [14, 12])


@pytest.mark.parametrize(
    "yaw,target,action",
    [
        (0.0, (1.0, 0.0), mj.MOVE_FORWARD),
        (0.0, (1.0, 0.2), mj.MOVE_FORWARD),  # 11 degrees: within half a 30 degree turn
        (0.0, (1.0, 0.5), mj.TURN_LEFT),
        (0.0, (1.0, -0.5), mj.TURN_RIGHT),
        (math.pi / 2, (0.0, 2.0), mj.MOVE_FORWARD),
        (math.pi, (1.0, -0.01), mj.TURN_LEFT),  # behind, just to the right of +x: shorter left
        (-3.0, (-1.0, 0.0), mj.MOVE_FORWARD),  # wraps across +-pi
    ],
)
def test_discrete_action(yaw, target, action):
    pose = jnp.array([0.0, 0.0, yaw])
    assert int(mj.discrete_action(pose, jnp.array(target), P)) == action


def camera_looking_along_x(height=0.88, pitch=0.0, h=120, w=160, hfov=math.radians(79)):
    f = (w / 2) / math.tan(hfov / 2)
    K = jnp.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    # World x forward, y left, z up -> camera x right, y down, z forward; pitch down by `pitch`.
    base = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    cp, sp = math.cos(pitch), math.sin(pitch)
    tilt = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    R = tilt @ base
    t = -R @ np.array([0.0, 0.0, height])
    return K, jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), (h, w)


def test_floor_check_projects_with_K_R_t():
    K, R, t, (h, w) = camera_looking_along_x(pitch=math.radians(30))
    floor = np.zeros((h, w), bool)
    floor[h // 2 :, :] = True
    cam = mj.CameraView(K, R, t, jnp.asarray(floor))
    # A floor point straight ahead at the distance where the optical axis meets the floor.
    d = 0.88 / math.tan(math.radians(30))
    check = mj.floor_check(jnp.array([d, 0.0]), cam)
    np.testing.assert_allclose(check.pixel, [w / 2, h / 2], atol=1e-3)
    assert bool(check.visible) and bool(check.on_floor)
    # Far away: projects above the middle row, where this mask says "not floor".
    far = mj.floor_check(jnp.array([40.0, 0.0]), cam)
    assert bool(far.visible) and not bool(far.on_floor)
    # Behind the camera: not visible.
    assert not bool(mj.floor_check(jnp.array([-2.0, 0.0]), cam).visible)
    # At the feet, below the image's bottom row: not visible either, so nothing to veto.
    near = mj.floor_check(jnp.array([0.3, 0.0]), cam)
    assert float(near.pixel[1]) > h and not bool(near.visible) and not bool(near.on_floor)


def test_floor_check_vetoes_forward_moves():
    grid = mj.GridSpec((60, 60), 0.05, (-1.5, -1.5))
    obstacle = jnp.zeros(grid.shape, bool)
    src = jnp.zeros(grid.shape, bool).at[30, 55].set(True)
    field = mj.eikonal_distance(~obstacle, src, 0.05)
    goal = grid.cell_to_world(jnp.array([30, 55]))
    pose = jnp.array([0.0, 0.0, 0.0])
    K, R, t, (h, w) = camera_looking_along_x(pitch=math.radians(30))
    step = jax.jit(functools.partial(mj.plan_step, grid=grid, window_cells=20, path_steps=60))
    free = step(obstacle, field, goal, pose, P, camera=mj.CameraView(K, R, t, jnp.ones((h, w), bool)))
    assert int(free.action) == mj.MOVE_FORWARD and bool(free.floor_ok)
    blocked = step(obstacle, field, goal, pose, P, camera=mj.CameraView(K, R, t, jnp.zeros((h, w), bool)))
    assert int(blocked.action) in (mj.TURN_LEFT, mj.TURN_RIGHT) and not bool(blocked.floor_ok)


def entities_for(m, rng):
    return random_entities(m, rng, 4, capacity=8, extent=(0.3, 1.5), score=(0.2, 1.0))


def test_planning_step_matches_reference_on_houses(house_maps, synthetic_maps):
    rng = np.random.default_rng(11)
    agree = total = 0
    for m in house_maps + synthetic_maps:
        ents = entities_for(m, rng)
        heading = float(m.pose[2])
        stage = jax.jit(functools.partial(mj.plan_stage, grid=m.grid))(m.obstacle, m.unknown, ents, m.pose, heading, P)
        rstage, rstep = ref.planning_step(m.obstacle, m.unknown, ents, m.pose, heading, P, m.grid)
        np.testing.assert_allclose(stage.goal, rstage.goal, atol=1e-5, err_msg=m.name)
        fin = np.isfinite(rstage.field)
        np.testing.assert_array_equal(np.isfinite(np.asarray(stage.field)), fin)
        np.testing.assert_allclose(np.asarray(stage.field)[fin], rstage.field[fin], rtol=2e-4, atol=2e-4)
        # Low level from several poses along the way, on the same field.
        step = jax.jit(functools.partial(mj.plan_step, grid=m.grid))
        path = np.asarray(mj.descent_path(stage.field, m.grid.world_to_cell(m.pose[:2]), 200))
        for k in range(0, 200, 25):
            pose = np.array([*np.asarray(m.grid.cell_to_world(path[k])), rng.uniform(-np.pi, np.pi)], np.float32)
            got = step(m.obstacle, stage.field, stage.goal, pose, P)
            want = ref.plan_step(m.obstacle, rstage.field, rstage.goal, pose, P, m.grid)
            np.testing.assert_allclose(got.projected_target, want.projected_target, atol=0.051)
            assert bool(got.at_goal) == want.at_goal
            agree += int(got.action) == want.action
            total += 1
            np.testing.assert_allclose(got.short_term_goal, want.short_term_goal, atol=0.11)
    assert agree / total >= 0.95, f"{agree}/{total} actions agree"


def test_projected_target_and_the_inner_solve_equal_the_full_computation(house_maps):
    """``projected_target`` equals ``window_exit`` of the whole descent path, and a step whose
    local solve runs on the window's centre (``solve_cells``) equals one on the whole window,
    bit for bit, from poses along paths in real houses."""
    rng = np.random.default_rng(3)
    checked = 0
    for m in house_maps:
        full = jax.jit(functools.partial(mj.plan_step, grid=m.grid, window_cells=40))
        inner = jax.jit(functools.partial(mj.plan_step, grid=m.grid, window_cells=40, solve_cells=30))
        stage = mj.plan_stage(m.obstacle, m.unknown, entities_for(m, rng), m.pose,
                              float(m.pose[2]), P, m.grid)
        start = m.grid.world_to_cell(m.pose[:2])
        path = np.asarray(mj.descent_path(stage.field, start, 200))
        for radius in (1, 7, 30):
            want = mj.window_exit(path, jnp.asarray(path[0]), radius)
            got = mj.projected_target(stage.field, start, radius, 200)
            np.testing.assert_array_equal(got, want)
        for k in range(0, 200, 40):
            pose = np.array([*np.asarray(m.grid.cell_to_world(path[k])), rng.uniform(-np.pi, np.pi)],
                            np.float32)
            a = full(m.obstacle, stage.field, stage.goal, pose, P)
            b = inner(m.obstacle, stage.field, stage.goal, pose, P)
            for name, x, y in zip(a._fields, a, b):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{m.name} {name}")
            checked += 1
    assert checked >= 5


def test_goal_outside_the_map_and_unreachable_goal_are_defined(synthetic_maps):
    m = synthetic_maps[0]
    step = jax.jit(functools.partial(mj.plan_step, grid=m.grid))
    # A field with no reachable cell (goal walled off) and a goal outside the map.
    field = jnp.full(m.grid.shape, jnp.inf)
    out = step(m.obstacle, field, jnp.array([-50.0, 99.0]), m.pose, P)
    for name, v in out._asdict().items():
        assert np.all(np.isfinite(np.asarray(v, float))), name
    assert int(out.action) in (mj.MOVE_FORWARD, mj.TURN_LEFT, mj.TURN_RIGHT)
    # A pose outside the map is clipped to the border cell.
    far = step(m.obstacle, field, jnp.array([1.0, 1.0]), jnp.array([-9.0, -9.0, 0.0]), P)
    assert np.all(np.isfinite(np.asarray(far.short_term_goal)))


def test_stop_within_stop_radius(synthetic_maps):
    m = synthetic_maps[0]
    stage = mj.plan_stage(m.obstacle, m.unknown, mj.Entities.empty(2), m.pose, 0.0, P, m.grid)
    pose = jnp.concatenate([stage.goal + 0.1, jnp.zeros(1)])
    assert int(mj.plan_step(m.obstacle, stage.field, stage.goal, pose, P, m.grid).action) == mj.STOP


def test_batched_planning_step_is_identical_across_strategies(synthetic_maps):
    m = synthetic_maps[1]
    rng = np.random.default_rng(5)
    B = 3
    ents = [entities_for(m, rng) for _ in range(B)]
    ents = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ents)
    obstacle = jnp.broadcast_to(m.obstacle, (B, *m.grid.shape))
    unknown = jnp.broadcast_to(m.unknown, (B, *m.grid.shape))
    poses = jnp.broadcast_to(m.pose, (B, 3))
    headings = jnp.array([0.0, 1.0, 2.0])

    def stage_and_step(obs, unk, e, pose, heading):
        s = mj.plan_stage(obs, unk, e, pose, heading, P, m.grid)
        return s.goal, mj.plan_step(obs, s.field, s.goal, pose, P, m.grid)

    results = {}
    for strategy in ("vmap", "map", "sharded_map"):
        f = jax.jit(mj.batched(stage_and_step, strategy))
        results[strategy] = jax.tree_util.tree_map(np.asarray, f(obstacle, unknown, ents, poses, headings))
    loop = [jax.jit(stage_and_step)(obstacle[b], unknown[b], jax.tree_util.tree_map(lambda x: x[b], ents),
                                    poses[b], headings[b]) for b in range(B)]
    for strategy, (goals, plans) in results.items():
        for b in range(B):
            np.testing.assert_allclose(goals[b], loop[b][0], atol=1e-6, err_msg=strategy)
            assert plans.action[b] == int(loop[b][1].action), strategy
            np.testing.assert_allclose(plans.short_term_goal[b], loop[b][1].short_term_goal, atol=1e-6)


def test_unknown_strategy_is_an_error():
    with pytest.raises(ValueError, match="warp"):
        mj.batched(lambda x: x, "warp")


def test_plan_stage_goal_override_replaces_argmax_only_where_asked(synthetic_maps):
    m = synthetic_maps[0]
    ents = mj.Entities.empty(2)
    free = np.argwhere(~m.obstacle)
    goal = np.asarray(m.grid.cell_to_world(free[len(free) // 2]))
    plain = mj.plan_stage(m.obstacle, m.unknown, ents, m.pose, 0.0, P, m.grid)
    off = mj.plan_stage(m.obstacle, m.unknown, ents, m.pose, 0.0, P, m.grid, None, goal, False)
    on = mj.plan_stage(m.obstacle, m.unknown, ents, m.pose, 0.0, P, m.grid, None, goal, True)
    np.testing.assert_array_equal(off.goal, plain.goal)
    np.testing.assert_allclose(on.goal, goal)
    assert bool(on.has_goal)
    cell = m.grid.world_to_cell(goal)
    assert float(on.field[cell[0], cell[1]]) == 0.0


def test_plan_stage_goal_keeps_min_goal_distance_from_the_agent(synthetic_maps):
    m = synthetic_maps[0]
    ents = mj.Entities.from_lists([m.pose[:2]], [[0.5, 0.5]], [1.0], capacity=2)  # at the agent
    near = mj.plan_stage(m.obstacle, m.unknown, ents, m.pose, 0.0, P.replace(min_goal_distance=0.0), m.grid)
    far = mj.plan_stage(m.obstacle, m.unknown, ents, m.pose, 0.0, P.replace(min_goal_distance=1.0), m.grid)
    assert float(jnp.linalg.norm(near.goal - m.pose[:2])) < 1.0
    assert float(jnp.linalg.norm(far.goal - m.pose[:2])) >= 1.0 - 1e-4
