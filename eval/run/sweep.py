"""``mvpnav sweep SPEC.yaml``: many configs on the same episodes, as few batched runs as their
compiled programs allow, with paired intervals.

The SPEC (``eval.run.sweep_spec``) gives the points; points that differ only in planner values
form one group, run by one agent in one batch, the point's ``PlannerParams`` travelling in each
job (``EpisodeJob.params``); other groups run after it, each on its own agent. Every point runs
the episodes ``mvpnav eval`` of the base config would run, with the same per-episode seeds
(common random numbers, so the differences between points are paired): the feed of the base
config hands out each episode once per point of the group, one after another, so the points of
an episode share its resident house. A job carries its point (``SweepJob.point``); its key, which
seeds the episode's reasoning and judge, stays the eval's "scene/episode", so a point with the
base config's values gives the eval's records bit for bit. The scheduler writes every record,
with its ``"point"``, to ``DIR/sweep_episodes.jsonl`` (checkpointed and resumable as an eval's:
keys "point/scene/episode").

After the run (and on ``--resume`` of a finished sweep) the folder gets, from those records:
``points/<name>/episodes.jsonl`` and ``summary.json`` (what ``mvpnav eval`` with the point's
overrides writes in them), ``sweep.json`` and ``sweep.md`` (means with 95% bootstrap intervals
and the paired difference to the first point, ``eval.run.stats``), ``plots/`` (SR and SPL against
each swept key; a heat map of SPL for a two-key grid) and ``best.yaml`` (the best point by SPL,
a config ``mvpnav eval --config`` loads).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from eval.agent import BatchAgent, EpisodeJob
from eval.run.config import (RUN_KEYS_BESIDE_RESULTS, EvalConfig, config_to_dict, planner_params,
                             protocol_of)
from eval.run.episode_feed import EpisodeFeed, ordered_keys
from eval.run.evaluate import MAP_NOTE, backend_notes
from eval.run.output_folder import hold, writing
from eval.run.progress import Progress
from eval.run.report import METRICS, _figure, _md_table, _save, summarize, write_summary
from eval.run.scheduler import ResumeError, RunFiles, Scheduler, _scene_key, record_key
from eval.run.stats import RESAMPLES, compare_runs
from eval.run.sweep_spec import (SHARED_EXCEPT, SweepGroup, SweepPoint, SweepSpec, agent_key,
                                 group_points, load_spec)

__all__ = ["SweepJob", "PointFeed", "GroupRunner", "open_sweep", "run_sweep", "write_outputs",
           "sweep_table", "print_sweep", "RECORDS"]

RECORDS = "sweep_episodes.jsonl"
FINGERPRINT = "sweep_fingerprint"


@dataclasses.dataclass(frozen=True)
class SweepJob(EpisodeJob):
    """An episode job of one sweep point: ``point`` names it (the scheduler's key and the
    record's ``"point"``); ``key`` and ``seed`` are the eval's, ``params`` the point's."""

    point: str = ""


class PointFeed:
    """An ``EpisodeFeed`` whose every job is handed out once per point, one after another.

    Args:
      feed: the base config's feed (its houses, episodes and seeds).
      points: (name, ``PlannerParams``) of the group's points, in order.
      errors: error records of episodes that cannot run (``plan_run``'s), given once per point.

    ``done`` holds the finished "point/scene/episode" keys and ``recorded`` the "point/scene"
    of scene-level errors on disk (the scheduler's ``restore`` fills both); the inner feed skips
    an episode (a house) only when every point has finished it.
    """

    def __init__(self, feed: EpisodeFeed, points: Sequence[tuple[str, object]],
                 errors: Sequence[dict] = ()):
        self.inner = feed
        self.points = list(points)
        self.names = [name for name, _ in self.points]
        self._plan_errors = list(errors)
        episodes = feed.keys + [f"{e['scene_id']}/{e['episode_id']}" for e in errors]
        self.keys = [f"{name}/{key}" for key in episodes for name in self.names]
        self.done: set[str] = set()
        self.recorded: set[str] = set()
        self._queue: list[SweepJob] = []
        self._synced = False

    @property
    def exhausted(self) -> bool:
        return not self._queue and self.inner.exhausted

    def _sync(self) -> None:
        """Tell the inner feed what every point has finished (after a restore)."""
        if self._synced:
            return
        self._synced = True
        self.inner.done |= {k for k in self.inner.keys
                            if all(f"{n}/{k}" in self.done for n in self.names)}
        self.inner.recorded |= {p.name for p in self.inner.plans
                                if all(f"{n}/{p.name}" in self.recorded for n in self.names)}

    def add(self, plans, done: set[str] = frozenset(), recorded: set[str] = frozenset()) -> None:
        """More houses (a Ray worker's feed): ``done`` "point/scene/episode" keys and
        ``recorded`` "point/scene" keys as after a restore; the inner feed skips an episode (a
        house) every point has finished."""
        self.done |= set(done)
        self.recorded |= set(recorded)
        inner_done = {f"{p.name}/{e}" for p in plans for e in p.episode_ids
                      if all(f"{n}/{p.name}/{e}" in self.done for n in self.names)}
        inner_recorded = {p.name for p in plans
                          if all(f"{n}/{p.name}" in self.recorded for n in self.names)}
        self.inner.add(plans, inner_done, inner_recorded)

    def next(self) -> SweepJob | None:
        self._sync()
        while not self._queue:
            job = self.inner.next()
            if job is None:
                return None
            self._queue = [SweepJob(job.key, job.episode, job.scene, job.seed, params, point=name)
                           for name, params in self.points
                           if f"{name}/{job.key}" not in self.done]
        return self._queue.pop(0)

    def take_errors(self) -> list[dict]:
        self._sync()
        found, self._plan_errors = self.inner.take_errors() + self._plan_errors, []
        out = []
        for error in found:
            for name in self.names:
                record = {"point": name, **error}
                if error["episode_id"] == "-":
                    if _scene_key(record) in self.recorded:
                        continue
                    self.recorded.add(_scene_key(record))
                elif record_key(record) in self.done:
                    continue
                out.append(record)
        return out

    def close(self) -> None:
        self.inner.close()


# ---------------------------------------------------------------------------------------------
# The run.

def _fingerprint(cfg: EvalConfig, spec: SweepSpec, keys: Sequence[str]) -> str:
    """What fixes a sweep's results: the base config (less where it is written and its batch
    size), the points and the job list."""
    d = config_to_dict(cfg)
    for key in RUN_KEYS_BESIDE_RESULTS:
        d["run"].pop(key, None)
    what = {"sweep": True, "config": d,
            "points": [[p.name, list(p.overrides)] for p in spec.points], "jobs": list(keys)}
    if spec.kind == "search":  # its points are asked as it goes: the search fixes them
        what["search"] = spec.raw["search"]
    return json.dumps(what, sort_keys=True)


def _describe_group(group: SweepGroup) -> str:
    names = ", ".join(p.name for p in group.points)
    what = (f"{len(group.points)} points on one agent in one batch" if len(group.points) > 1
            else "1 point on its own agent")
    why = ("differs from the base config in " + ", ".join(
        f"{k}={v}" for k, v in group.differs.items()) if group.differs
        else "the base config's agent")
    return f"group {group.index + 1}: {what} ({why}): {names}"


def _took(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes} min {seconds} s" if minutes else f"{seconds} s"


class GroupRunner:
    """Runs groups of points into one sweep folder, keeping what the folder has finished.

    Args:
      cfg: the base config; ``catalog``, ``plans``, ``errors``: its run (``plan_run``'s).
      files: the folder (records ``RECORDS``); ``keys``: every job key the sweep can run.
      on_disk: the records on disk when the sweep started (empty for a fresh sweep).

    The agent is kept from one group to the next while they can share it (``agent_key``: a
    search's rounds) and built again for a group that cannot, one agent alive at a time;
    ``notes`` (the backends, by group index) and ``runs`` (wall time and episodes run, by group
    index) fill as groups run.
    """

    def __init__(self, cfg: EvalConfig, catalog, plans, errors, files: RunFiles,
                 keys: Sequence[str], on_disk: Sequence[dict], *, progress: bool = True,
                 stream=None, log=None):
        stream = sys.stderr if stream is None else stream
        log = sys.stdout if log is None else log
        self.cfg, self.catalog, self.plans, self.errors = cfg, catalog, plans, errors
        self.files, self.keys = files, list(keys)
        self.error_keys = [f"{e['scene_id']}/{e['episode_id']}" for e in errors]
        self.episodes = ordered_keys(plans) + self.error_keys
        self.before = {record_key(r) for r in on_disk}
        self.finished = set(self.before)
        self.recorded = {_scene_key(r) for r in on_disk if r["episode_id"] == "-"}
        self.progress, self.stream, self.log = progress, stream, log
        self.notes: dict[int, dict] = {}
        self.runs: dict[int, dict] = {}
        self._setups: dict[str, dict] = {}
        self._agent_of: tuple[str, BatchAgent] | None = None
        self.executor = None  # the Ray pool, on Ray

    def _setup(self, cfg: EvalConfig) -> dict:
        """The backends and reasoner of ``cfg``'s agent (built once per ``agent_key``):
        ``{"backends": (geometry, segmentation, reasoner), "notes": {...}}``."""
        from perception.backends import make_backends

        from eval.run.config import backend_specs
        from eval.run.evaluate import make_reasoner_from_config

        key = agent_key(cfg)
        if key not in self._setups:
            geometry, segmentation = make_backends(backend_specs(cfg))
            reasoner = make_reasoner_from_config(cfg)
            notes = {**backend_notes(geometry, segmentation, reasoner), "map": MAP_NOTE}
            self._setups[key] = {"backends": (geometry, segmentation, reasoner), "notes": notes}
        return self._setups[key]

    def _agent(self, cfg: EvalConfig) -> BatchAgent:
        from eval.run.evaluate import settings_from_config

        key = agent_key(cfg)
        if self._agent_of is None or self._agent_of[0] != key:
            self._agent_of = None  # the last group's agent goes before the next is built
            self._agent_of = (key, BatchAgent(settings_from_config(cfg),
                                              *self._setup(cfg)["backends"],
                                              self.cfg.run.batch_size))
        return self._agent_of[1]

    def done(self, group: SweepGroup) -> bool:
        """Whether every (point, episode) of ``group`` is on disk (an episode of a house whose
        scene-level error is recorded for the point counts as done)."""
        for p in group.points:
            for plan in self.plans:
                if f"{p.name}/{plan.name}" in self.recorded:
                    continue
                if any(f"{p.name}/{plan.name}/{e}" not in self.finished
                       for e in plan.episode_ids):
                    return False
            if any(f"{p.name}/{k}" not in self.finished for k in self.error_keys):
                return False
        return True

    def run(self, group: SweepGroup, label: str | None = None) -> None:
        """Run ``group``'s unfinished jobs (``label``, when given, heads a line in the log)."""
        run = self.cfg.run
        finished = self.done(group)
        if run.ray is None or finished:  # on Ray the workers build the backends
            self.notes[group.index] = self._setup(group.config)["notes"]
        if finished:
            self.runs[group.index] = {"wall_s": 0.0, "episodes_run": 0}
            return
        started = time.perf_counter()
        names = {p.name for p in group.points}
        points = [(p.name, planner_params(p.config)) for p in group.points]
        if run.ray is None:
            agent = self._agent(group.config)
            inner = EpisodeFeed(self.catalog, self.plans, agent.pool, run.seed,
                                protocol_of(self.cfg), prefetch=run.prefetch)
            feed = PointFeed(inner, points, self.errors)
            scheduler = Scheduler(agent, feed, self.files, checkpoint_every=run.checkpoint_every,
                                  keys=self.keys, record_decisions=run.record_decisions)
            done = feed.done
        else:
            from eval.run.ray_executor import RayScheduler, WorkerRecipe, ray_pool

            self.executor = ray_pool(run)
            scheduler = RayScheduler(
                self.executor, WorkerRecipe(group.config, tuple(points)), self.plans, self.files,
                keys=self.keys, points=[n for n, _ in points],
                plan_errors=[{"point": n, **e} for e in self.errors for n, _ in points],
                checkpoint_every=run.checkpoint_every)
            done = scheduler.done
        scheduler.restore()  # what a resumed folder, or an earlier group, has finished
        if label:
            print(f"{label}: {len(group.points)} point(s) x {len(self.episodes)} episodes",
                  file=self.log)
        self.log.flush()
        group_keys = [f"{n}/{key}" for key in self.episodes for n, _ in points]
        bar = Progress(len(group_keys), stream=self.stream,
                       already_done=len(set(group_keys) & done), disable=not self.progress)
        scheduler.on_record = bar.add
        try:
            scheduler.run()
        finally:
            bar.close()
        if run.ray is not None:
            self.notes[group.index] = {**scheduler.notes, "map": MAP_NOTE}
        now = self.files.read_records()
        ran = sum(1 for r in now if r.get("point") in names and r["episode_id"] != "-"
                  and record_key(r) not in self.finished)
        self.runs[group.index] = {"wall_s": time.perf_counter() - started, "episodes_run": ran}
        self.finished |= {record_key(r) for r in now}
        self.recorded |= {_scene_key(r) for r in now if r["episode_id"] == "-"}

    def summary(self, points: Sequence[SweepPoint], groups: Sequence[SweepGroup], wall: float,
                records: Sequence[dict]) -> dict:
        """The sweep's run figures (``write_outputs``' ``sweep_run``) from its records."""
        ran = sum(self.runs[g.index]["episodes_run"] for g in groups)
        episode = [r for r in records if r["episode_id"] != "-"]
        kept = sum(1 for r in episode if record_key(r) in self.before)
        sweep_run = {"wall_s": wall, "episodes_run": ran, "episodes_kept": kept,
                     "episodes_per_hour": 3600.0 * ran / wall if wall > 0 and ran else None,
                     "houses": len(self.catalog), "groups": [self.runs[g.index] for g in groups],
                     "executor": ({"kind": "local"} if self.executor is None
                                  else self.executor.describe())}
        sweep_run["points"] = {p.name: {
            "episodes_run": sum(1 for r in episode if r.get("point") == p.name
                                and record_key(r) not in self.before),
            "episodes_kept": sum(1 for r in episode if r.get("point") == p.name
                                 and record_key(r) in self.before)}
            for p in points}
        return sweep_run


def open_sweep(cfg: EvalConfig, spec: SweepSpec, keys_of, resume: bool, *, progress=True,
               stream=None, log=None) -> GroupRunner:
    """Plan the base config's run, check and open the folder ``cfg.run.out`` for the sweep
    ``spec`` (``keys_of(episodes)``: every job key it can run) and return its ``GroupRunner``.

    Raises:
      FileExistsError: the folder holds a sweep and ``resume`` is off, or an eval run.
      eval.run.scheduler.ResumeError: ``resume`` on a folder of another run.
    """
    stream = sys.stderr if stream is None else stream
    log = sys.stdout if log is None else log
    from eval.run.evaluate import plan_run

    out = Path(cfg.run.out)
    if not resume and ((out / RECORDS).exists() or (out / FINGERPRINT).exists()):
        raise FileExistsError(f"{out} already holds a sweep ({RECORDS}); pass --resume to "
                              "continue it or choose another --out")
    if (out / "episodes.jsonl").exists():
        raise FileExistsError(f"{out} holds an eval run (episodes.jsonl); choose another --out")
    catalog, plans, errors = plan_run(cfg)
    episodes = ordered_keys(plans) + [f"{e['scene_id']}/{e['episode_id']}" for e in errors]
    keys = keys_of(episodes)
    files = RunFiles(out, _fingerprint(cfg, spec, keys), records=RECORDS)
    _check_fingerprint(files, resume)
    on_disk = files.read_records() if resume else []
    return GroupRunner(cfg, catalog, plans, errors, files, keys, on_disk, progress=progress,
                       stream=stream, log=log)


def run_sweep(cfg: EvalConfig, spec: SweepSpec | str | Path, *, resume: bool = False,
              base_overrides: Sequence[str] = (), config_file: str | Path | None = None,
              progress: bool = True, stream=None, log=None) -> dict:
    """Run (or resume) the sweep ``spec`` over the base config ``cfg`` into ``cfg.run.out``;
    returns the content of ``sweep.json``.

    Args:
      cfg: the base config (its run section says which episodes, seeds and folder).
      spec: a read SPEC, or its file (read and validated against ``cfg`` first); a ``search``
        runs as ``eval.run.sweep_search.run_search``.
      base_overrides, config_file: the ``key=value`` overrides and the config file (None: the
        defaults) that made ``cfg``, recorded in sweep.json.
      progress: a progress bar per group on ``stream``; ``log`` gets the groups and the rate.

    Raises:
      eval.run.config.ConfigError: a bad SPEC (before anything runs).
      eval.run.scheduler.ResumeError: ``resume`` on a folder of another run.
      FileExistsError: the folder holds a sweep and ``resume`` is off.
      eval.run.output_folder.FolderInUse: another run writes into the folder (held, as
        ``run_eval``'s, from the first check to the last table).
    """
    stream = sys.stderr if stream is None else stream
    log = sys.stdout if log is None else log
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec, cfg)
    with hold(cfg.run.out):
        if spec.kind == "search":
            from eval.run.sweep_search import run_search

            return run_search(cfg, spec, resume=resume, base_overrides=base_overrides,
                              config_file=config_file, progress=progress, stream=stream, log=log)
        return _run_grid(cfg, spec, resume, base_overrides, config_file, progress, stream, log)


