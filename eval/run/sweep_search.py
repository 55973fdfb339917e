"""``mvpnav sweep`` of a ``search:`` SPEC: an optuna study whose trials run as sweep points.

The study (optuna's ask-and-tell interface, its TPE sampler) lives in ``DIR/study.db``, an SQLite
file (optuna's RDB storage). The search runs in rounds: it asks for ``batch`` trials at a time
(default the run's batch size, so the trials of a round fill the agent's slots: each episode is
handed out to every trial of the round one after another, and the round's trials share its
resident house), runs them on the base config's episodes with the same seeds as every other
trial (common random numbers), then tells the study each trial's objective: the mean of its
metric over its episodes without error. A trial none of whose episodes ran is told as failed.
Trials are named ``trial-0000`` on, by optuna's trial number; the first is the base config's
values when they lie in the space (``study.enqueue_trial``), so the paired differences are
against the base config. Trials that differ in keys that set up the agent (anything but planner
values) run as groups one after another within their round, as a grid's points do.

The sampler is made again for each round, seeded with the SPEC's seed and the number of trials
asked so far, so what a round asks depends only on the study's stored history: a search killed
and resumed (``--resume``) runs the unfinished trials of its round (the episodes on disk are
kept), tells them, and goes on asking what an uninterrupted search would have asked.

The outputs are a sweep's (``eval.run.sweep.write_outputs``), with the trials as points, the best
by the objective, and in ``sweep.json`` a ``search`` entry: the objective, its direction, the
budget, the sampler, the study's file and every trial's value and state. The plots are the
objective against each searched key (one point per trial, with its 95% interval) and against the
trial number, with the best so far.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from eval.run.config import EvalConfig
from eval.run.report import _figure, _save
from eval.run.stats import episode_values
from eval.run.sweep import _describe_group, _get, open_sweep, print_sweep, write_outputs
from eval.run.sweep_spec import (SearchRange, SearchSpace, SweepGroup, SweepPoint, SweepSpec,
                                 group_points, make_point)

__all__ = ["STUDY", "trial_name", "distributions", "base_params", "open_study", "ask_round",
           "run_search", "search_plots"]

STUDY = "study.db"
STUDY_NAME = "mvpnav-sweep"


def trial_name(number: int) -> str:
    return f"trial-{number:04d}"


def distributions(space: dict[str, SearchRange]) -> dict:
    """optuna distributions of the searched keys."""
    from optuna.distributions import (CategoricalDistribution, FloatDistribution,
                                      IntDistribution)

    out = {}
    for key, r in space.items():
        if r.choices is not None:
            out[key] = CategoricalDistribution(list(r.choices))
        elif r.is_int:
            out[key] = IntDistribution(r.low, r.high, log=r.log, step=r.step or 1)
        else:
            out[key] = FloatDistribution(float(r.low), float(r.high), log=r.log,
                                         step=None if r.step is None else float(r.step))
    return out


def base_params(space: dict[str, SearchRange], base: EvalConfig) -> dict | None:
    """The base config's values of the searched keys, or None when one lies outside its range
    (or off its step, or among no choice)."""
    params = {}
    for key, r in space.items():
        value = _get(base, key)
        if r.choices is not None:
            if value not in r.choices:
                return None
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return None
            if not r.low <= value <= r.high:
                return None
            if r.step is not None and not math.isclose((value - r.low) / r.step,
                                                       round((value - r.low) / r.step)):
                return None
            if r.is_int:
                if value != int(value):
                    return None
                value = int(value)
        params[key] = value
    return params


def _sampler(search: SearchSpace, asked: int):
    import optuna

    # constant_liar: a trial asked while others of its round run is steered away from them
    return optuna.samplers.TPESampler(seed=search.seed * 1_000_003 + asked, constant_liar=True)


def open_study(path: Path | None, search: SearchSpace, base: EvalConfig, resume: bool):
    """The search's study in the SQLite file ``path`` (None: in memory), opened again when
    ``resume`` finds it, else new, with the base config's values enqueued as its first trial
    when they lie in the space."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = None if path is None else f"sqlite:///{Path(path).absolute()}"
    fresh = path is None or not (resume and Path(path).exists())
    study = optuna.create_study(storage=storage, study_name=STUDY_NAME, sampler=_sampler(search, 0),
                                direction=search.direction, load_if_exists=not fresh)
    if fresh:
        params = base_params(search.space, base)
        if params is not None:
            study.enqueue_trial(params, user_attrs={"base_config": True})
    return study


