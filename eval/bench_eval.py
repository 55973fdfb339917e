"""``mvpnav bench eval``: episodes per hour of the batched agent beside the reference loop.

The reference runs one episode at a time and recomputes everything at every step (perception of
the new frame, reasoning, the value map and a global Eikonal solve), as the peers' loops do
(SemExp, the MVP-Nav release); the batched agent runs ``run.batch_size`` slots with the paper's
stages. Both run the same config and episodes (the reference the first
``reference_episodes``), measured side by side in one process; wall time includes compilation
(or loading the kernels from the compilation cache, ``eval.cli``), reported apart from the warm
passes of the batched agent. With ``repeats`` > 1 the warm pass and the reference alternate that
many times and their medians are reported (runs on these machines vary by 10% or more).
"""
from __future__ import annotations

import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from eval.agent import BatchAgent
from eval.config import EvalConfig, backend_specs
from eval.run_eval import build_jobs, make_reasoner_from_config, settings_from_config
from eval.scene_sources import load_scenes
from eval.scheduler import RunFiles, Scheduler
from eval.sim import stack_scenes

__all__ = ["run"]


def _episodes_per_hour(cfg, scenes, arrays, jobs, batch_size, settings) -> tuple[float, list]:
    from perception.backends import make_backends

    geometry, segmentation = make_backends(backend_specs(cfg))
    agent = BatchAgent(scenes, arrays, settings, geometry, segmentation,
                       make_reasoner_from_config(cfg), batch_size)
    records = []
    with tempfile.TemporaryDirectory() as out:
        files = RunFiles(out, "bench")
        scheduler = Scheduler(agent, jobs, files, checkpoint_every=10 ** 9,
                              on_record=records.append)
        t = time.perf_counter()
        scheduler.run()
        wall = time.perf_counter() - t
        files.close()
    return 3600.0 * len(jobs) / wall, records


def run(cfg: EvalConfig, reference_episodes: int = 4, out: Path = Path("bench-results/eval.json"),
        repeats: int = 1):
    """Print and write episodes per hour (batched cold and warm, reference) and their ratio;
    ``repeats`` warm and reference passes, alternating, give medians."""
    if repeats < 1:
        raise ValueError(f"bench eval: repeats must be at least 1, got {repeats}")
    r = cfg.run
    scenes, _ = load_scenes(r.scenes, asset_db=r.asset_db, num_scenes=r.num_scenes, seed=r.seed,
                            skip_bad=True)
    arrays = stack_scenes(scenes)
    jobs, _ = build_jobs(scenes, cfg)
    settings = settings_from_config(cfg)
    cold, records = _episodes_per_hour(cfg, scenes, arrays, jobs, r.batch_size, settings)
    reference_settings = dataclasses.replace(settings, replan_every_step=True)
    warm_runs, ref_runs = [], []
    for _ in range(repeats):
        warm_runs.append(_episodes_per_hour(cfg, scenes, arrays, jobs, r.batch_size, settings)[0])
        ref, ref_records = _episodes_per_hour(cfg, scenes, arrays, jobs[:reference_episodes], 1,
                                              reference_settings)
        ref_runs.append(ref)
    warm, ref = float(np.median(warm_runs)), float(np.median(ref_runs))
    row = {
        "machine": f"{platform.processor() or platform.machine()}, {platform.node()}",
        "scenes": r.scenes, "episodes": len(jobs), "batch_size": r.batch_size,
        "repeats": repeats,
        "episodes_per_hour": {"batched_cold": cold, "batched_warm": warm, "reference": ref},
        "runs": {"batched_warm": warm_runs, "reference": ref_runs},
        "speedup_warm_vs_reference": warm / ref,
        "mean_steps": {"batched": float(np.mean([x["num_steps"] for x in records])),
                       "reference": float(np.mean([x["num_steps"] for x in ref_records]))},
        "success": {"batched": float(np.mean([x["success"] for x in records])),
                    "reference": float(np.mean([x["success"] for x in ref_records]))},
    }
    print(f"{len(jobs)} episodes of {r.scenes}, batch {r.batch_size}; reference: "
          f"{len(ref_records)} episodes, one at a time, everything recomputed every step"
          + (f"; medians of {repeats} alternating passes" if repeats > 1 else ""))
    print("| loop | episodes per hour | mean steps | SR |")
    print("|---|---|---|---|")
    print(f"| batched, first pass (compiling, or loading the cache) | {cold:.0f} | "
          f"{row['mean_steps']['batched']:.0f} | {row['success']['batched']:.2f} |")
    print(f"| batched, warm | {warm:.0f} | {row['mean_steps']['batched']:.0f} | "
          f"{row['success']['batched']:.2f} |")
    print(f"| reference | {ref:.0f} | {row['mean_steps']['reference']:.0f} | "
          f"{row['success']['reference']:.2f} |")
    print(f"warm batched / reference: {warm / ref:.1f}x")
    if repeats > 1:
        print("passes, episodes per hour: warm " + ", ".join(f"{x:.0f}" for x in warm_runs)
              + "; reference " + ", ".join(f"{x:.0f}" for x in ref_runs))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(row, indent=2))
    return row