def _run_grid(cfg: EvalConfig, spec: SweepSpec, resume: bool, base_overrides, config_file,
              progress: bool, stream, log) -> dict:
    """``run_sweep`` of a grid or a list of points, the folder held."""
    started = time.perf_counter()
    groups = group_points(spec.points, cfg)
    print(f"sweep {spec.path}: {len(spec.points)} points in {len(groups)} group(s); points that "
          f"differ only in planner values other than {', '.join(SHARED_EXCEPT)} share an agent "
          "and a batch, the others run one group after another", file=log)
    for group in groups:
        print("  " + _describe_group(group), file=log)
    log.flush()
    runner = open_sweep(cfg, spec, lambda episodes: [f"{p.name}/{key}" for g in groups
                                                     for key in episodes for p in g.points],
                        resume, progress=progress, stream=stream, log=log)
    try:
        for group in groups:
            runner.run(group, f"group {group.index + 1}/{len(groups)}")
    finally:
        runner.files.close()
    records = runner.files.read_records()
    sweep_run = runner.summary(spec.points, groups, time.perf_counter() - started, records)
    result = write_outputs(cfg.run.out, spec, groups, records, runner.notes, sweep_run,
                           base_overrides, config_file)
    print_sweep(result, cfg.run.out, file=log)
    return result


