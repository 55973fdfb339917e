"""Evaluation at dataset scale: resident scene slots, lazy houses, grouped order, episode files."""
import gzip
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from eval.run import cli
from eval.run.config import load_config
from eval.run.episode_feed import plan_sampled
from eval.run.evaluate import run_eval
from eval.world.scenes.procedural import generate_house
from eval.world.sim import PoolFullError, ScenePool, reset, stack_scenes, step

QUICK = ["protocol.max_steps=20", "agent.trajectory_samples=0", "agent.value_map_snapshots=0"]
METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "path_length",
           "collisions", "stop_reason", "stages", "geodesic_distance", "object_category")


def _records(out: Path) -> dict:
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return {f"{r['scene_id']}/{r['episode_id']}": r for r in rows}


def _metrics(records: dict, keys) -> dict:
    return {k: {m: records[k][m] for m in METRICS} for k in keys}


@pytest.fixture(scope="module")
def houses():
    return [generate_house(seed) for seed in (0, 3, 5)]


def test_the_pool_loads_a_house_once_and_frees_it_when_unheld(houses):
    a, b, c = houses
    pool = ScenePool(2, batch_size=2)
    k = pool.acquire(a.name, lambda: a)
    assert pool.acquire(a.name, lambda: pytest.fail("loaded twice")) == k
    other = pool.acquire(b.name, lambda: b)
    with pytest.raises(PoolFullError):
        pool.acquire(c.name, lambda: c)
    pool.release(k)
    pool.release(k)  # no holder left: the slot takes the next house
    assert pool.acquire(c.name, lambda: c) == k and pool.loads == 3
    with pytest.raises(ValueError, match="no holder"):
        ScenePool(1, 1).release(0)
    # the pool's arrays are the houses padded to its shape bucket
    ref = stack_scenes([c, b], pool.shape, bands=pool.bands, instances=pool.instances)
    for name in ("floor", "navigable", "band_hi", "instance_category", "origin", "wall_height"):
        np.testing.assert_array_equal(np.asarray(getattr(pool.arrays, name)),
                                      np.asarray(getattr(ref, name)), err_msg=name)
    assert all(n % 64 == 0 for n in pool.shape) and other == 1 - k


def test_loading_a_house_into_the_pool_does_not_recompile(houses):
    a, b, _ = houses
    c = generate_house(0, name="another")  # another house that fits the pool's shape
    pool = ScenePool(2, batch_size=2)
    traces = []

    @jax.jit
    def walk(arrays, scene):
        traces.append(1)
        state = reset(scene, arrays.origin[scene] + 0.5, 0.0)
        return step(arrays, state, 1).position

    for house in (a, b):
        pool.acquire(house.name, lambda h=house: h)
    shape = pool.shape
    walk(pool.arrays, 0)
    pool.release(0)
    assert pool.acquire(c.name, lambda: c) == 0
    walk(pool.arrays, 0)
    assert len(traces) == 1 and pool.shape == shape and pool.scene(0).name == "another"


def test_plan_sampled_spreads_episodes_over_the_houses_first():
    names = [f"h{k}" for k in range(4)]
    assert [p.count for p in plan_sampled(names, 6)] == [2, 2, 1, 1]
    assert [p.name for p in plan_sampled(names, 2)] == ["h0", "h1"]  # h2, h3 never load
    assert sum(p.count for p in plan_sampled(names, 9)) == 9


def test_only_the_houses_of_planned_episodes_are_loaded(tmp_path):
    summary = run_eval(load_config(None, QUICK + ["run.scenes=procedural:1000", "run.episodes=3",
                                                  "run.batch_size=2", f"run.out={tmp_path}"]),
                       progress=False)
    assert summary["run"]["houses"] == 1000 and summary["run"]["houses_loaded"] == 3
    assert summary["num_episodes"] == 3
    assert sum(summary["run"]["compilations"]["step per pool shape"].values()) <= 2


@pytest.mark.parametrize("others", [11, pytest.param(200, marks=pytest.mark.slow)])
def test_a_houses_records_do_not_depend_on_the_other_houses_in_the_run(others, tmp_path):
    # procedural_0's two episodes alone, one at a time; then among other houses of other sizes
    # (the pool grows), four at a time
    alone = run_eval(load_config(None, QUICK + ["run.scenes=procedural:1", "run.episodes=2",
                                                "run.batch_size=1", f"run.out={tmp_path / 'a'}"]),
                     progress=False)
    many = run_eval(load_config(None, QUICK + [f"run.scenes=procedural:{others + 1}",
                                               f"run.episodes={2 * (others + 1)}",
                                               "run.batch_size=4", f"run.out={tmp_path / 'b'}"]),
                    progress=False)
    keys = ["procedural_0/0", "procedural_0/1"]
    assert _metrics(_records(tmp_path / "a"), keys) == _metrics(_records(tmp_path / "b"), keys)
    assert alone["run"]["houses_loaded"] == 1 and many["run"]["houses_loaded"] == others + 1
    assert len(many["run"]["pool"]["shapes"]) > len(alone["run"]["pool"]["shapes"])


