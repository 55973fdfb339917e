"""Action logs: a record's actions, replayed through the simulator, end where the episode ended."""
import json

import numpy as np
import pytest

from .conftest import QUICK
from eval.run.config import load_config, protocol_of
from eval.run.evaluate import plan_run
from eval.run.scheduler import RunFiles
from eval.world.action_replay import decode_actions, encode_actions, replay_record


def test_every_record_replays_to_its_final_pose_path_length_and_metrics(sequential):
    cfg = load_config(None, QUICK)
    catalog, _, _ = plan_run(cfg)
    protocol = protocol_of(cfg)
    records = [json.loads(line) for line in (sequential / "episodes.jsonl").read_text().splitlines()]
    ran = [r for r in records if r["error"] is None]
    assert len(ran) == len(records) == 3
    samples = RunFiles(sequential, "").samples
    checked_path = 0
    for r in ran:
        actions = decode_actions(r["actions"])
        assert len(actions) == r["num_steps"]
        starts = r["stage_starts"]
        assert starts == sorted(starts) and 0 < starts[0] <= r["num_steps"]
        replay = replay_record(catalog.load(catalog.index(r["scene_id"])), r, protocol)
        assert int(replay.final.num_steps) == r["num_steps"]
        assert int(replay.final.collisions) == r["collisions"]
        assert bool(replay.final.called_stop) == (r["stop_reason"] == "stop")
        np.testing.assert_allclose(replay.final.position, r["final_position"], atol=1e-5)
        np.testing.assert_allclose(float(replay.final.yaw), r["final_yaw"], atol=1e-5)
        assert float(replay.final.path_length) == pytest.approx(r["path_length"], abs=1e-5)
        for name in ("success", "spl", "soft_spl", "distance_to_goal"):
            assert float(getattr(replay.metrics, name)) == pytest.approx(r[name], abs=1e-5), name
        sample = samples / f"{r['scene_id']}_{r['episode_id']}.npz"
        if sample.exists():  # the agent's own path, every step of it
            np.testing.assert_allclose(replay.positions, np.load(sample)["trajectory"], atol=1e-5)
            checked_path += 1
    assert checked_path == 1


def test_a_changed_action_leads_elsewhere(sequential):
    cfg = load_config(None, QUICK)
    catalog, _, _ = plan_run(cfg)
    r = next(json.loads(line) for line in (sequential / "episodes.jsonl").read_text().splitlines())
    actions = decode_actions(r["actions"])
    k = int(np.flatnonzero(actions == 1)[0])  # the first forward step becomes a turn
    changed = dict(r, actions=encode_actions(np.r_[actions[:k], 2, actions[k + 1:]]))
    replay = replay_record(catalog.load(catalog.index(r["scene_id"])), changed, protocol_of(cfg))
    assert not np.allclose(replay.final.position, r["final_position"], atol=1e-3) or \
        abs(float(replay.final.yaw) - r["final_yaw"]) > 1e-3


def test_a_malformed_log_is_an_error_that_names_it():
    assert encode_actions([2, 2, 1, 3, 0]) == "22130"
    np.testing.assert_array_equal(decode_actions("22130"), [2, 2, 1, 3, 0])
    with pytest.raises(ValueError, match="not '49'"):
        decode_actions("2214309")
    with pytest.raises(ValueError, match="house_1/7: the record has no action log"):
        replay_record(None, {"scene_id": "house_1", "episode_id": "7"}, None)
