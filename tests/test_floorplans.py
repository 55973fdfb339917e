"""Tests for eval.floorplans: the synthetic house-like map and its Floorplan."""

import numpy as np
import pytest
from scipy import ndimage

from eval.floorplans import Floorplan, house_like_map
from mvpnav_jax import GridSpec


def test_floorplan_checks_shapes_and_gives_its_grid():
    with pytest.raises(ValueError):
        Floorplan(np.zeros((3, 3), bool), np.zeros((3, 4), bool), 0.1, (0.0, 0.0), "bad")
    plan = Floorplan(np.ones((2, 3), bool), np.eye(2, 3, dtype=bool), 0.1, (1.0, 2.0), "ok")
    assert plan.free.tolist() == [[False, True, True], [True, False, True]]
    assert plan.grid == GridSpec((2, 3), 0.1, (1.0, 2.0))


# --------------------------------------------------------------------------------------------
# Synthetic house-like maps
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 7])
def test_house_like_map_is_deterministic_and_connected(seed):
    a, b = house_like_map(seed), house_like_map(seed)
    assert a.shape == (480, 480) and a.cell_size == 0.05
    assert np.array_equal(a.floor, b.floor) and np.array_equal(a.obstacle, b.obstacle)
    assert ndimage.label(a.free)[1] == 1
    # the house covers most but not all of the grid
    assert 0.5 < a.floor.mean() < 0.95
    assert not a.floor[0].all() or not a.floor[:, 0].all()
    # several rooms: closing the 0.8-1.0 m door gaps (eroding free space by 0.55 m) splits it
    rooms = ndimage.label(ndimage.binary_erosion(a.free, iterations=11))[1]
    assert rooms >= 4


def test_house_like_map_differs_across_seeds():
    plans = [house_like_map(s) for s in range(4)]
    for i in range(len(plans)):
        for j in range(i + 1, len(plans)):
            assert not np.array_equal(plans[i].free, plans[j].free)


def test_house_like_map_other_shape_and_cell_size():
    plan = house_like_map(3, shape=(200, 300), cell_size=0.1)
    assert plan.shape == (200, 300) and plan.cell_size == 0.1
    assert ndimage.label(plan.free)[1] == 1
    assert plan.obstacle[plan.floor].any()