def test_an_episode_file_runs_exactly_the_sampled_episodes(tmp_path):
    episodes = tmp_path / "episodes.json.gz"
    run = ["--scenes", "procedural:2", "--seed", "3", "--batch-size", "2", *QUICK]
    assert cli.main(["episodes", "generate", *run, "--episodes", "3", "--out",
                     str(episodes)]) == 0
    data = json.loads(gzip.decompress(episodes.read_bytes()))
    assert [e["scene_id"] for e in data["episodes"]] == ["procedural_3"] * 2 + ["procedural_4"]
    assert {"start_position", "start_rotation", "object_category"} <= set(data["episodes"][0])
    assert data["episodes"][0]["info"]["geodesic_distance"] > 0 and data["goals_by_category"]
    assert cli.main(["eval", *run, "--episodes", "3", "--out", str(tmp_path / "sampled")]) == 0
    # the file, plus an episode of a house not in --scenes and one starting inside a wall
    ghost = dict(data["episodes"][0], scene_id="elsewhere", episode_id="9")
    walled = dict(data["episodes"][0], episode_id="7", start_position=[-5.0, 0.0, 5.0])
    data["episodes"] += [ghost, walled]
    category = ghost["object_category"]
    data["goals_by_category"][f"elsewhere_{category}"] = \
        data["goals_by_category"][f"procedural_3_{category}"]
    episodes.write_bytes(gzip.compress(json.dumps(data).encode()))
    assert cli.main(["eval", *run, "--episodes-file", str(episodes), "--out",
                     str(tmp_path / "file")]) == 0
    sampled, from_file = _records(tmp_path / "sampled"), _records(tmp_path / "file")
    assert _metrics(from_file, sampled) == _metrics(sampled, sampled)
    assert "not in --scenes" in from_file["elsewhere/9"]["error"]
    assert "not navigable" in from_file["procedural_3/7"]["error"]
    # a resume keeps the error records of houses outside --scenes, and writes none twice
    assert cli.main(["eval", *run, "--episodes-file", str(episodes), "--out",
                     str(tmp_path / "file"), "--resume"]) == 0
    lines = (tmp_path / "file" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == len(from_file) == 5
    assert cli.main(["eval", *run, "--episodes", "3", "--episodes-file", str(episodes),
                     "--out", str(tmp_path / "both")]) == 2


def _feed_jobs(prefetch: bool):
    """Every job a feed hands out over procedural:3 (6 episodes, the second house finished)."""
    from eval.run.episode_feed import EpisodeFeed
    from eval.world.protocol import Protocol
    from eval.world.scene_catalog import open_catalog

    catalog = open_catalog("procedural:3", seed=7, cache_dir=None)
    pool = ScenePool(2, batch_size=1)
    done = {"procedural_8/0", "procedural_8/1"}  # finished already: never loaded
    feed = EpisodeFeed(catalog, plan_sampled(catalog.names(), 6), pool, 0, Protocol(),
                       done=done, prefetch=prefetch)
    jobs = []
    while (job := feed.next()) is not None:
        jobs.append(job)
        pool.release(pool.acquire(job.episode.scene_id, job.load_scene))  # as the agent does
    feed.close()
    assert pool.loads == 2 and catalog.cache_misses == 2 and feed.exhausted
    return jobs


def test_the_feed_hands_out_house_by_house_longest_first_with_or_without_prefetch():
    jobs = _feed_jobs(prefetch=True)
    assert [j.key.split("/")[0] for j in jobs] == ["procedural_7"] * 2 + ["procedural_9"] * 2
    for house in ("procedural_7", "procedural_9"):
        lengths = [j.episode.geodesic_distance for j in jobs if j.key.startswith(house)]
        assert lengths == sorted(lengths, reverse=True)
    assert [(j.key, j.episode, j.seed) for j in jobs] == \
        [(j.key, j.episode, j.seed) for j in _feed_jobs(prefetch=False)]
