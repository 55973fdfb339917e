"""A stage recorded by an episode, planned again: the run's sample and the docs' stage replay
their recorded value map, and a vmapped sweep over them equals one plan per setting."""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvpnav_jax as mj
from eval.agent.recorded_stage import load_stage, save_stage

REPO = Path(__file__).resolve().parents[1]
DOCS_STAGE = REPO / "docs" / "data" / "recorded_stage.npz"


def _plan(stage, params):
    return mj.plan_stage(stage.obstacle, stage.unknown, stage.entities, stage.pose, stage.heading,
                         params, stage.grid, stage.explore, stage.goal, stage.use_goal,
                         return_layers=True)


def test_a_runs_sample_replays_its_recorded_value_map(sequential, tmp_path):
    samples = sorted((sequential / "samples").glob("*.npz"))
    assert samples
    stage = load_stage(samples[0])
    assert stage.obstacle.shape == stage.unknown.shape == stage.total.shape == stage.grid.shape
    assert stage.unknown.any() and stage.entities.valid.shape[0] > 0
    again = _plan(stage, stage.params)
    np.testing.assert_allclose(again.layers.total, stage.total, atol=1e-6)
    # save_stage keeps exactly what load_stage reads
    copy = load_stage(save_stage(tmp_path / "stage.npz", stage))
    for a, b in zip(jax.tree_util.tree_leaves(copy), jax.tree_util.tree_leaves(stage)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert copy.grid == stage.grid


def test_a_vmapped_sweep_of_the_docs_stage_equals_one_plan_per_setting():
    stage = load_stage(DOCS_STAGE)
    np.testing.assert_allclose(_plan(stage, stage.params).layers.total, stage.total, atol=1e-6)
    settings = [stage.params.replace(sigma_theta=jnp.radians(s), explore_weight=w).as_arrays()
                for s, w in ((15.0, 0.0), (30.0, 0.5), (60.0, 0.5))]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *settings)
    plans = jax.jit(jax.vmap(lambda p: _plan(stage, p)))(stacked)
    totals = []
    for k, p in enumerate(settings):
        one = _plan(stage, p)
        np.testing.assert_allclose(plans.layers.total[k], one.layers.total, atol=1e-6)
        np.testing.assert_allclose(plans.goal[k], one.goal, atol=1e-5)
        finite = np.isfinite(np.asarray(one.field))
        np.testing.assert_array_equal(np.isfinite(np.asarray(plans.field[k])), finite)
        np.testing.assert_allclose(np.asarray(plans.field[k])[finite],
                                   np.asarray(one.field)[finite], rtol=1e-5, atol=1e-5)
        totals.append(np.asarray(one.layers.total))
    assert not np.allclose(totals[0], totals[2])  # the settings change the value map


def test_a_file_without_a_stage_is_an_error_naming_it(tmp_path):
    path = tmp_path / "old.npz"
    np.savez(path, snapshot_total=np.zeros((4, 4), np.float32), trajectory=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="old.npz: no recorded stage"):
        load_stage(path)
