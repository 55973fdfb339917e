"""The world end to end: episodes, the batched simulator and the metrics agree with each other.

An oracle geodesic follower (``eval.world.sim.follower``) must succeed on every sampled episode, its
path can never be shorter than the geodesic start distance (the metric's ``l`` is a lower bound),
and its SPL is near 1 because the simulator's moves are the sampler's geometry.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval.world.episodes import goal_distance_field, sample_episodes
from eval.world.metrics import aggregate, batch_metrics
from eval.world.protocol import protocol
from eval.world.scenes.procedural import generate_house
from eval.world.sim import reset, stack_scenes, step
from eval.world.sim.follower import follower_action

from .conftest import PROCTHOR, procthor_available


def _scenes():
    scenes = [generate_house(11), generate_house(12, num_rooms=8)]
    if procthor_available():
        from eval.world.scenes.procthor import load_procthor

        scenes += load_procthor(PROCTHOR / "dev" / "house_5.json", PROCTHOR / "asset-database.json")[0]
    return scenes


@functools.partial(jax.jit, static_argnames=("config", "steps"))
def _rollout(arrays, fields, origins, field_index, state, config, steps):
    def body(state, _):
        pose = jnp.concatenate([state.position, state.yaw[..., None]], -1)
        act = jax.vmap(follower_action, in_axes=(0, 0, None, 0, None))(
            fields[field_index], origins[field_index], arrays.cell_size, pose, config)
        return jax.vmap(step, in_axes=(None, 0, 0, None))(arrays, state, act, config), None

    return jax.lax.scan(body, state, None, length=steps)[0]


@pytest.mark.parametrize("preset", ["habitat", "mvpnav_release"])
def test_an_oracle_follower_succeeds_with_spl_near_one(preset):
    proto = protocol(preset)
    scenes = _scenes()
    arrays = stack_scenes(scenes)
    episodes, fields, keys = [], [], {}
    for s, scene in enumerate(scenes):
        for e in sample_episodes(scene, 6, seed=s):
            key = (s, e.object_category)
            if key not in keys:
                keys[key] = len(fields)
                f = goal_distance_field(scene, e.object_category, proto.view_point_radius)
                pad = [(0, a - b) for a, b in zip(arrays.shape, f.shape)]
                fields.append(np.pad(f, pad, constant_values=np.inf))
            episodes.append((s, keys[key], e))
    field_index = jnp.array([k for _, k, _ in episodes], jnp.int32)
    state = jax.vmap(reset)(jnp.array([s for s, _, _ in episodes]),
                            jnp.array([e.start_position for *_, e in episodes], jnp.float32),
                            jnp.array([e.start_yaw for *_, e in episodes], jnp.float32))
    fields = jnp.asarray(np.stack(fields), jnp.float32)
    field_origins = jnp.asarray([arrays.origin[s] for (s, _) in keys], jnp.float32)
    final = _rollout(arrays, fields, field_origins, field_index, state, proto.sim_config(),
                     proto.max_steps)
    l = jnp.array([e.geodesic_distance for *_, e in episodes], jnp.float32)
    m = batch_metrics(fields, field_origins, field_index, final.position, final.called_stop, l,
                      final.path_length, cell_size=arrays.cell_size,
                      success_distance=proto.success_distance)
    summary = aggregate(m, [e.object_category for *_, e in episodes])
    failed = [episodes[b][2] for b in np.nonzero(np.asarray(m.success) < 1)[0]]
    assert summary["success"] == 1.0, failed
    assert np.all(np.asarray(final.collisions) == 0)
    # no path beats the geodesic (up to the field's first-order error and the cell lookup)
    assert np.all(np.asarray(final.path_length) >= 0.97 * np.asarray(l) - 0.05)
    assert summary["spl"] >= 0.8 and float(np.min(m.spl)) >= 0.6, summary
    assert summary["distance_to_goal"] < proto.success_distance
    # with every episode a success, Soft-SPL is SPL less the stopping distance's share of l
    assert summary["spl"] - 0.02 <= summary["soft_spl"] <= summary["spl"] + 1e-6