def _check_fingerprint(files: RunFiles, resume: bool) -> None:
    """Refuse to resume a folder of another sweep (another SPEC, base config or episode list):
    the fingerprint is written when a sweep starts, so a kill before its first checkpoint is
    caught too; the checkpoint's is checked as well. A fresh sweep writes it."""
    path = files.out / FINGERPRINT
    if not resume or not path.exists():
        _write_text(path, files.fingerprint + "\n")
    elif path.read_text().strip() != files.fingerprint:
        raise ResumeError(f"{files.out} holds another run (fingerprint "
                          f"{path.read_text().strip()}, this run {files.fingerprint}): a "
                          "different SPEC, config or episode list")
    if resume:
        files.load_state()  # a foreign checkpoint raises


# ---------------------------------------------------------------------------------------------
# Outputs.

def _write_text(path: Path, text: str) -> None:
    """Write ``text`` whole (a temporary file renamed over ``path``); a failed write raises
    ``WriteFailed`` naming ``path``."""
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)


def _get(cfg, key: str):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def write_outputs(out: str | Path, spec: SweepSpec, groups: Sequence[SweepGroup],
                  records: Sequence[dict], notes: dict, sweep_run: dict,
                  base_overrides: Sequence[str] = (), config_file=None,
                  extra: dict | None = None, plotter=None) -> dict:
    """Write every point's folder, ``sweep.json``, ``sweep.md``, ``plots/`` and ``best.yaml``
    from the sweep's records; returns the content of ``sweep.json``.

    The best point is the one with the highest SPL, or for a search its objective's best (the
    first of a tie); ``extra`` joins sweep.json (a search's study), ``plotter(folder, spec,
    rows)`` draws the plots (default ``write_plots``)."""
    out = Path(out)
    group_of = {p.name: g for g in groups for p in g.points}
    by_point: dict[str, list[dict]] = {p.name: [] for p in spec.points}
    for r in records:
        if r.get("point") in by_point:
            by_point[r["point"]].append({k: v for k, v in r.items() if k != "point"})
    for p in spec.points:
        folder = out / "points" / p.name
        cfg = _point_config(p.config, folder)
        _write_text(folder / "episodes.jsonl",
                    "".join(json.dumps(r, allow_nan=False) + "\n" for r in by_point[p.name]))
        summary = summarize(by_point[p.name], protocol_of(cfg).as_dict(), config_to_dict(cfg),
                            notes.get(group_of[p.name].index, {}))
        g = group_of[p.name]
        group_run = sweep_run["groups"][g.index]
        summary["run"] = {
            "sweep": str(out), "point": p.name, "overrides": list(p.overrides),
            "group": g.index + 1, "group_points": [q.name for q in g.points],
            "wall_s": group_run["wall_s"], **sweep_run["points"][p.name],
            # the group's rate, every point of it together (the points share the batch)
            "episodes_per_hour": (3600.0 * group_run["episodes_run"] / group_run["wall_s"]
                                  if group_run["episodes_run"] and group_run["wall_s"] > 0
                                  else None),
            "houses": sweep_run["houses"],
        }
        write_summary(folder, summary)
    stats = compare_runs(by_point)
    first = spec.points[0].name
    rows = []
    for p in spec.points:
        s = stats[p.name]
        rows.append({"name": p.name, "overrides": list(p.overrides),
                     "group": group_of[p.name].index + 1, "episodes": s["episodes"],
                     "errors": sum(1 for r in by_point[p.name] if r.get("error") is not None),
                     **{m: s[m] for m in METRICS}, "ci95": s["ci95"],
                     "vs_first": {m: {"diff": d["diff"], "ci95": d["ci95"], "episodes": d["n"],
                                      "left_out": d["left_out"]}
                                  for m, d in s["vs_first"].items()}})
    metric = spec.search.objective if spec.search else "spl"
    sign = -1.0 if spec.search and spec.search.direction == "minimize" else 1.0
    scored = [r for r in rows if r[metric] is not None]
    best = max(scored, key=lambda r: sign * r[metric]) if scored else None  # max: first of a tie
    result = {
        "spec": {"path": spec.path, "kind": spec.kind, "keys": list(spec.keys), **spec.raw},
        "config_file": None if config_file is None else str(config_file),
        "base_overrides": list(base_overrides),
        "groups": [{"group": g.index + 1, "points": [p.name for p in g.points],
                    "differs": g.differs, **sweep_run["groups"][g.index]} for g in groups],
        "points": rows,
        "first": first,
        "best": best["name"] if best else None,
        "best_by": metric,
        "intervals": {"level": 0.95, "method": "percentile bootstrap over episodes, paired by "
                      "episode key", "resamples": RESAMPLES},
        "run": {k: v for k, v in sweep_run.items() if k not in ("groups", "points")},
        **(extra or {}),
    }
    plots = (plotter or write_plots)(out / "plots", spec, rows)
    if best is not None:
        point = next(p for p in spec.points if p.name == best["name"])
        write_best(out / "best.yaml", point, out / "best", _LABEL[metric].split(" (")[0])
    _write_text(out / "sweep.json", json.dumps(result, indent=2, allow_nan=False) + "\n")
    _write_text(out / "sweep.md", sweep_table(result, {k: str(Path(v).relative_to(out))
                                                       for k, v in plots.items()}) + "\n")
    return result


