"""``mvpnav bench eval``: episodes per hour of the batched agent beside the reference loop.

The reference runs one episode at a time and recomputes everything at every step (perception of
the new frame, reasoning, the value map and a global Eikonal solve), as the peers' loops do
(SemExp, the MVP-Nav release); the batched agent runs ``run.batch_size`` slots with the paper's
stages. Both run the same config and episodes (the reference the first
``reference_episodes``), measured side by side in one process; wall time includes compilation
(or loading the kernels from the compilation cache, ``eval.run.cli``), reported apart from the warm
passes of the batched agent. Each loop builds its agent once: the warm passes run on the agent of
the first, as a long run's episodes do, so they compile and trace nothing again (a fresh agent
would, about 3 s of a 48-episode pass on this CPU). Every pass must give the first pass's records
(slots, maps and random streams are reset per episode); a pass that does not is an error. With
``repeats`` > 1 the warm pass and the reference alternate that many times and their medians are
reported (runs on these machines vary by 10% or more).

What the action logs cost (``action_log``): the warm pass's actions and stage starts logged again,
as the agent logs them (an append per slot and step, the record's fields at the end), timed on
their own against the warm pass's time; a difference of 2% between two whole runs is below what
these machines resolve.
"""
from __future__ import annotations

import dataclasses
import platform
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from eval.agent import BatchAgent
from eval.agent.records import ActionLog
from eval.bench.report import eval_table
from eval.bench.stamp import write_result
from eval.run.config import EvalConfig, backend_specs, protocol_of
from eval.run.episode_feed import EpisodeFeed, ordered_keys
from eval.run.evaluate import make_reasoner_from_config, plan_run, settings_from_config
from eval.run.scheduler import RunFiles, Scheduler
from eval.world.action_replay import decode_actions

__all__ = ["run"]


def _agent(cfg, batch_size, settings) -> BatchAgent:
    from perception.backends import make_backends

    geometry, segmentation = make_backends(backend_specs(cfg))
    return BatchAgent(settings, geometry, segmentation, make_reasoner_from_config(cfg),
                      batch_size)


def _episodes_per_hour(agent: BatchAgent, catalog, plans, cfg, keys) -> tuple[float, list]:
    """Run the episodes ``keys`` of ``plans``; (episodes per hour, their records)."""
    records = []
    all_keys = ordered_keys(plans)
    feed = EpisodeFeed(catalog, plans, agent.pool, cfg.run.seed, protocol_of(cfg),
                       done=set(all_keys) - set(keys))
    with tempfile.TemporaryDirectory() as out:
        files = RunFiles(out, "bench")
        scheduler = Scheduler(agent, feed, files, checkpoint_every=10 ** 9,
                              on_record=records.append)
        t = time.perf_counter()
        scheduler.run()
        wall = time.perf_counter() - t
        files.close()
    return 3600.0 * len(records) / wall, records


def _action_log_s(records: list[dict]) -> float:
    """Seconds (median of 5) to log the actions and stage starts of ``records`` again, as the
    agent does: an append per step, the record's fields at the end."""
    logs = [(decode_actions(r["actions"]), r["stage_starts"],
             types.SimpleNamespace(start_position=r["start_position"], start_yaw=r["start_yaw"]),
             r["final_position"], r["final_yaw"]) for r in records]
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for actions, starts, episode, position, yaw in logs:
            log, stages = ActionLog(), iter(starts)
            stage = next(stages, None)
            for step, action in enumerate(actions):
                while stage == step:
                    log.stage_starts.append(len(log.actions))
                    stage = next(stages, None)
                log.actions.append(int(action))
            log.fields(episode, position, yaw)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _same_records(loop: str, first: list[dict], again: list[dict]) -> None:
    """Raise unless a pass gave the first pass's records (in any order)."""
    key = lambda x: (x["scene_id"], x["episode_id"])  # noqa: E731
    if sorted(first, key=key) != sorted(again, key=key):
        raise RuntimeError(f"bench eval: a {loop} pass on the same agent gave other records than "
                           "its first pass; an episode's result must not depend on what ran "
                           "before it")


def run(cfg: EvalConfig, reference_episodes: int = 4, out: Path = Path("bench-results/eval.json"),
        repeats: int = 1):
    """Print and write episodes per hour (batched cold and warm, reference) and their ratio;
    ``repeats`` warm and reference passes, alternating, give medians."""
    if repeats < 1:
        raise ValueError(f"bench eval: repeats must be at least 1, got {repeats}")
    r = cfg.run
    catalog, plans, _ = plan_run(cfg)
    jobs = ordered_keys(plans)
    settings = settings_from_config(cfg)
    batched = _agent(cfg, r.batch_size, settings)
    reference = _agent(cfg, 1, dataclasses.replace(settings, replan_every_step=True))
    run = lambda agent, keys: _episodes_per_hour(agent, catalog, plans, cfg, keys)  # noqa: E731
    cold, records = run(batched, jobs)
    warm_runs, ref_runs, ref_records = [], [], None
    for _ in range(repeats):
        warm, again = run(batched, jobs)
        _same_records("batched", records, again)
        ref, again = run(reference, jobs[:reference_episodes])
        ref_records = ref_records or again  # its first pass compiles the reference's kernels
        _same_records("reference", ref_records, again)
        warm_runs.append(warm)
        ref_runs.append(ref)
    warm, ref = float(np.median(warm_runs)), float(np.median(ref_runs))
    log_s, warm_s = _action_log_s(records), 3600.0 * len(records) / warm
    row = {
        "machine": f"{platform.processor() or platform.machine()}, {platform.node()}",
        "scenes": r.scenes, "episodes": len(records), "batch_size": r.batch_size,
        "repeats": repeats,
        "episodes_per_hour": {"batched_cold": cold, "batched_warm": warm, "reference": ref},
        "runs": {"batched_warm": warm_runs, "reference": ref_runs},
        "speedup_warm_vs_reference": warm / ref,
        "mean_steps": {"batched": float(np.mean([x["num_steps"] for x in records])),
                       "reference": float(np.mean([x["num_steps"] for x in ref_records]))},
        "success": {"batched": float(np.mean([x["success"] for x in records])),
                    "reference": float(np.mean([x["success"] for x in ref_records]))},
        "action_log": {"seconds": log_s, "steps": int(sum(x["num_steps"] for x in records)),
                       "share_of_warm_pass": log_s / warm_s},
    }
    print(f"{len(records)} episodes of {r.scenes}, batch {r.batch_size}; reference: "
          f"{len(ref_records)} episodes, one at a time, everything recomputed every step"
          + (f"; medians of {repeats} alternating passes" if repeats > 1 else ""))
    print(eval_table(row))
    write_result(out, row)
    return row
