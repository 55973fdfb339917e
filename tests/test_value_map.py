"""Value layers, fusion and the midterm goal: hand-worked formulas, reference parity, sweeps, grads."""
import dataclasses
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
GRID = mj.GridSpec((40, 60), 0.1, (-1.0, -2.0))


def open_maps(grid=GRID):
    obstacle = np.zeros(grid.shape, bool)
    unknown = np.zeros(grid.shape, bool)
    return obstacle, unknown


def layers(obstacle, unknown, entities, pose, heading, params=P, grid=GRID, explore=None):
    f = jax.jit(functools.partial(mj.value_layers, grid=grid))
    return f(obstacle, unknown, entities, jnp.asarray(pose, jnp.float32), heading, params, explore=explore)


def test_semantic_is_clipped_weighted_gaussian_sum():
    ents = mj.Entities.from_lists(
        [[1.05, 0.05], [3.05, 0.05], [0.0, 0.0]], [[0.4, 0.3], [2.0, 2.0], [1, 1]], [0.8, 0.9, 1.0],
        explored=[False, True, False], capacity=5,
    )
    ents = dataclasses.replace(ents, valid=jnp.array([True, True, False, False, False]))
    sem = np.asarray(mj.semantic_attraction(ents, P, GRID))
    xs, ys = (np.asarray(a) for a in GRID.cell_centers())
    X, Y = np.meshgrid(xs, ys)
    s0 = max(0.5 * math.hypot(0.4, 0.3), 0.25)  # sigma_min wins: 0.25
    s1 = 0.5 * math.hypot(2.0, 2.0)
    want = 0.8 * np.exp(-((X - 1.05) ** 2 + (Y - 0.05) ** 2) / (2 * s0**2)) + 0.9 * 0.5 * np.exp(
        -((X - 3.05) ** 2 + (Y - 0.05) ** 2) / (2 * s1**2)
    )
    np.testing.assert_allclose(sem, want, rtol=1e-5, atol=1e-6)
    # The entity at the grid cell (20, 20) centre peaks at alpha exactly.
    i, j = 20, 20
    assert sem[i, j] == pytest.approx(0.8 + 0.45 * math.exp(-4 / (2 * s1**2)), rel=1e-5)
    # Clipping at 1 in the layer.
    big = mj.Entities.from_lists([[1.05, 0.05]] * 3, [[1, 1]] * 3, [0.9] * 3)
    lay = layers(*open_maps(), big, [0, 0, 0], 0.0, explore=0.0)
    assert float(lay.semantic.max()) == pytest.approx(1.0)


def test_directional_layer_formula_and_half_plane():
    pose = jnp.array([1.05, 0.05, 0.0])
    heading = 0.5
    d = np.asarray(mj.directional_layer(pose, heading, P, GRID))
    xs, ys = (np.asarray(a) for a in GRID.cell_centers())
    # Cell straight along the heading: value 1.
    for i, j in [(25, 35), (5, 5), (30, 10)]:
        dtheta = (math.atan2(ys[i] - 0.05, xs[j] - 1.05) - heading + math.pi) % (2 * math.pi) - math.pi
        want = math.exp(-(dtheta**2) / (2 * P.sigma_theta**2)) if abs(dtheta) <= math.pi / 2 else 0.0
        assert d[i, j] == pytest.approx(want, abs=1e-6)
    behind = np.asarray(mj.directional_layer(pose, heading + math.pi, P, GRID))
    assert not np.any((d > 0) & (behind > 0))  # the two half planes do not overlap


def test_traversability_formula():
    obstacle, unknown = open_maps()
    obstacle[10, 10] = True
    unknown[:, 50:] = True
    lay = layers(obstacle, unknown, mj.Entities.empty(2), [0, 0, 0], 0.0)
    t = np.asarray(lay.traversability)
    assert t[10, 10] == 0 and np.all(t[:, 50:] == 0)
    # (10, 13): 0.3 m from the obstacle, 3.7 m from the unknown band.
    want = min(1 - math.exp(-1.0 * 0.3), 1 - math.exp(-0.5 * 3.7))
    assert t[10, 13] == pytest.approx(want, rel=1e-5)
    # (35, 49): next to unknown, far from the obstacle: the unknown term rules.
    assert t[35, 49] == pytest.approx(1 - math.exp(-0.5 * 0.1), rel=1e-4)
    np.testing.assert_allclose(lay.total, lay.semantic * lay.directional * lay.traversability, rtol=1e-6)


def test_no_entities_falls_back_to_frontier_reward():
    obstacle, unknown = open_maps()
    unknown[:, 45:] = True
    lay = layers(obstacle, unknown, mj.Entities.empty(4), [1.0, 0.0, 0.0], 0.0)
    sem = np.asarray(lay.semantic)
    assert sem[:, 44].min() == pytest.approx(float(P.explore_weight), rel=1e-5)  # frontier column
    assert float(lay.total.max()) > 0
    goal = np.asarray(mj.midterm_goal(lay.total, GRID))
    assert goal[0] > 2.0  # toward the frontier ahead (+x)
    # Explicitly off: no entities, no reward, an all-zero map.
    off = layers(obstacle, unknown, mj.Entities.empty(4), [1.0, 0.0, 0.0], 0.0, explore=0.0)
    assert float(off.total.max()) == 0.0