def ask_round(study, search: SearchSpace, space: dict, batch: int):
    """The next round's trials: ``(round number, trial numbers)``, or None when the budget is
    spent and every trial told. A round the study holds running trials of (a search killed in
    it) is finished first, topped up to ``batch``; new trials are asked with a sampler seeded by
    the trials asked before, so the same history asks the same trials."""
    from optuna.trial import TrialState

    trials = [t for t in study.get_trials(deepcopy=False) if t.state != TrialState.WAITING]
    running = [t for t in trials if t.state == TrialState.RUNNING]
    if not running and len(trials) >= search.trials:
        return None
    round_no = (min(t.user_attrs.get("round", 1) for t in running) if running
                else 1 + max((t.user_attrs.get("round", 0) for t in trials), default=0))
    numbers = [t.number for t in running]
    study.sampler = _sampler(search, len(trials))
    asked = len(trials)
    while len(numbers) < batch and asked < search.trials:
        trial = study.ask(space)
        trial.set_user_attr("round", round_no)
        numbers.append(trial.number)
        asked += 1
    return round_no, sorted(numbers)


def _objective(records: Sequence[dict], metric: str) -> float | None:
    values = list(episode_values(records, metric).values())
    return math.fsum(values) / len(values) if values else None


def run_search(cfg: EvalConfig, spec: SweepSpec, *, resume: bool = False,
               base_overrides: Sequence[str] = (), config_file=None, progress: bool = True,
               stream=None, log=None) -> dict:
    """Run (or resume) the search ``spec`` over the base config ``cfg`` into ``cfg.run.out``;
    returns the content of ``sweep.json`` (arguments and errors as ``run_sweep``'s)."""
    stream = sys.stderr if stream is None else stream
    log = sys.stdout if log is None else log
    import optuna
    from optuna.trial import TrialState

    search = spec.search
    batch = search.batch or cfg.run.batch_size
    out = Path(cfg.run.out)
    started = time.perf_counter()
    print(f"sweep {spec.path}: an optuna study (TPE sampler, seed {search.seed}) of "
          f"{search.trials} trials over {', '.join(spec.keys)}, {search.direction} "
          f"{search.objective}, {batch} trials asked at a time; study: {out / STUDY}", file=log)
    log.flush()
    runner = open_sweep(cfg, spec, lambda episodes: [f"{trial_name(t)}/{key}"
                                                     for t in range(search.trials)
                                                     for key in episodes],
                        resume, progress=progress, stream=stream, log=log)
    study = open_study(out / STUDY, search, cfg, resume)
    space = distributions(search.space)
    points: dict[int, SweepPoint] = {}
    groups: list[SweepGroup] = []
    try:
        while True:
            asked = ask_round(study, search, space, batch)
            if asked is None:
                break
            round_no, numbers = asked
            by_number = {t.number: t for t in study.get_trials(deepcopy=False)}
            round_points = [make_point(trial_name(n), dict(by_number[n].params), cfg)
                            for n in numbers]
            points.update(zip(numbers, round_points))
            for group in group_points(round_points, cfg, first=len(groups)):
                print(f"round {round_no}, " + _describe_group(group), file=log)
                runner.run(group)
                groups.append(group)
            done = runner.files.read_records()
            for n, point in zip(numbers, round_points):
                value = _objective([r for r in done if r.get("point") == point.name],
                                   search.objective)
                if value is None:
                    study.tell(n, state=TrialState.FAIL)
                else:
                    study.tell(n, value)
        # every finished trial, in trial order; those of earlier processes' rounds are on disk
        finished = [t for t in study.get_trials(deepcopy=False)
                    if t.state in (TrialState.COMPLETE, TrialState.FAIL)]
        earlier: dict[int, list[SweepPoint]] = {}
        for t in finished:
            if t.number not in points:
                points[t.number] = make_point(trial_name(t.number), dict(t.params), cfg)
                earlier.setdefault(t.user_attrs.get("round", 0), []).append(points[t.number])
        for _, members in sorted(earlier.items()):
            for group in group_points(members, cfg, first=len(groups)):
                runner.run(group)  # runs nothing: it notes the group's backends
                groups.append(group)
    finally:
        runner.files.close()
    # the report lists the groups in trial order, numbered again
    groups.sort(key=lambda g: g.points[0].name)
    runner.runs = {k: runner.runs[g.index] for k, g in enumerate(groups)}
    runner.notes = {k: runner.notes[g.index] for k, g in enumerate(groups)}
    groups = [dataclasses.replace(g, index=k) for k, g in enumerate(groups)]
    ordered = [points[t.number] for t in finished]
    points_spec = SweepSpec(spec.path, spec.kind, spec.keys, tuple(ordered), spec.raw, search)
    records = runner.files.read_records()
    sweep_run = runner.summary(ordered, groups, time.perf_counter() - started, records)
    extra = {"search": {
        "objective": search.objective, "direction": search.direction, "trials": search.trials,
        "batch": batch, "sampler": f"optuna {optuna.__version__} TPESampler (constant_liar), "
                                   f"seed {search.seed}, made again each round",
        "study": STUDY, "study_name": STUDY_NAME, "base_config_trial":
            trial_name(finished[0].number) if finished
            and finished[0].user_attrs.get("base_config") else None,
        "history": [{"trial": trial_name(t.number), "state": t.state.name, "value": t.value,
                     "params": dict(t.params)} for t in finished]}}
    result = write_outputs(out, points_spec, groups, records, runner.notes, sweep_run,
                           base_overrides, config_file, extra=extra, plotter=search_plots)
    print_sweep(result, out, file=log)
    return result


