"""``mvpnav tune``: the value map's eight continuous parameters tuned by gradient on recorded
decisions, then checked in closed loop on houses the tuning never saw.

1. **Houses.** ``--scenes``' houses are shared out with the seed: a third (at least one) are
   held out for the check; the rest are the tuning houses, a fifth of them (at least one) for
   validation.
2. **Decisions.** ``--episodes`` episodes sampled on the tuning houses
   (``DIR/episodes/tune.json.gz``) run with ``run.record_decisions=true`` into ``DIR/collect``;
   ``--from-run DIR0`` (repeatable) reads earlier runs' decisions instead (their houses are
   then the tuning houses, the others of ``--scenes`` the held-out ones): a run of parameters
   tuned before adds the states those parameters visit (a DAgger round).
3. **Objective** (``eval.tune.decision_data``, ``mvpnav_jax.tuning_loss``): each decision's soft
   midterm goal and the cost of going there (``--objective``: one minus its progress rate to
   the goal or to where the goal is seen, or the detour), on the true navigable map
   (privileged information, used offline only; the agent never reads it). ``--fixed``
   parameters keep the config's values.
4. **Optimisation** (``eval.tune.optimise``): Adam, full batch, ``--steps`` steps; the
   parameters of the step with the lowest validation loss are kept.
5. **Outputs.** ``DIR/tuned.yaml`` (the given config with the tuned ``planner.*`` values:
   ``mvpnav eval --config DIR/tuned.yaml``), ``DIR/tune.json`` and ``DIR/tune.png``.
6. **Closed loop.** The same episodes of the held-out houses (``DIR/episodes/check.json.gz``)
   run with the given and the tuned parameters (``DIR/check/default``, ``DIR/check/tuned``);
   SR and SPL of both with the paired difference and its 95% interval (``eval.run.stats``) go to
   ``tune.json`` and ``DIR/check.md``.

Every run is resumed when its folder already holds records, so ``mvpnav tune`` again on the
same ``--out`` picks up after a crash (and redoes the cheap optimisation).
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from eval.agent.decision_records import load_decisions
from eval.run.config import EvalConfig, apply_overrides, config_to_dict, planner_params
from eval.run.output_folder import hold
from eval.tune import DEFAULT_FIXED, DEFAULT_OBJECTIVE
from eval.tune.decision_data import OBJECTIVES, prepare_episode, run_decisions, stack_rows
from eval.tune.optimise import check_fixed, fit
from mvpnav_jax import TUNED, TUNING_BOUNDS

__all__ = ["run_tune", "split_houses", "tuned_config", "PRIVILEGED_NOTE"]

PRIVILEGED_NOTE = ("The tuning objective reads the houses' true navigable maps, goal view "
                   "points and walls (privileged information) offline, to score recorded "
                   "decisions; the agent never reads them, in the collection runs or the check.")
DEFAULT_TEMPERATURE = 0.05
DEFAULT_LEARNING_RATE = 0.05


def split_houses(names: list[str], seed: int) -> tuple[list[str], list[str], list[str]]:
    """(train, validation, held-out) houses of ``names``: a third held out (at least one), a
    fifth of the rest for validation (at least one), by a permutation drawn from ``seed``.

    Raises:
      ValueError: fewer than three houses.
    """
    if len(names) < 3:
        raise ValueError(f"mvpnav tune needs at least 3 houses (train, validation, held out), "
                         f"--scenes has {len(names)}")
    order = [names[k] for k in np.random.default_rng(seed).permutation(len(names))]
    held = max(1, len(names) // 3)
    val = max(1, (len(names) - held) // 5)
    return sorted(order[held + val:]), sorted(order[held:held + val]), sorted(order[:held])


def tuned_config(cfg: EvalConfig, values: dict) -> dict:
    """``cfg`` as a config file's mapping with the tuned ``planner.*`` ``values`` (radians for
    ``sigma_theta``, written as ``sigma_theta_deg``)."""
    tree = config_to_dict(cfg)
    for name, value in values.items():
        if name == "sigma_theta":
            tree["planner"]["sigma_theta_deg"] = round(math.degrees(value), 6)
        else:
            tree["planner"][name] = round(float(value), 6)
    return tree


def _run(cfg: EvalConfig, out: Path, overrides: list[str], stream) -> dict:
    """``mvpnav eval`` of ``cfg`` with ``overrides`` into ``out`` (resumed if it has records)."""
    from eval.run.evaluate import run_eval

    run_cfg = apply_overrides(cfg, overrides + [f"run.out={out}"])
    return run_eval(run_cfg, resume=(out / "episodes.jsonl").exists(), stream=stream)


def _records(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()
            if line.strip()]


def _rows(run_dirs: list[Path], catalog, houses: set, radius: float, objective: str,
          sight_range: float, log) -> tuple[list, Counter]:
    """The tuning rows of every recorded decision of ``run_dirs`` in ``houses``."""
    found = []
    for run_dir in run_dirs:
        got, missing = run_decisions(run_dir)
        found += got
        if missing:
            print(f"mvpnav tune: {len(missing)} finished episodes of {run_dir} have no "
                  f"decisions (run before run.record_decisions was on?), e.g. {missing[0]}",
                  file=log)
    rows, skipped, scenes = [], Counter(), {}
    for record, path in sorted(found, key=lambda f: f[0]["scene_id"]):
        name = record["scene_id"]
        if name not in houses:
            continue
        if name not in scenes:
            scenes.clear()  # one house at a time
            scenes[name] = catalog.load(catalog.index(name))
        rows += prepare_episode(load_decisions(path), scenes[name], name, radius, skipped,
                                objective=objective, sight_range=sight_range)
    return rows, skipped


def run_tune(cfg: EvalConfig, *, out: Path, steps: int = 100, from_runs: Sequence[Path] = (),
             check_episodes: int | None = None, learning_rate: float = DEFAULT_LEARNING_RATE,
             temperature: float = DEFAULT_TEMPERATURE, objective: str = DEFAULT_OBJECTIVE,
             fixed: Sequence[str] = DEFAULT_FIXED, check: bool = True, stream=None) -> dict:
    """Tune ``cfg``'s planner (module docstring); returns ``tune.json``'s content.

    Args:
      cfg: the config to tune (``run.scenes``, ``run.episodes``, ``run.seed`` give the houses
        and the collection's episodes).
      out: the tuning's folder.
      steps: Adam steps; learning_rate, temperature: the optimiser's and the objective's.
      objective: a decision cell's cost, a key of ``OBJECTIVES``.
      from_runs: earlier runs with ``run.record_decisions=true`` to learn from instead.
      fixed: parameters kept at ``cfg``'s values.
      check_episodes: episodes of the closed-loop check (default ``run.episodes``).
      check: run the closed-loop check.

    Raises:
      ValueError: too few houses, no usable decision, planner values outside the bounds, an
        unknown objective or a ``fixed`` name that is not a tuned parameter.
      eval.run.output_folder.FolderInUse: another run writes into ``out`` (held for the
        whole tuning; each of its runs holds its own subfolder too).
    """
    stream = sys.stderr if stream is None else stream
    check_fixed(fixed)  # before minutes of collection
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; known: {', '.join(OBJECTIVES)}")
    with hold(out):
        return _tune(cfg, Path(out), steps, [Path(d) for d in from_runs], check_episodes,
                     learning_rate, temperature, objective, tuple(fixed), check, stream)


def _tune(cfg: EvalConfig, out: Path, steps, from_runs, check_episodes, learning_rate,
          temperature, objective, fixed, check, stream) -> dict:
    """``run_tune``, its folder held."""
    from eval.run.config import protocol_of
    from eval.run.episode_commands import generate
    from eval.world.scene_catalog import open_catalog

    started = time.perf_counter()
    run = cfg.run
    catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                           seed=run.seed)
    names = catalog.names()
    radius = protocol_of(cfg).view_point_radius
    timings = {}
    if not from_runs:
        train, val, held = split_houses(names, run.seed)
        tune_file = out / "episodes" / "tune.json.gz"
        if not tune_file.exists():
            generate(cfg, tune_file, stream, houses=train + val)
        t = time.perf_counter()
        _run(cfg, out / "collect", [f"run.episodes_file={tune_file}",
                                   "run.record_decisions=true"], stream)
        timings["collect_s"] = time.perf_counter() - t
        decision_dirs = [out / "collect"]
    else:
        decision_dirs = from_runs
        for d in decision_dirs:
            if not (d / "episodes.jsonl").exists():
                raise FileNotFoundError(f"--from-run {d}: no episodes.jsonl there")
        used = sorted({r["scene_id"] for d in decision_dirs for r in _records(d)
                       if r["episode_id"] != "-"} & set(names))
        if len(used) < 2:
            raise ValueError(f"--from-run {', '.join(map(str, decision_dirs))}: the episodes "
                             f"cover {len(used)} of --scenes {run.scenes!r}'s houses; tuning "
                             "needs 2 (train and validation)")
        order = [used[k] for k in np.random.default_rng(run.seed).permutation(len(used))]
        nval = max(1, len(used) // 5)
        train, val = sorted(order[nval:]), sorted(order[:nval])
        held = sorted(set(names) - set(used))
    t = time.perf_counter()
    # the goal counts as seen from as far as the agent's map reaches (detections reach farther,
    # missed more often with distance)
    every, skipped = _rows(decision_dirs, catalog, set(train + val), radius, objective,
                           cfg.perception.map_range, stream)
    rows = {}
    for part, houses in (("train", train), ("validation", val)):
        rows[part] = [r for r in every if r.scene_id in set(houses)]
        if not rows[part]:
            raise ValueError(f"no usable decision on the {part} houses {houses} in "
                             f"{', '.join(map(str, decision_dirs))} (left out: "
                             f"{dict(skipped) or 'none recorded'})")
    timings["prepare_s"] = time.perf_counter() - t
    base = planner_params(cfg)
    train_cells, val_cells = stack_rows(rows["train"]), stack_rows(rows["validation"])
    result = fit(train_cells, val_cells, base, steps=steps, learning_rate=learning_rate,
                 temperature=temperature, fixed=fixed)
    agree = _agreeing(base, rows["train"], train_cells) + _agreeing(base, rows["validation"],
                                                                    val_cells)
    best = result.pop("best")
    tuned = {n: float(getattr(best, n)) for n in TUNED}
    before = result["params"][0]
    tree = tuned_config(cfg, tuned)
    tree["run"]["out"] = str(out / "eval")  # an eval of tuned.yaml writes beside the tuning
    (out / "tuned.yaml").write_text(
        f"# mvpnav tune: {len(rows['train'])} decisions on {len(train)} houses, best of "
        f"{steps} steps (validation, {len(val)} houses)\n"
        + yaml.safe_dump(tree, sort_keys=False))
    summary = {
        "objective": {"name": objective, "cost": OBJECTIVES[objective].formula,
                      "temperature": temperature,
                      "softmax": "(Phi - Phi_max) / (temperature * Phi_max) over live cells",
                      "note": PRIVILEGED_NOTE},
        "optimiser": {"name": "adam", "learning_rate": learning_rate, "steps": steps,
                      "fixed": list(fixed),
                      "bounds": {n: list(TUNING_BOUNDS[n]) for n in TUNED}},
        "houses": {"train": train, "validation": val, "held_out": held},
        "decisions": {"train": len(rows["train"]), "validation": len(rows["validation"]),
                      "left_out": dict(skipped),
                      "argmax_agrees": agree},
        "params_before": before, "params_after": tuned,
        **result, "timings": timings}
    from eval.tune.plots import plot_tuning

    plot_tuning(out / "tune.png", summary)
    if check:
        summary["check"] = _check(cfg, out, tuned, held, check_episodes, stream)
    summary["timings"]["total_s"] = time.perf_counter() - started
    (out / "tune.json").write_text(json.dumps(summary, indent=1, allow_nan=True) + "\n")
    return summary


def _agreeing(base, rows, groups) -> int:
    """How many of ``rows`` (stacked as ``groups``) have the objective's argmax at the given
    parameters where the episode put its g_mid (all of them, when the run used these)."""
    from eval.tune.decision_data import stacked_order
    from mvpnav_jax import decision_costs

    hard = np.concatenate([np.asarray(decision_costs(base, g, 1.0)[1]) for g in groups])
    chosen = np.array([r.chosen_cost for r in stacked_order(rows)])
    return int(np.sum(np.isclose(hard, chosen, rtol=1e-6)))


def _check(cfg: EvalConfig, out: Path, tuned: dict, held: list[str], episodes: int | None,
           stream) -> dict:
    """The closed-loop check on the held-out houses: the given and the tuned parameters on the
    same episodes; their SR and SPL with the paired differences (also ``DIR/check.md``)."""
    from eval.run.episode_commands import generate
    from eval.run.report import ablation_table

    if not held:
        return {"skipped": "no held-out house (every house of --scenes was used for tuning)"}
    check_file = out / "episodes" / "check.json.gz"
    if not check_file.exists():
        run = dataclasses.replace(cfg.run, episodes=episodes or cfg.run.episodes)
        generate(dataclasses.replace(cfg, run=run), check_file, stream, houses=held)
    planner = tuned_config(cfg, tuned)["planner"]
    runs = {"paper defaults" if _is_default(cfg) else "given": [],
            "tuned": [f"planner.{k}={v}" for k, v in planner.items()]}
    summaries, records, timings = {}, {}, {}
    for (name, extra), folder in zip(runs.items(), ("default", "tuned")):
        t = time.perf_counter()
        summaries[name] = _run(cfg, out / "check" / folder,
                               [f"run.episodes_file={check_file}"] + extra,
                               stream)
        timings[f"{folder}_s"] = time.perf_counter() - t
        records[name] = _records(out / "check" / folder)
    table = ablation_table(summaries, records)
    (out / "check.md").write_text(table + "\n")
    from eval.run.stats import compare_runs

    stats = compare_runs(records, ("success", "spl"))
    tuned_row = stats["tuned"]
    return {"houses": held, "episodes": tuned_row["episodes"], "table": table,
            "runs": {n: {m: stats[n][m] for m in ("success", "spl")} | {"ci95": stats[n]["ci95"]}
                     for n in stats},
            "tuned_minus_given": tuned_row["vs_first"], "timings": timings,
            "helps": _helps(tuned_row["vs_first"])}


def _is_default(cfg: EvalConfig) -> bool:
    from eval.run.config import load_config

    return config_to_dict(cfg)["planner"] == config_to_dict(load_config())["planner"]


def _helps(diff: dict) -> str:
    """A plain verdict on the paired SPL difference's interval."""
    d = diff.get("spl") or {}
    if d.get("ci95") is None:
        return "no paired episodes"
    lo, hi = d["ci95"]
    if lo > 0:
        return "tuned SPL is higher (the 95% interval of the paired difference excludes 0)"
    if hi < 0:
        return "tuned SPL is lower (the 95% interval of the paired difference excludes 0)"
    return "no significant SPL difference (the 95% interval of the paired difference holds 0)"
