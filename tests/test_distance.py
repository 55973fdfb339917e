"""distance_transform: exact against scipy, degenerate masks, jit/vmap behaviour."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

import mvpnav_jax as mj

edt = jax.jit(mj.distance_transform)


def scipy_edt(mask, c):
    return ndimage.distance_transform_edt(~mask) * c


def test_matches_scipy_on_house_obstacles(house_maps, synthetic_maps):
    for m in house_maps + synthetic_maps:
        for mask in (m.obstacle, m.unknown, ~m.free):
            got = np.asarray(edt(mask, 0.05))
            np.testing.assert_allclose(got, scipy_edt(mask, 0.05), rtol=1e-6, atol=1e-6, err_msg=m.name)


@pytest.mark.parametrize("density", [0.0005, 0.01, 0.2])
def test_matches_scipy_on_random_masks(density):
    rng = np.random.default_rng(int(density * 1e4))
    mask = rng.random((200, 300)) < density
    mask[0, 0] = True
    np.testing.assert_allclose(np.asarray(edt(mask, 1.0)), scipy_edt(mask, 1.0), rtol=1e-6, atol=1e-5)


def test_wide_and_tall_maps_give_the_same_distances(house_maps):
    # the quadratic pass runs along the shorter side; both orientations must agree bit for bit
    for m in house_maps:
        for mask in (m.obstacle, m.unknown):
            wide = mask if mask.shape[0] < mask.shape[1] else mask.T
            np.testing.assert_array_equal(np.asarray(edt(wide.T, 0.05)),
                                          np.asarray(edt(wide, 0.05)).T, err_msg=m.name)


def test_single_cell_gives_euclidean_distance():
    mask = np.zeros((300, 320), bool)
    mask[3, 5] = True
    got = np.asarray(edt(mask, 0.1))
    ii, jj = np.indices(mask.shape)
    np.testing.assert_allclose(got, np.hypot(ii - 3, jj - 5) * 0.1, rtol=1e-6)


def test_no_true_cell_is_inf_and_all_true_is_zero():
    assert np.all(np.isinf(np.asarray(edt(np.zeros((50, 200), bool), 1.0))))
    assert np.all(np.asarray(edt(np.ones((50, 200), bool), 1.0)) == 0)


def test_vmap_equals_loop_and_compiles_once():
    rng = np.random.default_rng(3)
    masks = rng.random((4, 64, 200)) < 0.01
    traces = []

    def counted(m):
        traces.append(1)
        return mj.distance_transform(m, 0.05)

    f = jax.jit(counted)
    loop = np.stack([np.asarray(f(m)) for m in masks])
    assert len(traces) == 1
    batched = np.asarray(jax.jit(jax.vmap(lambda m: mj.distance_transform(m, 0.05)))(masks))
    np.testing.assert_allclose(batched, loop, rtol=1e-6)


def test_rejects_non_2d():
    with pytest.raises(ValueError, match="2-D"):
        mj.distance_transform(jnp.zeros((3, 4, 5), bool))


def test_the_banded_fold_equals_the_dense_one_and_folds_few_columns_on_rooms(house_maps):
    """The second pass by blocks folds only the columns within each block's reach; on a fully known
    house (distance to the non-floor cells) that is a small share of the map's width."""
    from mvpnav_jax._distance import _band_plan, _banded_envelope, _column_distance_sq, _dense_envelope

    for m in house_maps[:2]:
        for mask, most in ((~m.free, 0.3), (m.obstacle, 1.0)):
            mask = jnp.asarray(mask)
            g2 = _column_distance_sq(mask)
            k0, k1, steps = _band_plan(g2, jnp.minimum(g2, _column_distance_sq(mask.T).T), mask)
            assert int(steps) <= most * mask.shape[1], (m.name, int(steps))
            np.testing.assert_array_equal(np.asarray(_banded_envelope(g2, k0, k1, steps)),
                                          np.asarray(_dense_envelope(g2)), err_msg=m.name)