def search_plots(folder: Path, spec: SweepSpec, rows: Sequence[dict]) -> dict:
    """The objective against each searched key (a point per trial with its 95% interval; a
    categorical key's choices spread on the axis) and against the trial number, with the best
    so far. Returns caption -> file."""
    search = spec.search
    metric = search.objective
    scale = 1.0 if metric == "distance_to_goal" else 100.0
    label = {"success": "SR (%)", "spl": "SPL (%)", "soft_spl": "Soft-SPL (%)",
             "distance_to_goal": "DTG (m)"}[metric]
    scored = [r for r in rows if r[metric] is not None]
    by_name = {p.name: p for p in spec.points}
    plots = {}
    for key, r in search.space.items():
        fig = _figure(5.0, 4.0)
        ax = fig.add_subplot(1, 1, 1)
        raw = [_get(by_name[row["name"]].config, key) for row in scored]
        if r.choices is not None:
            where = {json.dumps(c): k for k, c in enumerate(r.choices)}
            x = np.array([where.get(json.dumps(v), -1) for v in raw], float)
            ax.set_xticks(range(len(r.choices)), [str(c) for c in r.choices])
        else:
            x = np.array(raw, float)
            if r.log:
                ax.set_xscale("log")
        y = np.array([scale * row[metric] for row in scored])
        ci = np.array([[scale * c for c in row["ci95"][metric]] for row in scored]).reshape(-1, 2)
        if len(y):
            ax.errorbar(x, y, yerr=np.abs(np.stack([y - ci[:, 0], ci[:, 1] - y])), fmt="o",
                        capsize=3, alpha=0.7)
        ax.set_xlabel(key)
        ax.set_ylabel(label)
        ax.set_title(f"{label} of each trial against {key.rsplit('.', 1)[-1]}", fontsize=9)
        fig.tight_layout()
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
        plots[f"{label} against {key}"] = _save(fig, folder / f"{safe}.png")
    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    numbers = [int(row["name"].rsplit("-", 1)[-1]) for row in scored]
    y = [scale * row[metric] for row in scored]
    best = (np.minimum if search.direction == "minimize" else np.maximum).accumulate(y) \
        if y else []
    ax.plot(numbers, y, "o", alpha=0.7, label="trial")
    ax.step(numbers, best, where="post", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel(label)
    ax.legend(fontsize=8)
    fig.tight_layout()
    plots[f"{label} by trial"] = _save(fig, folder / "history.png")
    return plots
