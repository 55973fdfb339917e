"""mvpnav replay: a recorded episode again, with the recorded actions, as a video."""
import json

import cv2
import numpy as np

from eval.run import cli
from eval.run.episode_video import PANEL


def _records(folder):
    return [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]


def test_a_replay_takes_the_recorded_actions_and_writes_a_video_of_every_step(
        sequential, tmp_path, capsys):
    record = _records(sequential)[0]
    key = f"{record['scene_id']}/{record['episode_id']}"
    video = tmp_path / "episode.mp4"
    assert cli.main(["replay", str(sequential), key, "--out", str(video)]) == 0
    out = capsys.readouterr().out
    assert f"{key}: {record['num_steps']} steps, {record['stop_reason']}" in out
    assert f"{record['num_steps']} frames" in out and str(video) in out
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == record["num_steps"]
    # three panels PANEL high over a caption
    assert frames[0].shape[0] > PANEL and frames[0].shape[1] > 3 * PANEL
    assert all(f.shape == frames[0].shape for f in frames)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 5


def test_the_replayed_record_is_the_recorded_one(sequential):
    from eval.run.replay import replay_episode

    for record in _records(sequential)[1:]:
        replay = replay_episode(sequential, f"{record['scene_id']}/{record['episode_id']}")
        assert replay.diverged_at is None and replay.video is None and replay.frames == 0
        assert json.loads(json.dumps(replay.replayed)) == record


def test_an_unknown_episode_or_folder_is_an_error_that_names_it(sequential, tmp_path, capsys):
    assert cli.main(["replay", str(sequential), "procedural_0/99"]) == 2
    assert "no episode 'procedural_0/99'" in capsys.readouterr().err
    assert cli.main(["replay", str(tmp_path), "procedural_0/0"]) == 2
    assert f"{tmp_path / 'summary.json'}: no run summary" in capsys.readouterr().err


def test_a_run_films_its_failures_first_and_its_report_lists_every_failure(tmp_path):
    from eval.run.config import load_config
    from eval.run.evaluate import run_eval

    from .conftest import TINY

    out = tmp_path / "run"
    run_eval(load_config(None, TINY + ["run.videos=1", f"run.out={out}"]), progress=False)
    records = _records(out)
    failed = sorted(f"{r['scene_id']}/{r['episode_id']}" for r in records if not r["success"])
    assert failed  # 40-step episodes rarely succeed
    videos = sorted((out / "videos").iterdir())
    assert [v.name for v in videos] == [failed[0].replace("/", "_") + ".mp4"]
    report = (out / "report.md").read_text()
    assert f"## Failed episodes ({len(failed)})" in report
    for key in failed:
        assert f"`mvpnav replay {out} {key}`" in report
    assert f"[{failed[0]}](videos/{videos[0].name})" in report
    assert cv2.VideoCapture(str(videos[0])).get(cv2.CAP_PROP_FRAME_COUNT) == next(
        r["num_steps"] for r in records if f"{r['scene_id']}/{r['episode_id']}" == failed[0])