def _point_config(cfg: EvalConfig, folder: Path) -> EvalConfig:
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(folder)))


def write_best(path: Path, point, out: Path, by: str = "SPL") -> Path:
    """``point``'s whole config as a YAML file ``load_config`` reads (its ``run.out``: ``out``);
    ``by`` names the metric it was best by."""
    cfg = _point_config(point.config, out)
    header = (f"# The best point of a sweep by {by}: {point.name}\n"
              f"# overrides of the base config: {' '.join(point.overrides) or '(none)'}\n"
              f"# run it: mvpnav eval --config {path}\n")
    _write_text(path, header + yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    return path


def _pct(v) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"


def _fmt(v: float, scale: float, signed: bool = False) -> str:
    """Percent (``scale`` 100) to one decimal, metres (``scale`` 1) to two."""
    digits = 1 if scale != 1.0 else 2
    return f"{scale * v:{'+' if signed else ''}.{digits}f}"


def _with_ci(v, ci, scale: float, signed: bool = False) -> str:
    """``12.5 [8.0, 17.0]``; "-" for no value."""
    if v is None:
        return "-"
    text = _fmt(v, scale, signed)
    return text if ci is None else f"{text} [{_fmt(ci[0], scale)}, {_fmt(ci[1], scale)}]"


_SCALE = {"success": 100.0, "spl": 100.0, "soft_spl": 100.0, "distance_to_goal": 1.0}
_LABEL = {"success": "SR (%)", "spl": "SPL (%)", "soft_spl": "Soft-SPL (%)",
          "distance_to_goal": "DTG (m)"}


def sweep_table(result: dict, plots: dict | None = None) -> str:
    """``sweep.md``: the groups, one row per point (means with 95% intervals, the paired
    difference of SR and SPL to the first point), the best point, the plots and the rate."""
    rows = result["points"]
    first = result["first"]
    n = max((r["episodes"] for r in rows), default=0)
    parts = [f"# MVP-Nav sweep: {result['spec']['path']}",
             f"{len(rows)} points on the same episodes ({n} per point, the same seeds). Means "
             f"with 95% bootstrap intervals ({result['intervals']['resamples']} resamples of "
             f"the episodes); Δ: the point minus the first point ({first}), paired by episode, "
             "over the episodes both ran without error."]
    if result["base_overrides"]:
        parts.append("Base config overrides: `" + " ".join(result["base_overrides"]) + "`")
    search = result.get("search")
    if search:
        told = sum(1 for t in search["history"] if t["state"] == "COMPLETE")
        parts.append(f"An optuna study ({search['sampler']}) of {len(search['history'])} of "
                     f"{search['trials']} trials, {search['batch']} asked at a time, "
                     f"{search['direction']} {_LABEL[search['objective']].split(' (')[0]} "
                     f"({told} told, {len(search['history']) - told} failed); the study is "
                     f"`{search['study']}`"
                     + (f"; {search['base_config_trial']} is the base config's values."
                        if search["base_config_trial"] else "."))
    parts.append("## Groups")
    lines = []
    for g in result["groups"]:
        why = ("differs from the base config in " + ", ".join(
            f"`{k}={v}`" for k, v in g["differs"].items())) if g["differs"] else "base config"
        share = "one agent, one batch" if len(g["points"]) > 1 else "its own agent"
        lines.append(f"- group {g['group']} ({share}; {why}): " + ", ".join(g["points"]))
    parts.append("\n".join(lines))
    header = ["point"] + [_LABEL[m] for m in METRICS] + ["episodes", "ΔSR (%)", "ΔSPL (%)"]
    table = []
    for r in rows:
        cells = [f"**{r['name']}**" if r["name"] == result["best"] else r["name"]]
        cells += [_with_ci(r[m], r["ci95"].get(m), _SCALE[m]) for m in METRICS]
        cells.append(str(r["episodes"]) + (f" ({r['errors']} errors)" if r["errors"] else ""))
        for m in ("success", "spl"):
            d = r["vs_first"].get(m)
            cells.append("-" if d is None else _with_ci(d["diff"], d["ci95"], _SCALE[m], True)
                         + (f" ({d['left_out']} left out)" if d["left_out"] else ""))
        table.append(cells)
    parts += ["## Results", _md_table(header, table)]
    if result["best"]:
        by = _LABEL[result.get("best_by", "spl")].split(" (")[0]
        parts.append(f"Best by {by}: **{result['best']}**, written as `best.yaml` "
                     "(`mvpnav eval --config best.yaml` runs it).")
    if plots:
        parts.append("## Plots")
        parts += [f"![{caption}]({file})" for caption, file in plots.items()]
    parts.append(f"_{_rate_line(result)}_")
    return "\n\n".join(parts)


def _rate_line(result: dict) -> str:
    run = result["run"]
    line = f"{run['episodes_run']} episodes in {_took(run['wall_s'])}"
    if run["episodes_per_hour"]:
        line += f" ({run['episodes_per_hour']:.0f} episodes per hour over the whole sweep)"
    if run["episodes_kept"]:
        line += f", {run['episodes_kept']} kept from before"
    return line


def print_sweep(result: dict, out: str | Path, file=None) -> None:
    """The table's rows in short, then the sweep's time and rate (episodes per hour over the
    whole sweep, to compare with ``mvpnav eval``) and where its table is."""
    file = sys.stdout if file is None else file
    for r in result["points"]:
        d = r["vs_first"].get("spl")
        diff = "" if d is None or d["diff"] is None else (
            f"  ΔSPL {100 * d['diff']:+.1f} [{100 * d['ci95'][0]:.1f}, {100 * d['ci95'][1]:.1f}]")
        print(f"  {r['name']}: SR {_pct(r['success'])}%  SPL {_pct(r['spl'])}%  "
              f"({r['episodes']} episodes){diff}", file=file)
    if result.get("search") and result["best"]:
        best = next(r for r in result["points"] if r["name"] == result["best"])
        print(f"  best by {result['best_by']}: {best['name']} ({' '.join(best['overrides'])})",
              file=file)
    print(f"{_rate_line(result)}; table: {Path(out) / 'sweep.md'}", file=file)


# ---------------------------------------------------------------------------------------------
# Plots.

def _axis_values(values: list) -> tuple[list, bool]:
    """The distinct values of a key in plotting order, and whether they are numbers."""
    distinct = list(dict.fromkeys(json.dumps(v) for v in values))
    parsed = [json.loads(v) for v in distinct]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in parsed)
    return (sorted(parsed) if numeric else parsed), numeric


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def write_plots(folder: Path, spec: SweepSpec, rows: Sequence[dict]) -> dict:
    """SR and SPL against each swept key (a line per combination of the other keys' values);
    for a two-key grid a heat map of SPL. Returns caption -> file."""
    values = {p.name: {k: _plain(_get(p.config, k)) for k in spec.keys} for p in spec.points}
    plots = {}
    for key in spec.keys:
        axis, numeric = _axis_values([values[r["name"]][key] for r in rows])
        where = {json.dumps(v): k for k, v in enumerate(axis)}
        lines: dict[str, list[dict]] = {}
        for r in rows:
            others = ", ".join(f"{k.rsplit('.', 1)[-1]}={values[r['name']][k]}"
                               for k in spec.keys if k != key)
            lines.setdefault(others, []).append(r)
        fig = _figure(10.0, 4.0)
        for n, metric in enumerate(("success", "spl")):
            ax = fig.add_subplot(1, 2, n + 1)
            for label, members in lines.items():
                members = [r for r in members if r[metric] is not None]
                if not members:
                    continue
                members.sort(key=lambda r: where[json.dumps(values[r["name"]][key])])
                x = [axis[where[json.dumps(values[r["name"]][key])]] if numeric
                     else where[json.dumps(values[r["name"]][key])] for r in members]
                y = np.array([100.0 * r[metric] for r in members])
                ci = np.array([[100.0 * c for c in r["ci95"][metric]] for r in members])
                ax.errorbar(x, y, yerr=np.abs(np.stack([y - ci[:, 0], ci[:, 1] - y])),
                            marker="o", capsize=3, label=label or None)
            if not numeric:
                ax.set_xticks(range(len(axis)), [str(v) for v in axis])
            ax.set_xlabel(key)
            ax.set_ylabel(f"{'SR' if metric == 'success' else 'SPL'} (%)")
            ax.set_ylim(0, 100)
            if len(lines) > 1:
                ax.legend(fontsize=7)
        fig.suptitle(f"SR and SPL against {key} (95% intervals)")
        fig.tight_layout()
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
        plots[f"SR and SPL against {key}"] = _save(fig, folder / f"{safe}.png")
    if spec.kind == "grid" and len(spec.keys) == 2:
        plots["SPL heat map"] = _heatmap(folder / "spl_heatmap.png", spec, rows, values)
    return plots


