"""eval.world.sim.simulator: action geometry, collisions without sliding, episode end, batching."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.world.scenes import Door, Room, Scene, SceneObject, Wall
from eval.world.sim import SimConfig, is_navigable, reset, stack_scenes, step
from mvpnav_jax import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT


def _box_room(name="room", w=4.0, h=3.0, objects=()):
    rooms = [Room(0, "bedroom", [(0, 0), (w, 0), (w, h), (0, h)])]
    walls = [Wall((0, 0), (w, 0)), Wall((w, 0), (w, h)), Wall((w, h), (0, h)), Wall((0, h), (0, 0))]
    return Scene.build(name, rooms, walls, [], list(objects))


def _two_rooms():
    rooms = [Room(0, "bedroom", [(0, 0), (3, 0), (3, 3), (0, 3)]),
             Room(1, "kitchen", [(3, 0), (6, 0), (6, 3), (3, 3)])]
    walls = [Wall((0, 0), (6, 0)), Wall((6, 0), (6, 3)), Wall((6, 3), (0, 3)), Wall((0, 3), (0, 0)),
             Wall((3, 0), (3, 3))]
    return Scene.build("two", rooms, walls, [Door((3, 1.0), (3, 2.0), 2.0, (0, 1))], [])


@pytest.fixture(scope="module")
def arrays():
    return stack_scenes([_box_room(), _two_rooms()])


_step = jax.jit(step, static_argnames="config")


def _run(arrays, state, actions, config=SimConfig()):
    for a in actions:
        state = _step(arrays, state, a, config)
    return state


def test_forward_and_turn_geometry(arrays):
    s = reset(0, jnp.array([1.0, 1.5]), 0.0)
    s = _run(arrays, s, [MOVE_FORWARD, TURN_LEFT, TURN_LEFT, TURN_LEFT, MOVE_FORWARD])
    np.testing.assert_allclose(s.position, [1.25, 1.75], atol=1e-6)
    np.testing.assert_allclose(s.yaw, math.pi / 2, atol=1e-6)
    assert int(s.num_steps) == 5 and float(s.path_length) == pytest.approx(0.5)
    s = _run(arrays, s, [TURN_RIGHT] * 3)
    np.testing.assert_allclose(s.yaw, 0.0, atol=1e-6)
    # the turn angle and step length come from the config
    cfg = SimConfig(forward_step=0.1, turn_angle_deg=10.0)
    t = _run(arrays, reset(0, jnp.array([1.0, 1.5]), 0.0), [TURN_LEFT, MOVE_FORWARD], cfg)
    np.testing.assert_allclose(t.position, [1 + 0.1 * math.cos(math.radians(10)),
                                            1.5 + 0.1 * math.sin(math.radians(10))], atol=1e-6)


def test_yaw_wraps(arrays):
    s = _run(arrays, reset(0, jnp.array([1.0, 1.5]), 0.0), [TURN_LEFT] * 7)
    np.testing.assert_allclose(s.yaw, math.radians(210 - 360), atol=1e-6)


def test_collision_stays_put_without_sliding(arrays):
    # heading into the x = 4 wall at 30 degrees: habitat-sim with sliding would glide along it
    s = reset(0, jnp.array([3.5, 1.0]), math.radians(30))
    s = _run(arrays, s, [MOVE_FORWARD] * 6)
    pos = np.asarray(s.position)
    assert int(s.collisions) >= 4
    assert bool(is_navigable(arrays, jnp.int32(0), s.position))
    # once blocked, the agent has not moved along the wall either
    blocked_at = _run(arrays, s, [MOVE_FORWARD] * 3)
    np.testing.assert_array_equal(np.asarray(blocked_at.position), pos)
    assert bool(blocked_at.collided) and int(blocked_at.collisions) == int(s.collisions) + 3
    assert float(blocked_at.path_length) == pytest.approx(float(s.path_length))


def test_clearance_is_the_agent_radius(arrays):
    # the wall's inner face is at x = 3.95; the agent's centre may come to within 0.18 m of it
    nav = np.asarray(arrays.navigable[0])
    cols = np.nonzero(nav[30])[0]
    x_max = float(arrays.origin[0, 0]) + (cols.max() + 1) * arrays.cell_size
    assert 3.95 - 0.18 - 0.05 <= x_max <= 3.95 - 0.18 + 1e-6


def test_objects_and_walls_block_but_doors_do_not(arrays):
    two = 1
    # through the door at y in [1, 2]
    s = _run(arrays, reset(two, jnp.array([2.0, 1.5]), 0.0), [MOVE_FORWARD] * 8)
    assert float(s.position[0]) > 3.5 and int(s.collisions) == 0
    # beside the door the wall stops the agent
    s = _run(arrays, reset(two, jnp.array([2.0, 0.5]), 0.0), [MOVE_FORWARD] * 8)
    assert float(s.position[0]) < 3.0 and int(s.collisions) > 0
    bed = SceneObject("bed", (2.0, 1.5, 0.3), (1.0, 3.0, 0.6))
    a = stack_scenes([_box_room(objects=[bed])])
    s = _run(a, reset(0, jnp.array([0.6, 1.5]), 0.0), [MOVE_FORWARD] * 4)
    assert float(s.position[0]) < 1.5 - 0.18 and int(s.collisions) > 0
    # a picture high on a wall does not block the floor below it
    picture = SceneObject("picture", (2.0, 1.5, 1.5), (1.0, 3.0, 0.6))
    a = stack_scenes([_box_room(objects=[picture])])
    s = _run(a, reset(0, jnp.array([0.6, 1.5]), 0.0), [MOVE_FORWARD] * 8)
    assert int(s.collisions) == 0


def test_a_long_step_cannot_jump_a_thin_wall():
    # both end points of a 0.6 m step are navigable, the wall between them is not
    rooms = [Room(0, "bedroom", [(0, 0), (4, 0), (4, 3), (0, 3)])]
    scene = Scene.build("split", rooms, [Wall((2, 0), (2, 3))], [], [])
    a = stack_scenes([scene])
    start, end = jnp.array([1.72, 1.5]), jnp.array([2.32, 1.5])
    assert bool(is_navigable(a, jnp.int32(0), start)) and bool(is_navigable(a, jnp.int32(0), end))
    s = _run(a, reset(0, start, 0.0), [MOVE_FORWARD], SimConfig(forward_step=0.6))
    np.testing.assert_array_equal(np.asarray(s.position), np.asarray(start))
    assert int(s.collisions) == 1


def test_stop_and_step_limit_end_the_episode(arrays):
    s = _run(arrays, reset(0, jnp.array([1.0, 1.5]), 0.0), [MOVE_FORWARD, STOP])
    assert bool(s.done) and bool(s.called_stop) and int(s.num_steps) == 2
    after = _run(arrays, s, [MOVE_FORWARD, TURN_LEFT])
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(after)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cfg = SimConfig(max_steps=5)
    s = _run(arrays, reset(0, jnp.array([1.0, 1.5]), 0.0), [TURN_LEFT] * 9, cfg)
    assert bool(s.done) and not bool(s.called_stop) and int(s.num_steps) == 5


def test_vmap_over_scenes_equals_loop(arrays):
    rng = np.random.default_rng(0)
    B = 6
    scenes = jnp.array(rng.integers(0, 2, B), jnp.int32)
    pos = jnp.array(rng.uniform([0.5, 0.5], [2.5, 2.5], (B, 2)), jnp.float32)
    yaw = jnp.array(rng.uniform(-math.pi, math.pi, B), jnp.float32)
    actions = rng.integers(0, 4, (20, B))
    actions[:, :] = np.where(actions == STOP, MOVE_FORWARD, actions)
    batch = jax.vmap(reset)(scenes, pos, yaw)
    vstep = jax.jit(jax.vmap(step, in_axes=(None, 0, 0)))
    for t in range(20):
        batch = vstep(arrays, batch, jnp.asarray(actions[t]))
    for b in range(B):
        one = _run(arrays, reset(scenes[b], pos[b], yaw[b]), actions[:, b])
        for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(batch)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y)[b], atol=1e-6)


def test_step_compiles_once(arrays):
    traces = []

    def counted(arrays, state, action):
        traces.append(1)
        return step(arrays, state, action)

    f = jax.jit(counted)
    s = reset(0, jnp.array([1.0, 1.5]), 0.0)
    for a in (MOVE_FORWARD, TURN_LEFT, STOP, MOVE_FORWARD):
        s = f(arrays, s, jnp.int32(a))
    assert len(traces) == 1


def test_config_validation():
    with pytest.raises(ValueError, match="max_steps"):
        SimConfig(max_steps=0)
