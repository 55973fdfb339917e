"""The episode scheduler: continuous batching over the agent's slots, records as they finish,
checkpoints and resume.

Every busy slot takes one action per ``BatchAgent.step``; when an episode ends its record is
appended to ``episodes.jsonl`` (flushed and synced at once) and the next episode takes the slot,
so no slot waits for the batch's longest episode. Every episode's random streams derive from its
own seed, so its result does not depend on the batch size or its neighbours.

Resume: ``episodes.jsonl`` holds the finished episodes; the scheduler's state (which of the run's
jobs are finished, and the run's fingerprint) is checkpointed with orbax-checkpoint every
``checkpoint_every`` episodes and on Ctrl-C. A resumed run rereads both, drops a torn last line
(a kill mid-write), skips every finished job and reruns the others from their start: an episode
in flight at the kill is run again whole, which gives the result an uninterrupted run gives.

Keys: a job is identified by ``job_key`` and a record by ``record_key``: "scene/episode" in an
eval. A sweep's jobs carry the sweep point they run (``point``, an attribute of the job): the
scheduler writes it into the job's record (a ``"point"`` field) and both keys become
"point/scene/episode"; records without the field are an eval's, keyed as before.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from eval.agent import BatchAgent, EpisodeOutcome
from eval.agent.decision_records import save_decisions
from eval.run.output_folder import writing

__all__ = ["episode_seed", "job_key", "record_key", "RunFiles", "RecordBook", "Scheduler",
           "ResumeError", "sample_arrays", "tagged", "CtrlC"]


class ResumeError(RuntimeError):
    """The folder cannot be resumed as this run (another run's, or unreadable)."""


def episode_seed(run_seed: int, key: str) -> int:
    """A stable 31-bit seed of an episode from the run's seed and its key."""
    return zlib.crc32(f"{run_seed}:{key}".encode()) & 0x7FFFFFFF


def job_key(job) -> str:
    """A job's key in the run: ``job.key`` ("scene/episode"), prefixed by the job's sweep point
    (``job.point``) when it has one."""
    point = getattr(job, "point", None)
    return job.key if point is None else f"{point}/{job.key}"


def record_key(record: dict) -> str:
    """A record's key in the run: "scene/episode", or "point/scene/episode" for a record of a
    sweep (one with a ``"point"`` field)."""
    key = f"{record['scene_id']}/{record['episode_id']}"
    point = record.get("point")
    return key if point is None else f"{point}/{key}"


def _scene_key(record: dict) -> str:
    """The key of a scene-level record: the scene, or "point/scene" in a sweep."""
    point = record.get("point")
    return record["scene_id"] if point is None else f"{point}/{record['scene_id']}"


class RunFiles:
    """A run's folder: ``episodes.jsonl``, ``checkpoints/``, ``samples/`` and ``decisions/``.

    Args:
      out: the folder (created).
      fingerprint: a string naming the run (config and job list); a resumed folder must match.
      records: the name of the records file (``mvpnav sweep``: ``sweep_episodes.jsonl``).
    """

    def __init__(self, out: str | Path, fingerprint: str, records: str = "episodes.jsonl"):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.records_path = self.out / records
        self.samples = self.out / "samples"
        self.decisions = self.out / "decisions"
        self.fingerprint = hashlib.sha256(fingerprint.encode()).hexdigest()[:16]
        self._manager = None

    # ------------------------------------------------------------------ records

    def read_records(self) -> list[dict]:
        """The complete records on disk; a torn last line (a kill mid-write) is cut off."""
        if not self.records_path.exists():
            return []
        data = self.records_path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            with open(self.records_path, "r+b") as f:
                f.truncate(end)
        records = []
        for n, line in enumerate(data[:end].splitlines(), 1):
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ResumeError(f"{self.records_path}:{n}: not a JSON record ({e})") from e
        return records

    def append(self, record: dict) -> None:
        """Append one record and make it durable; a failed write raises ``WriteFailed`` (a
        torn line it leaves is cut off by the next ``read_records``)."""
        line = json.dumps(record, allow_nan=False, default=_plain) + "\n"
        with writing(self.records_path, "the records file"):
            with open(self.records_path, "a") as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())

    def save_sample(self, outcome: EpisodeOutcome, key: str | None = None) -> None:
        """The episode's path (and value layers, when kept) for the report's figures, under
        ``key`` (default the job's ``job_key``)."""
        self.save_sample_arrays(job_key(outcome.job) if key is None else key,
                                sample_arrays(outcome))

    def save_sample_arrays(self, key: str, arrays: dict[str, np.ndarray]) -> None:
        """A sample's arrays (``sample_arrays``) under ``key``."""
        with writing(self.sample_path(key), "the sample"):
            self.samples.mkdir(exist_ok=True)
            np.savez_compressed(self.sample_path(key), **arrays)

    def save_decisions(self, key: str, arrays: dict) -> None:
        """Episode ``key``'s decision records (``EpisodeOutcome.decisions``) in ``decisions/``:
        written before its record, so a record of a run that records them has its file."""
        if arrays:
            with writing(self.decisions, f"the decisions of {key} in"):
                save_decisions(self.decisions, {**arrays, "key": np.str_(key)})

    def sample_path(self, key: str) -> Path:
        """Where the sample of episode ``key`` goes."""
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
        return self.samples / f"{safe}.npz"

    # ------------------------------------------------------------------ checkpoints

    def _checkpoints(self):
        import orbax.checkpoint as ocp

        if self._manager is None:
            self._manager = ocp.CheckpointManager(
                (self.out / "checkpoints").absolute(),
                options=ocp.CheckpointManagerOptions(max_to_keep=2,
                                                     enable_async_checkpointing=False))
        return self._manager

    def save_state(self, finished: np.ndarray, written: int) -> None:
        """Checkpoint the scheduler: bool[J] finished jobs, records written."""
        import orbax.checkpoint as ocp

        state = {"finished": finished.astype(np.int8), "written": np.int64(written),
                 "fingerprint": np.frombuffer(self.fingerprint.encode(), np.uint8).copy()}
        # orbax reports a failed write as an OSError, or as tensorstore's ValueError
        with writing(self.out / "checkpoints" / str(written), "the checkpoint",
                     (OSError, ValueError)):
            manager = self._checkpoints()
            if manager.latest_step() == written:  # nothing finished since
                return
            manager.save(written, args=ocp.args.StandardSave(state), force=True)
            manager.wait_until_finished()

    def load_state(self) -> dict | None:
        """The latest checkpoint ({finished, written}), or None; a foreign one raises.

        A checkpoint that cannot be read (torn, or from another version) is reported on stderr,
        set aside as ``checkpoints.unreadable/`` and taken as None: the run resumes
        from ``episodes.jsonl``, which holds every finished episode."""
        import orbax.checkpoint as ocp

        folder = self.out / "checkpoints"
        try:
            manager = self._checkpoints()
            step = manager.latest_step()
            if step is None:
                return None
            state = manager.restore(step, args=ocp.args.StandardRestore())
            fingerprint = bytes(np.asarray(state["fingerprint"], np.uint8)).decode()
            finished, written = np.asarray(state["finished"]), int(state["written"])
        except Exception as err:  # noqa: BLE001  (orbax's and tensorstore's errors vary)
            self._set_aside(folder)
            why = (str(err).splitlines() or [""])[0][:200]
            print(f"mvpnav: warning: cannot read the checkpoint in {folder} "
                  f"({type(err).__name__}: {why}); moved it to {folder.name}.unreadable and "
                  f"resuming from {self.records_path}", file=sys.stderr)
            return None
        if fingerprint != self.fingerprint:
            raise ResumeError(f"{self.out} holds another run (fingerprint {fingerprint}, this run "
                              f"{self.fingerprint}): a different config or episode list")
        return {"finished": finished.astype(bool), "written": written}

    def _set_aside(self, folder: Path) -> None:
        """Move an unreadable checkpoint folder out of the way (an older one set aside goes)."""
        self.close()
        self._manager = None
        aside = folder.with_name(folder.name + ".unreadable")
        with writing(aside, "the folder for the unreadable checkpoint"):
            shutil.rmtree(aside, ignore_errors=True)
            if folder.exists():
                os.replace(folder, aside)

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()


