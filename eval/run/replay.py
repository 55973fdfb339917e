"""``mvpnav replay DIR KEY``: one recorded episode of a run again, and its video.

The run's config comes from ``DIR/summary.json``, the episode (its start pose, goal and seed)
from its record in ``DIR/episodes.jsonl``. The agent runs it alone, in a batch of one: an
episode's actions do not depend on its batch or its neighbours, so with the run's backends the
replay takes the recorded actions again, and the replay checks that it does (``diverged_at``
names the first step that differs, where a backend is not deterministic, as a remote language
model may not be). Each step's view is drawn (``eval.run.episode_video``) from the replay itself:
no run stores frames.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from eval.agent import BatchAgent, EpisodeJob
from eval.run.config import backend_specs, config_from_dict
from eval.run.episode_video import compose, write_video
from eval.run.evaluate import make_reasoner_from_config, settings_from_config
from eval.run.scheduler import episode_seed, record_key
from eval.world.episodes import Episode
from eval.world.scene_catalog import open_catalog

__all__ = ["Replay", "Replayer", "find_record", "replay_episode", "select_videos",
           "video_path"]


@dataclasses.dataclass
class Replay:
    """A replayed episode.

    Attributes:
      record: the run's record of it.
      replayed: the replay's own record.
      diverged_at: the first step whose action differs from the log (None: none did).
      video: the file written (None: no video asked for).
      frames: the video's frames.
      wall_s: seconds the replay took, the video included.
    """

    record: dict
    replayed: dict
    diverged_at: int | None
    video: Path | None
    frames: int
    wall_s: float


def video_path(out: str | Path, key: str) -> Path:
    """Where episode ``key``'s video goes by default: ``out/videos/KEY.mp4``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
    return Path(out) / "videos" / f"{safe}.mp4"


def find_record(out: Path, key: str) -> dict:
    """The record of episode ``key`` ("scene/episode") in ``out/episodes.jsonl``.

    Raises:
      FileNotFoundError: no records there.
      KeyError: no record of ``key`` (the message lists a few keys it has).
    """
    path = Path(out) / "episodes.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no records (is {out} a run folder?)")
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    for r in records:
        if record_key(r) == key:
            return r
    some = ", ".join(record_key(r) for r in records[:5])
    raise KeyError(f"{path}: no episode {key!r} (it has {len(records)}: {some}, ...)")


def select_videos(records: list[dict], k: int) -> list[str]:
    """The keys of ``k`` episodes to film: failures first (an error record has no log), then
    successes, each in key order."""
    ran = sorted((r for r in records if r.get("error") is None and "actions" in r), key=record_key)
    failed = [record_key(r) for r in ran if not r["success"]]
    succeeded = [record_key(r) for r in ran if r["success"]]
    return (failed + succeeded)[:max(k, 0)]


class Replayer:
    """Replays of the episodes of the run in ``out``, on one agent (a batch of one) with the
    run's config and backends.

    Raises:
      FileNotFoundError: no ``summary.json`` in ``out``.
    """

    def __init__(self, out: str | Path):
        from perception.backends import make_backends

        self.out = out = Path(out)
        summary_path = out / "summary.json"
        if not summary_path.exists():
            raise FileNotFoundError(f"{summary_path}: no run summary (a replay needs the config "
                                    "of a finished run; resume an unfinished one to its end)")
        self.cfg = cfg = config_from_dict(json.loads(summary_path.read_text())["config"],
                                          str(summary_path))
        run = cfg.run
        self.catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                                    seed=run.seed)
        geometry, segmentation = make_backends(backend_specs(cfg))
        self.agent = BatchAgent(settings_from_config(cfg), geometry, segmentation,
                                make_reasoner_from_config(cfg), 1)

    def replay(self, key: str, video: str | Path | None = None, fps: float = 10.0) -> Replay:
        """Run episode ``key`` again; with ``video``, write its video there.

        Raises:
          KeyError: no such episode.
          ValueError: its record has no action log (an error before it started, or a run from
            before the logs).
        """
        started = time.perf_counter()
        record = find_record(self.out, key)
        if "actions" not in record:
            raise ValueError(f"{self.out / 'episodes.jsonl'}: episode {key} has no action log "
                             "(it never started, or its run predates the logs)")
        catalog, agent = self.catalog, self.agent
        scene_id = record["scene_id"]
        episode = Episode(record["episode_id"], scene_id, tuple(record["start_position"]),
                          record["start_yaw"], record["object_category"],
                          record["geodesic_distance"], math.nan, 0)
        job_key = f"{scene_id}/{record['episode_id']}"
        job = EpisodeJob(job_key, episode, lambda: catalog.load(catalog.index(scene_id)),
                         episode_seed(self.cfg.run.seed, job_key))
        frames, path = [], [np.asarray(episode.start_position, np.float32)]
        stage_starts = set(record["stage_starts"])

        def observe(b: int, view: dict) -> None:
            path.append(view["pose"][:2].copy())
            if video is not None:
                s = agent.slots[b]
                frames.append(compose(view, np.asarray(path), record["object_category"],
                                      set(s.main) | set(s.sub), view["step"] - 1 in stage_starts))

        agent.observer = observe
        try:
            agent.start(0, job)
            outcomes = []
            while agent.busy:
                outcomes += agent.step()
        finally:
            agent.observer = None
        replayed = outcomes[0].record
        logged, again = record["actions"], replayed.get("actions", "")
        diverged = next((k for k, (a, b) in enumerate(zip(logged, again)) if a != b),
                        None if len(logged) == len(again) else min(len(logged), len(again)))
        written = write_video(frames, video, fps) if video is not None else None
        return Replay(record, replayed, diverged, written, len(frames),
                      time.perf_counter() - started)


def replay_episode(out: str | Path, key: str, video: str | Path | None = None,
                   fps: float = 10.0) -> Replay:
    """Episode ``key`` of the run in ``out`` again (``Replayer(out).replay``)."""
    return Replayer(out).replay(key, video, fps)