def test_degenerate_maps_are_finite():
    obstacle, unknown = open_maps()
    ents = mj.Entities.from_lists([[1.0, 1.0]], [[0.5, 0.5]], [0.7])
    for obs, unk in [(obstacle, ~unknown), (~obstacle, unknown), (obstacle, unknown)]:
        lay = layers(obs, unk, ents, [0.5, 0.5, 0.0], 0.0)
        for name, arr in lay._asdict().items():
            assert np.all(np.isfinite(np.asarray(arr))), name
    all_unknown = layers(obstacle, ~unknown, ents, [0.5, 0.5, 0.0], 0.0)
    assert float(all_unknown.total.max()) == 0.0
    fallback = jnp.array([0.5, 0.5])
    np.testing.assert_allclose(mj.midterm_goal(all_unknown.total, GRID, fallback), fallback)


def test_midterm_goal_is_the_argmax_cell_centre():
    total = jnp.zeros(GRID.shape).at[7, 33].set(0.4).at[30, 2].set(0.3)
    np.testing.assert_allclose(mj.midterm_goal(total, GRID), [-1.0 + 33.5 * 0.1, -2.0 + 7.5 * 0.1], rtol=1e-6)
    soft = mj.soft_midterm_goal(total, GRID, 0.002)
    np.testing.assert_allclose(soft, mj.midterm_goal(total, GRID), atol=1e-3)


def test_matches_reference_on_houses(house_maps):
    rng = np.random.default_rng(7)
    for m in house_maps:
        ents = random_entities(m, rng, 5, capacity=8, score=(0.0, 1.0),
                               explored=[True, False, False, True, False])
        heading = float(m.pose[2]) + 0.3
        for explore in (None, 1.0):
            f = jax.jit(functools.partial(mj.value_layers, grid=m.grid))
            got = f(m.obstacle, m.unknown, ents, m.pose, heading, P, explore=explore)
            want = ref.value_layers(m.obstacle, m.unknown, ents, m.pose, heading, P, m.grid, explore)
            for name in ("semantic", "directional", "traversability", "total"):
                np.testing.assert_allclose(getattr(got, name), want[name], atol=2e-5, err_msg=f"{m.name} {name}")
            g = np.asarray(mj.midterm_goal(got.total, m.grid))
            gi = ref.to_cell(m.grid, g)
            assert want["total"][tuple(gi)] >= want["total"].max() - 1e-5


def test_vmap_over_params_equals_separate_calls():
    obstacle, unknown = open_maps()
    obstacle[5:8, 20:40] = True
    unknown[:, 55:] = True
    ents = mj.Entities.from_lists([[2.0, 1.0], [4.0, -1.0]], [[0.5, 1.0], [1.0, 1.0]], [0.6, 0.9])
    sweep = [P.replace(sigma_theta=s, k_obstacle=k) for s, k in [(0.3, 1.0), (0.6, 2.0), (1.0, 0.5)]]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.float32(x) for x in v]), *sweep)
    traces = []

    def total(params):
        traces.append(1)
        return mj.value_layers(obstacle, unknown, ents, jnp.array([1.0, 0.0, 0.2]), 0.2, params, GRID).total

    batched = np.asarray(jax.jit(jax.vmap(total))(stacked))
    single = jax.jit(total)
    traces.clear()
    for n, p in enumerate(sweep):
        np.testing.assert_allclose(batched[n], single(p.as_arrays()), rtol=1e-5, atol=1e-7)
    assert len(traces) == 1  # params are leaves: a new value does not retrace


def test_grad_through_soft_goal_is_finite_for_every_param():
    obstacle, unknown = open_maps()
    obstacle[15:18, 10:30] = True
    unknown[:, 52:] = True
    ents = mj.Entities.from_lists([[2.0, 0.5], [3.5, -1.2]], [[0.5, 1.0], [1.0, 1.0]], [0.6, 0.9],
                                  explored=[True, False])

    def loss(params):
        lay = mj.value_layers(obstacle, unknown, ents, jnp.array([0.5, 0.0, 0.1]), 0.1, params, GRID,
                              explore=1.0)
        return jnp.sum(mj.soft_midterm_goal(lay.total, GRID, 0.05) ** 2)

    grads = jax.jit(jax.grad(loss))(P.as_arrays())
    for name, g in vars(grads).items():
        assert np.isfinite(float(g)), name
    # The parameters that shape the value map do move the goal.
    for name in ("sigma_theta", "k_obstacle", "k_unknown", "eta_explored", "sigma_extent", "explore_weight"):
        assert abs(float(getattr(grads, name))) > 0, name


def test_params_replace_rejects_unknown_names():
    assert P.replace(k_unknown=0.7).k_unknown == 0.7
    with pytest.raises(TypeError, match="k_unkown"):
        P.replace(k_unkown=0.7)


def test_map_shape_must_match_grid():
    with pytest.raises(ValueError, match="grid.shape"):
        mj.value_layers(np.zeros((3, 3), bool), np.zeros((3, 3), bool), mj.Entities.empty(1),
                        jnp.zeros(3), 0.0, P, GRID)