def _heatmap(path: Path, spec: SweepSpec, rows, values) -> Path:
    k0, k1 = spec.keys
    a0, _ = _axis_values([values[r["name"]][k0] for r in rows])
    a1, _ = _axis_values([values[r["name"]][k1] for r in rows])
    i0 = {json.dumps(v): k for k, v in enumerate(a0)}
    i1 = {json.dumps(v): k for k, v in enumerate(a1)}
    grid = np.full((len(a0), len(a1)), np.nan)
    for r in rows:
        if r["spl"] is not None:
            grid[i0[json.dumps(values[r["name"]][k0])], i1[json.dumps(values[r["name"]][k1])]] = \
                100.0 * r["spl"]
    fig = _figure(1.2 * len(a1) + 3.0, 0.8 * len(a0) + 2.0)
    ax = fig.add_subplot(1, 1, 1)
    top = float(np.nanmax(grid)) if np.isfinite(grid).any() else 0.0
    image = ax.imshow(grid, cmap="viridis", vmin=0.0, vmax=max(top, 1.0), aspect="auto")
    for i in range(len(a0)):
        for j in range(len(a1)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.1f}", ha="center", va="center", color="white",
                        fontsize=9)
    ax.set_xticks(range(len(a1)), [str(v) for v in a1])
    ax.set_yticks(range(len(a0)), [str(v) for v in a0])
    ax.set_xlabel(k1)
    ax.set_ylabel(k0)
    ax.set_title("SPL (%)")
    fig.colorbar(image, ax=ax)
    fig.tight_layout()
    return _save(fig, path)

