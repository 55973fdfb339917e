"""The agent's planner: steps on windows around the agents equal steps on the whole maps."""
import math

import jax
import numpy as np
import pytest

import mvpnav_jax as mj
from eval.agent.planning import STEP_WINDOW, Planner, clear_footprint, step_windows

P = mj.PlannerParams()


def camera_at(pose, pitch=math.radians(30), height=0.88, h=120, w=160, hfov=math.radians(79)):
    """K, R (world to camera) and t of a camera at ``pose`` (x, y, yaw), pitched down."""
    f = (w / 2) / math.tan(hfov / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]], np.float32)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    yaw = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # agent axes in the world
    base = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)  # agent to camera axes
    cp, sp = math.cos(pitch), math.sin(pitch)
    R = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]]) @ base @ yaw.T
    t = -R @ np.array([pose[0], pose[1], height])
    return K, R.astype(np.float32), t.astype(np.float32)


def poses_on(m, rng, n):
    """``n`` poses in the map frame (corner at the origin): the map's own, two by the map's
    corners (the windows leave the map) and free cells at random."""
    H, W = m.grid.shape
    c = m.grid.cell_size
    local = m.pose.copy()
    local[:2] -= np.asarray(m.grid.origin, np.float32)
    cells = np.argwhere(~m.obstacle & ~m.unknown)
    picks = cells[rng.choice(len(cells), n - 3, replace=False)]
    xy = [local[:2], (1.5 * c, 1.5 * c), ((W - 1.5) * c, (H - 1.5) * c),
          *((picks[:, ::-1] + rng.uniform(0.05, 0.95, (n - 3, 2))) * c)]
    return np.array([[x, y, rng.uniform(-math.pi, math.pi)] for x, y in xy], np.float32)


def _rows(params, n):
    """``params`` for n episodes: every leaf f32[n]."""
    return jax.tree_util.tree_map(lambda v: np.full(n, v, np.float32), params)


@pytest.mark.parametrize("floor_check", [False, True])
def test_windowed_steps_equal_whole_map_steps(house_maps, floor_check):
    rng = np.random.default_rng(3)
    for m in house_maps[:2]:
        grid = mj.GridSpec(m.grid.shape, m.grid.cell_size, (0.0, 0.0))
        B = 6
        poses = poses_on(m, rng, B)
        start = poses[0]
        stage = jax.jit(mj.plan_stage, static_argnums=(5, 6))(
            m.obstacle, m.unknown, mj.Entities.empty(2), start, 0.0, P, grid)
        obstacle = np.broadcast_to(m.obstacle, (B, *grid.shape)).copy()
        field = np.broadcast_to(np.asarray(stage.field), (B, *grid.shape)).copy()
        goal = np.broadcast_to(np.asarray(stage.goal), (B, 2)).copy()
        cameras = [camera_at(p) for p in poses]
        floors = rng.random((B, 120, 160)) < 0.5
        camera = mj.CameraView(*(np.stack([c[k] for c in cameras]) for k in range(3)), floors)
        planner = Planner(grid.cell_size, B, float(P.window_radius), floor_check=floor_check)
        plan = planner.step(obstacle, field, goal, poses, _rows(P, B),
                            camera if floor_check else None)

        whole = jax.jit(lambda o, f, g, p, cam: mj.plan_step(o, f, g, p, P, grid, cam,
                                                             window_cells=STEP_WINDOW))
        for b in range(B):
            cam = jax.tree_util.tree_map(lambda x: x[b], camera) if floor_check else None
            ref = whole(obstacle[b], field[b], goal[b], poses[b], cam)
            assert int(plan.action[b]) == int(ref.action), (m.name, b)
            np.testing.assert_allclose(plan.short_term_goal[b], ref.short_term_goal, atol=1e-4)
            np.testing.assert_allclose(plan.projected_target[b], ref.projected_target, atol=1e-4)
            assert bool(plan.floor_ok[b]) == bool(ref.floor_ok)


def test_step_windows_fill_off_the_map():
    obstacle = np.zeros((1, 10, 12), bool)
    obstacle[0, 0, 0] = True
    field = np.arange(120, dtype=np.float32).reshape(1, 10, 12)
    pose = np.array([[0.25, 0.15, 0.0]], np.float32)  # cell (row 1, col 2), 0.1 m cells
    o, f, offset = step_windows(obstacle, field, pose, 0.1, half=3)
    assert o.shape == f.shape == (1, 7, 7)
    np.testing.assert_allclose(offset, [[-0.1, -0.2]], atol=1e-6)
    # window cell (r, c) is map cell (r - 2, c + -1): rows -2, -1 and column -1 are off the map
    assert o[0, :2].all() and o[0, :, 0].all() and np.isinf(f[0, :2]).all()
    assert o[0, 2, 1] and not o[0, 2, 2]  # the map's obstacle at (0, 0)
    np.testing.assert_array_equal(f[0, 2:, 1:], field[0, :5, :6])


def test_the_agents_footprint_is_free_in_its_plans():
    # an agent 0.1 m from a wall stands inside the wall's 0.18 m inflation: without its
    # footprint cleared no field reaches it and its projected target is its own cell
    c = 0.05
    obstacle = np.zeros((1, 60, 80), bool)
    obstacle[0, :, 40:] = True  # the inflated wall: free is x < 2.0 m
    pose = np.array([[2.05, 1.5, 0.0]], np.float32)  # inside the inflation, facing the wall
    cleared = clear_footprint(obstacle, pose, 0.18, c)
    assert not cleared[0, 30, 41] and cleared[0, 30, 45] and not cleared[0, 20:40, :40].any()
    np.testing.assert_array_equal(cleared[0, :20], obstacle[0, :20])
    goal = np.array([[0.5, 1.5]], np.float32)
    for footprint, reaches in ((0.18, True), (0.0, False)):
        planner = Planner(c, 1, float(P.window_radius), floor_check=False, footprint=footprint)
        entities = jax.tree_util.tree_map(lambda x: x[None], mj.Entities.empty(2))
        _, _, field = planner.stage(obstacle, np.zeros_like(obstacle), entities, pose,
                                    np.zeros(1, np.float32), np.ones(1, np.float32), goal,
                                    np.ones(1, bool), _rows(P, 1))
        assert bool(np.isfinite(field[0][30, 41])) == reaches
        plan = planner.step(obstacle, np.stack(field), goal, pose, _rows(P, 1), None)
        moved = np.hypot(*(np.asarray(plan.projected_target[0]) - pose[0, :2])) > 0.5
        assert moved == reaches
