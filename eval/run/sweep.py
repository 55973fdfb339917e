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
from eval.run.config import EvalConfig, config_to_dict, planner_params, protocol_of
from eval.run.episode_feed import EpisodeFeed, ordered_keys
from eval.run.progress import Progress
from eval.run.report import METRICS, _figure, _md_table, _save, summarize, write_summary
from eval.run.scheduler import ResumeError, RunFiles, Scheduler, _scene_key, record_key
from eval.run.stats import RESAMPLES, compare_runs
from eval.run.sweep_spec import SHARED_EXCEPT, SweepGroup, SweepSpec, group_points, load_spec

__all__ = ["SweepJob", "PointFeed", "run_sweep", "write_outputs", "sweep_table", "print_sweep",
           "RECORDS"]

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
    for key in ("out", "batch_size", "checkpoint_every", "prefetch"):
        d["run"].pop(key, None)
    return json.dumps({"sweep": True, "config": d,
                       "points": [[p.name, list(p.overrides)] for p in spec.points],
                       "jobs": list(keys)}, sort_keys=True)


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


def run_sweep(cfg: EvalConfig, spec: SweepSpec | str | Path, *, resume: bool = False,
              base_overrides: Sequence[str] = (), config_file: str | Path | None = None,
              progress: bool = True, stream=sys.stderr, log=sys.stdout) -> dict:
    """Run (or resume) the sweep ``spec`` over the base config ``cfg`` into ``cfg.run.out``;
    returns the content of ``sweep.json``.

    Args:
      cfg: the base config (its run section says which episodes, seeds and folder).
      spec: a read SPEC, or its file (read and validated against ``cfg`` first).
      base_overrides, config_file: the ``key=value`` overrides and the config file (None: the
        defaults) that made ``cfg``, recorded in sweep.json.
      progress: a progress bar per group on ``stream``; ``log`` gets the groups and the rate.

    Raises:
      eval.run.config.ConfigError: a bad SPEC (before anything runs).
      eval.run.scheduler.ResumeError: ``resume`` on a folder of another run.
      FileExistsError: the folder holds a sweep and ``resume`` is off.
    """
    from perception.backends import make_backends

    from eval.run.config import backend_specs
    from eval.run.evaluate import make_reasoner_from_config, plan_run, settings_from_config

    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec, cfg)
    out = Path(cfg.run.out)
    if not resume and (out / RECORDS).exists():
        raise FileExistsError(f"{out} already holds a sweep ({RECORDS}); pass --resume to "
                              "continue it or choose another --out")
    if (out / "episodes.jsonl").exists():
        raise FileExistsError(f"{out} holds an eval run (episodes.jsonl); choose another --out")
    run = cfg.run
    started = time.perf_counter()
    groups = group_points(spec, cfg)
    print(f"sweep {spec.path}: {len(spec.points)} points in {len(groups)} group(s); points that "
          f"differ only in planner values other than {', '.join(SHARED_EXCEPT)} share an agent "
          "and a batch, the others run one group after another", file=log)
    for group in groups:
        print("  " + _describe_group(group), file=log)
    log.flush()
    catalog, plans, errors = plan_run(cfg)
    error_keys = [f"{e['scene_id']}/{e['episode_id']}" for e in errors]
    episodes = ordered_keys(plans) + error_keys
    keys = [f"{p.name}/{key}" for g in groups for key in episodes for p in g.points]
    files = RunFiles(out, _fingerprint(cfg, spec, keys), records=RECORDS)
    _check_fingerprint(files, resume)
    on_disk = files.read_records() if resume else []
    before = {record_key(r) for r in on_disk}
    finished = set(before)
    recorded = {_scene_key(r) for r in on_disk if r["episode_id"] == "-"}
    notes, group_runs = {}, {}
    try:
        for group in groups:
            geometry, segmentation = make_backends(backend_specs(group.config))
            reasoner = make_reasoner_from_config(group.config)
            notes[group.index] = {
                "geometry": geometry.description, "segmentation": segmentation.description,
                "reasoning": getattr(reasoner, "description", reasoner.name),
                "map": "each episode's map spans its scene's raster grid (the house's bounding "
                       "box, not its contents)"}
            if _group_done(group, plans, error_keys, finished, recorded):
                group_runs[group.index] = {"wall_s": 0.0, "episodes_run": 0}
                continue
            group_started = time.perf_counter()
            names = {p.name for p in group.points}
            agent = BatchAgent(settings_from_config(group.config), geometry, segmentation,
                               reasoner, run.batch_size)
            inner = EpisodeFeed(catalog, plans, agent.pool, run.seed, protocol_of(cfg),
                                prefetch=run.prefetch)
            feed = PointFeed(inner, [(p.name, planner_params(p.config)) for p in group.points],
                             errors)
            scheduler = Scheduler(agent, feed, files, checkpoint_every=run.checkpoint_every,
                                  keys=keys)
            if resume or group.index > 0:
                scheduler.restore()
            print(f"group {group.index + 1}/{len(groups)}: {len(group.points)} point(s) x "
                  f"{len(episodes)} episodes", file=log)
            log.flush()
            bar = Progress(len(feed.keys), stream=stream,
                           already_done=len(set(feed.keys) & feed.done), disable=not progress)
            scheduler.on_record = bar.add
            try:
                scheduler.run()
            finally:
                bar.close()
            now = files.read_records()
            ran = sum(1 for r in now if r.get("point") in names and r["episode_id"] != "-"
                      and record_key(r) not in finished)
            group_runs[group.index] = {"wall_s": time.perf_counter() - group_started,
                                       "episodes_run": ran}
            finished |= {record_key(r) for r in now}
    finally:
        files.close()
    wall = time.perf_counter() - started
    records = files.read_records()
    ran = sum(g["episodes_run"] for g in group_runs.values())
    kept = sum(1 for r in records if record_key(r) in before and r["episode_id"] != "-")
    sweep_run = {"wall_s": wall, "episodes_run": ran, "episodes_kept": kept,
                 "episodes_per_hour": 3600.0 * ran / wall if wall > 0 and ran else None,
                 "houses": len(catalog), "groups": [group_runs[g.index] for g in groups]}
    sweep_run["points"] = {p.name: {
        "episodes_run": sum(1 for r in records if r.get("point") == p.name
                            and r["episode_id"] != "-" and record_key(r) not in before),
        "episodes_kept": sum(1 for r in records if r.get("point") == p.name
                             and r["episode_id"] != "-" and record_key(r) in before)}
        for p in spec.points}
    result = write_outputs(out, spec, groups, records, notes, sweep_run, base_overrides,
                           config_file)
    print_sweep(result, out, file=log)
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


