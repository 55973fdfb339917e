"""``mvpnav bench tune``: one optimisation step of ``mvpnav tune`` over 1,000 recorded decisions.

The decisions are recorded by a run (``--from-run DIR``, or ``--episodes`` episodes run here with
``run.record_decisions=true`` into ``--out``/collect) and prepared as ``mvpnav tune`` prepares
them; fewer than ``--decisions`` are tiled up to it (the step's cost depends on how many
decisions and live cells it sees, not on which). The step (the objective's value and gradient over
every decision, ``jit``, and Adam's update) is timed after its compilation, median of
``--repeats``. The reference is the same objective in numpy (``reference_planner
.soft_goal_cost``, the layers entity by entity) with its gradient by central differences, 17
evaluations of it: what tuning costs without ``grad``. It is timed on a sample of the decisions
and scaled to all of them. Writes ``--out``/tune.json.
"""
from __future__ import annotations

import statistics
import time
from collections import Counter
from pathlib import Path

import jax

from eval.bench.stamp import describe, write_result

__all__ = ["run"]


def _rows(run_dir: Path, cfg):
    from eval.agent.decision_records import load_decisions
    from eval.run.config import protocol_of
    from eval.tune.decision_data import prepare_episode, run_decisions
    from eval.world.scene_catalog import open_catalog

    run = cfg.run
    catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                           seed=run.seed)
    rows, skipped = [], Counter()
    for record, path in run_decisions(run_dir)[0]:
        scene = catalog.load(catalog.index(record["scene_id"]))
        rows += prepare_episode(load_decisions(path), scene, record["scene_id"],
                                protocol_of(cfg).view_point_radius, skipped)
    return rows


def run(cfg, *, from_run: Path | None = None, decisions: int = 1000, repeats: int = 10,
        reference_sample: int = 20, out: Path = Path("bench-results/tune")) -> dict:
    """Time the step (module docstring); print the table, write ``out/tune.json``."""
    from eval.bench import reference_planner as ref
    from eval.bench.report import tune_table
    from eval.run.config import apply_overrides, planner_params
    from eval.run.evaluate import run_eval
    from eval.tune.command import DEFAULT_LEARNING_RATE, DEFAULT_TEMPERATURE
    from eval.tune.decision_data import stack_rows
    from eval.tune.optimise import adam_step
    from mvpnav_jax import TUNED

    out = Path(out).absolute()
    run_dir = Path(from_run) if from_run is not None else out / "collect"
    if from_run is None:
        collect = apply_overrides(cfg, [f"run.out={run_dir}", "run.record_decisions=true"])
        run_eval(collect, resume=(run_dir / "episodes.jsonl").exists(), progress=False)
    t = time.perf_counter()
    recorded = _rows(run_dir, cfg)
    prepare_s = time.perf_counter() - t
    if not recorded:
        raise ValueError(f"{run_dir}: no usable decision (was it run with "
                         "run.record_decisions=true?)")
    rows = (recorded * (-(-decisions // len(recorded))))[:decisions]
    groups = stack_rows(rows)
    base, tau = planner_params(cfg), DEFAULT_TEMPERATURE
    step, u, state = adam_step(base, DEFAULT_LEARNING_RATE, tau)
    t = time.perf_counter()
    u, state, loss = step(u, state, groups)
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        u, state, loss = step(u, state, groups)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t)
    sample = recorded[:reference_sample]
    t = time.perf_counter()
    for row in sample:
        ref.soft_goal_cost(row, base, tau)
    per_eval = (time.perf_counter() - t) / len(sample)
    reference_step = per_eval * (2 * len(TUNED) + 1) * decisions
    step_s = statistics.median(times)
    result = {"decisions": decisions, "recorded": len(recorded), "from_run": str(run_dir),
              "groups": [{"decisions": int(g.cost.shape[0]), "cells": int(g.cost.shape[1]),
                          "entities": int(g.entities.valid.shape[1])} for g in groups],
              "live_cells": sum(int(g.live.sum()) for g in groups),
              "prepare_s": prepare_s, "compile_s": compile_s, "step_s": step_s,
              "steps_timed": repeats, "reference_step_s": reference_step,
              "reference_sample": len(sample), "speedup": reference_step / step_s}
    write_result(out / "tune.json", result)
    print(f"\n{describe(result['stamp'])}\n\n{tune_table(result)}")
    return result