def sample_arrays(outcome: EpisodeOutcome) -> dict[str, np.ndarray]:
    """What a sample keeps of an episode: its ``trajectory`` and its ``snapshot_*`` layers."""
    arrays = {"trajectory": np.asarray(outcome.trajectory)}
    for k, v in (outcome.snapshot or {}).items():
        arrays[f"snapshot_{k}"] = np.asarray(v)
    return arrays


def _plain(value):
    """JSON for numpy scalars."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class RecordBook:
    """What a scheduler keeps of a run's records: which of the run's jobs are finished, how
    many records are written, the checkpoints. The local ``Scheduler`` and the Ray driver
    (``eval.run.ray_executor``) write through it, the one writer of the folder.

    Args:
      files: the run's folder.
      keys: every job key of the run.
      checkpoint_every: finished episodes between checkpoints.
      sample: keys of the episodes whose path (and first value map) are kept for the report.
      on_record: called with each new record (the progress bar).
      done, recorded: the sets a restore fills with the finished job keys and the scenes
        (``_scene_key``) whose scene-level error is on disk: the feed's, so that it skips them.
    """

    def __init__(self, files: RunFiles, keys: Sequence[str], *, checkpoint_every: int = 10,
                 sample: Sequence[str] = (), on_record: Callable[[dict], None] | None = None,
                 done: set[str], recorded: set[str]):
        self.files = files
        self.checkpoint_every = checkpoint_every
        self.sample = set(sample)
        self.on_record = on_record or (lambda record: None)
        self._index = {key: k for k, key in enumerate(keys)}
        self.finished = np.zeros(len(self._index), bool)
        self.written = 0
        self.first_step: float | None = None  # time.time() when the first step returned
        self._done, self._recorded = done, recorded

    def restore(self) -> list[dict]:
        """Pick up the folder's finished episodes (for ``--resume``); returns their records.
        The feed then skips them, and the houses whose scene-level error is on disk."""
        state = self.files.load_state()
        records = self.files.read_records()
        kept = []
        for r in records:
            if r["episode_id"] == "-":  # a house that yielded no episode
                self._recorded.add(_scene_key(r))
                kept.append(r)
                continue
            k = self._index.get(record_key(r))
            if k is None:
                raise ResumeError(f"{self.files.records_path}: episode {record_key(r)} is not "
                                  "one of this run's")
            if not self.finished[k]:
                self.finished[k] = True
                kept.append(r)
        if state is not None and len(state["finished"]) == len(self.finished):
            # a checkpoint can only trail the records (they are written first)
            missing = state["finished"] & ~self.finished
            if missing.any():
                raise ResumeError(f"{self.files.records_path} lacks {int(missing.sum())} "
                                  "episodes its checkpoint has finished")
        self._done.update(key for key, k in self._index.items() if self.finished[k])
        self.written = len(kept)
        return kept

    def is_finished(self, key: str) -> bool:
        k = self._index.get(key)
        return k is not None and bool(self.finished[k])

    def checkpoint(self) -> None:
        self.files.save_state(self.finished, self.written)

    def _write_all(self, records: list[dict]) -> None:
        for record in records:
            self.files.append(record)
            k = self._index.get(record_key(record))
            if k is not None:
                self.finished[k] = True
            self.written += 1
            self.on_record(record)
            if self.written % self.checkpoint_every == 0:
                self.checkpoint()


class Scheduler(RecordBook):
    """Runs the jobs of ``feed`` on ``agent``'s slots, writing to ``files``.

    Args:
      agent: the batched agent.
      feed: the run's jobs, house by house (``eval.run.episode_feed.EpisodeFeed``): ``keys`` lists
        every planned episode, ``next()`` hands out the next job (None when none is left),
        ``take_errors()`` the error records it found, ``done`` the keys it skips, ``recorded``
        the scenes (``_scene_key``) whose scene-level error is on disk.
      files: the run's folder.
      keys: every job key of the run, when the folder holds more than this feed's (a sweep runs
        its groups one after another, each on its own agent and feed, into one folder); default
        ``feed.keys``.
      checkpoint_every, sample, on_record: as ``RecordBook``'s.
      record_decisions: keep every episode's stage decisions in ``decisions/``
        (``eval.agent.decision_records``).
    """

    def __init__(self, agent: BatchAgent, feed, files: RunFiles, *,
                 checkpoint_every: int = 10, sample: Sequence[str] = (),
                 on_record: Callable[[dict], None] | None = None,
                 keys: Sequence[str] | None = None, record_decisions: bool = False):
        super().__init__(files, list(feed.keys if keys is None else keys),
                         checkpoint_every=checkpoint_every, sample=sample, on_record=on_record,
                         done=feed.done, recorded=feed.recorded)
        self.agent, self.feed = agent, feed
        self.record_decisions = record_decisions

    def run(self) -> None:
        """Run every unfinished job. Ctrl-C checkpoints and re-raises, leaving a resumable
        folder."""
        interrupted = CtrlC()
        try:
            while True:
                interrupted.check()
                for slot in self.agent.free_slots():
                    job = self.feed.next()
                    if job is None:
                        break
                    self.agent.start(slot, job, snapshot=job_key(job) in self.sample,
                                     decisions=self.record_decisions)
                self._write_all(self.feed.take_errors())
                if not self.agent.busy and self.feed.exhausted:
                    break
                outcomes = self.agent.step()
                if self.first_step is None:
                    self.first_step = time.time()
                for outcome in outcomes:
                    if outcome.record["error"] is not None:
                        continue
                    if job_key(outcome.job) in self.sample:
                        self.files.save_sample(outcome)
                    if outcome.decisions:
                        self.files.save_decisions(job_key(outcome.job), outcome.decisions)
                self._write_all([tagged(o) for o in outcomes])
        except KeyboardInterrupt:
            self.checkpoint()
            raise
        finally:
            interrupted.restore()
            self.feed.close()
        self.checkpoint()


def tagged(outcome: EpisodeOutcome) -> dict:
    """The outcome's record, with its job's sweep point (``"point"``, first) if it has one."""
    point = getattr(outcome.job, "point", None)
    return outcome.record if point is None else {"point": point, **outcome.record}


class CtrlC:
    """Ctrl-C (SIGINT) as a flag the run checks between steps: a KeyboardInterrupt raised
    inside a garbage-collection callback (JAX registers one) is printed and dropped, and the run
    would go on; a second Ctrl-C raises at once. Left alone where SIGINT is ignored (a background
    job) or outside the main thread."""

    def __init__(self):
        self.pressed = False
        self.previous = None
        if threading.current_thread() is threading.main_thread() \
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self.previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.pressed:
            raise KeyboardInterrupt
        self.pressed = True

    def check(self) -> None:
        if self.pressed:
            raise KeyboardInterrupt

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