def _group_done(group: SweepGroup, plans, error_keys, finished: set, recorded: set) -> bool:
    """Whether every (point, episode) of ``group`` is on disk (an episode of a house whose
    scene-level error is recorded for the point counts as done)."""
    for p in group.points:
        for plan in plans:
            if f"{p.name}/{plan.name}" in recorded:
                continue
            if any(f"{p.name}/{plan.name}/{e}" not in finished for e in plan.episode_ids):
                return False
        if any(f"{p.name}/{k}" not in finished for k in error_keys):
            return False
    return True


# ---------------------------------------------------------------------------------------------
# Outputs.

def _write_text(path: Path, text: str) -> None:
    """Write ``text`` whole (a temporary file renamed over ``path``)."""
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
                  base_overrides: Sequence[str] = (), config_file=None) -> dict:
    """Write every point's folder, ``sweep.json``, ``sweep.md``, ``plots/`` and ``best.yaml``
    from the sweep's records; returns the content of ``sweep.json``."""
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
    scored = [r for r in rows if r["spl"] is not None]
    best = max(scored, key=lambda r: r["spl"]) if scored else None  # max: the first of a tie
    result = {
        "spec": {"path": spec.path, "kind": spec.kind, "keys": list(spec.keys), **spec.raw},
        "config_file": None if config_file is None else str(config_file),
        "base_overrides": list(base_overrides),
        "groups": [{"group": g.index + 1, "points": [p.name for p in g.points],
                    "differs": g.differs, **sweep_run["groups"][g.index]} for g in groups],
        "points": rows,
        "first": first,
        "best": best["name"] if best else None,
        "intervals": {"level": 0.95, "method": "percentile bootstrap over episodes, paired by "
                      "episode key", "resamples": RESAMPLES},
        "run": {k: v for k, v in sweep_run.items() if k not in ("groups", "points")},
    }
    plots = write_plots(out / "plots", spec, rows)
    if best is not None:
        point = next(p for p in spec.points if p.name == best["name"])
        write_best(out / "best.yaml", point, out / "best")
    _write_text(out / "sweep.json", json.dumps(result, indent=2, allow_nan=False) + "\n")
    _write_text(out / "sweep.md", sweep_table(result, {k: str(Path(v).relative_to(out))
                                                       for k, v in plots.items()}) + "\n")
    return result


def _point_config(cfg: EvalConfig, folder: Path) -> EvalConfig:
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(folder)))


def write_best(path: Path, point, out: Path) -> Path:
    """``point``'s whole config as a YAML file ``load_config`` reads (its ``run.out``: ``out``)."""
    cfg = _point_config(point.config, out)
    header = (f"# The best point of a sweep by SPL: {point.name}\n"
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
        parts.append(f"Best by SPL: **{result['best']}**, written as `best.yaml` "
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


def print_sweep(result: dict, out: str | Path, file=sys.stdout) -> None:
    """The table's rows in short, then the sweep's time and rate (episodes per hour over the
    whole sweep, to compare with ``mvpnav eval``) and where its table is."""
    for r in result["points"]:
        d = r["vs_first"].get("spl")
        diff = "" if d is None or d["diff"] is None else (
            f"  ΔSPL {100 * d['diff']:+.1f} [{100 * d['ci95'][0]:.1f}, {100 * d['ci95'][1]:.1f}]")
        print(f"  {r['name']}: SR {_pct(r['success'])}%  SPL {_pct(r['spl'])}%  "
              f"({r['episodes']} episodes){diff}", file=file)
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

