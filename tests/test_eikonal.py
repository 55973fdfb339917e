"""eikonal_distance: parity with scikit-fmm on real maps, exact distances, degenerate inputs."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvpnav_jax as mj
from mvpnav_jax._eikonal import sweep_inputs
from mvpnav_jax._eikonal_grid import solve_grid
from mvpnav_jax._eikonal_strips import STRIP, solve_strips
from eval.bench import reference_planner as ref

solve = jax.jit(mj.eikonal_solve, static_argnames=("max_iters",))
METHODS = {"grid": solve_grid, "strips": solve_strips}


def solve_with(method, trav, src, cell, speed=None):
    """``f32[H, W]`` distance from one method, +inf where unreached."""
    cost, field = sweep_inputs(jnp.asarray(trav), jnp.asarray(src), cell, speed)
    u, _, res = jax.jit(METHODS[method], static_argnums=(2, 3))(cost, field, 1e-5, 64)
    assert float(res) <= 1e-5
    return np.where(np.asarray(u) >= 5e9, np.inf, np.asarray(u))


def goal_cell(m, rng):
    cells = np.argwhere(m.free & ~m.obstacle)
    return cells[rng.integers(len(cells))]


def sources_at(shape, cell):
    s = np.zeros(shape, bool)
    s[tuple(cell)] = True
    return s


def test_matches_skfmm_order1_on_houses(house_maps, synthetic_maps):
    rng = np.random.default_rng(0)
    for m in house_maps + synthetic_maps:
        trav = m.free
        src = sources_at(trav.shape, goal_cell(m, rng))
        res = solve(trav, src, 0.05)
        got = np.asarray(res.distance)
        want = ref.travel_time(trav, src, 0.05, order=1)
        assert int(res.iterations) < 64 and float(res.residual) <= 1e-5
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want), err_msg=m.name)
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-4, atol=1e-4, err_msg=m.name)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_each_method_matches_skfmm_on_known_and_partial_maps(method, house_maps):
    """Both methods on a fully known house (floor only) and on the agent's partial map of it
    (unknown counts as free), whichever the solver would pick for each."""
    m = house_maps[1]
    src = sources_at(m.free.shape, goal_cell(m, np.random.default_rng(5)))
    for trav in (m.free, ~m.obstacle):
        got = solve_with(method, trav, src, 0.05)
        want = ref.travel_time(trav, src, 0.05, order=1)
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-4, atol=1e-4, err_msg=method)


def test_auto_takes_the_strips_on_one_map_known_or_open(house_maps):
    m = house_maps[0]
    src = sources_at(m.free.shape, goal_cell(m, np.random.default_rng(6)))
    for trav in (m.free, ~m.obstacle):  # a fully known house; the agent's map, unknown as free
        np.testing.assert_array_equal(np.asarray(solve(trav, src, 0.05).distance),
                                      solve_with("strips", trav, src, 0.05))


@pytest.mark.parametrize("shape", [(STRIP + 1, 47), (2 * STRIP, 2 * STRIP + 1), (3 * STRIP + 1, 31)])
def test_strips_match_skfmm_on_mazes_across_strip_borders(shape):
    """Random walls, sources on strip border rows and in the last, partial strip."""
    rng = np.random.default_rng(sum(shape))
    trav = rng.random(shape) > 0.3
    src = np.zeros(shape, bool)
    src[STRIP - 1, 3] = src[min(STRIP, shape[0] - 1), shape[1] - 2] = src[-1, shape[1] // 2] = True
    got = solve_with("strips", trav, src, 0.1)
    want = ref.travel_time(trav, src, 0.1, order=1)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(1, 1), (2, 3), (7, 2)])
def test_strips_on_grids_narrower_than_a_chunk(shape):
    """A sheared strip narrower than CHUNK diagonals (a 1x1 map failed to trace)."""
    trav = np.ones(shape, bool)
    trav.flat[-1] = shape[0] * shape[1] < 3  # a blocked cell, unless that leaves no room
    src = np.zeros(shape, bool)
    src[0, 0] = True
    got, want = solve_with("strips", trav, src, 0.1), solve_with("grid", trav, src, 0.1)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=1e-6)
    assert got[0, 0] == 0 and np.isfinite(got).sum() == trav.sum()


def test_close_to_skfmm_order2_on_houses(house_maps):
    rng = np.random.default_rng(1)
    for m in house_maps:
        src = sources_at(m.free.shape, goal_cell(m, rng))
        got = np.asarray(solve(m.free, src, 0.05).distance)
        want = ref.travel_time(m.free, src, 0.05, order=2)
        fin = np.isfinite(want)
        rel = np.abs(got[fin] - want[fin]) / np.maximum(want[fin], 0.5)
        # First order overestimates along diagonals; a few percent on metre-scale paths.
        assert np.median(rel) < 0.03 and np.percentile(rel, 99) < 0.08, m.name


def test_with_speed_matches_skfmm_travel_time(house_maps):
    m = house_maps[0]
    src = sources_at(m.free.shape, goal_cell(m, np.random.default_rng(2)))
    speed = np.asarray(mj.hazard_speed(mj.distance_transform(~m.free, 0.05), mj.PlannerParams()))
    got = np.asarray(solve(m.free, src, 0.05, speed).distance)
    want = ref.travel_time(m.free, src, 0.05, speed, order=1)
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=2e-4, atol=1e-4)


def test_empty_map_approximates_euclidean_distance():
    n, c = 121, 0.05
    src = sources_at((n, n), (60, 60))
    got = np.asarray(solve(np.ones((n, n), bool), src, c).distance)
    ii, jj = np.indices((n, n))
    exact = np.hypot(ii - 60, jj - 60) * c
    np.testing.assert_allclose(got[60, :], exact[60, :], rtol=1e-5)  # exact along the axes
    assert np.all(got >= exact - 1e-5)  # the upwind scheme never undershoots a point source
    rel = (got - exact)[exact > 0.5] / exact[exact > 0.5]
    assert rel.max() < 0.09


def test_constant_speed_scales_time():
    src = sources_at((40, 50), (5, 5))
    trav = np.ones((40, 50), bool)
    d1 = np.asarray(solve(trav, src, 0.1).distance)
    d2 = np.asarray(solve(trav, src, 0.1, jnp.full((40, 50), 2.0)).distance)
    np.testing.assert_allclose(d2, d1 / 2, rtol=1e-5)


def test_degenerate_inputs():
    trav = np.ones((30, 40), bool)
    none = np.asarray(solve(trav, np.zeros_like(trav), 1.0).distance)
    assert np.all(np.isinf(none))
    # A wall cuts the map: the far side is unreachable (inf, not NaN).
    walled = trav.copy()
    walled[:, 20] = False
    d = np.asarray(solve(walled, sources_at(trav.shape, (3, 3)), 1.0).distance)
    assert np.all(np.isinf(d[:, 20:])) and np.all(np.isfinite(d[:, :20]))
    # A source on an obstacle still spreads into its free neighbours.
    src = sources_at(trav.shape, (10, 20))
    d = np.asarray(solve(walled, src, 1.0).distance)
    assert d[10, 20] == 0 and d[10, 19] == pytest.approx(1.0) and d[10, 21] == pytest.approx(1.0)
    # Nothing traversable but the source.
    d = np.asarray(solve(np.zeros_like(trav), src, 1.0).distance)
    assert d[10, 20] == 0 and np.isinf(d).sum() == d.size - 1
    # Zero or NaN speed blocks a cell.
    speed = np.ones(trav.shape)
    speed[:, 25] = 0.0
    speed[:, 26] = np.nan
    d = np.asarray(solve(trav, sources_at(trav.shape, (3, 3)), 1.0, speed).distance)
    assert np.all(np.isinf(d[:, 25:27])) and not np.any(np.isnan(d))


def test_iteration_bound_is_respected():
    # A serpentine corridor needs many sweeps; with max_iters=2 the solver stops there.
    trav = np.ones((60, 60), bool)
    for k, r in enumerate(range(5, 60, 10)):
        trav[r, :] = False
        trav[r, 1 if k % 2 else 58] = True
    src = sources_at(trav.shape, (0, 0))
    short = solve(trav, src, 1.0, max_iters=2)
    full = solve(trav, src, 1.0)
    assert int(short.iterations) == 2 and float(short.residual) > 1e-5
    assert float(full.residual) <= 1e-5
    want = ref.travel_time(trav, src, 1.0, order=1)
    fin = np.isfinite(want)
    np.testing.assert_allclose(np.asarray(full.distance)[fin], want[fin], rtol=1e-5)


def test_vmap_and_batching_strategies_equal_loop(synthetic_maps):
    m = synthetic_maps[0]
    rng = np.random.default_rng(4)
    srcs = np.stack([sources_at(m.free.shape, goal_cell(m, rng)) for _ in range(3)])
    trav = np.broadcast_to(m.free, srcs.shape)
    traces = []

    def one(t, s):
        traces.append(1)
        return mj.eikonal_distance(t, s, 0.05)

    single = jax.jit(one)
    loop = np.stack([np.asarray(single(t, s)) for t, s in zip(trav, srcs)])
    assert len(traces) == 1
    for strategy in ("map", "sharded_map"):
        out = np.asarray(jax.jit(mj.batched(functools.partial(mj.eikonal_distance, cell_size=0.05), strategy))(trav, srcs))
        np.testing.assert_array_equal(out, loop, err_msg=strategy)
    # Under vmap every map takes the grid method: the same fixed point, reached in another order.
    vmapped = np.asarray(jax.jit(mj.batched(functools.partial(mj.eikonal_distance, cell_size=0.05), "vmap"))(trav, srcs))
    cost, field = jax.vmap(lambda t, s: sweep_inputs(t, s, 0.05, None))(trav, srcs)
    grid = jax.vmap(lambda c, f: solve_grid(c, f, 1e-5, 64)[0])(cost, field)
    np.testing.assert_array_equal(vmapped, np.where(np.asarray(grid) >= 5e9, np.inf, grid))
    fin = np.isfinite(loop)
    np.testing.assert_allclose(vmapped[fin], loop[fin], rtol=1e-5, atol=1e-5)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="same 2-D shape"):
        mj.eikonal_distance(jnp.ones((4, 5), bool), jnp.ones((5, 4), bool))
