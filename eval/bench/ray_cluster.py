"""``mvpnav bench ray``: what running on Ray costs and gains on this machine.

The same episodes, seed and batch, four ways: in this process (``local``), and on a local Ray
cluster (``--ray local:N``) with one worker of one core, two workers of one core each, and one
worker of both cores; ``--repeats`` passes alternate the order. Each run's rate is counted from
its first record to its last (start-up, that is starting the cluster and the workers and
loading their compiled kernels, is reported apart), so the ratios are what distribution costs
and gains once running: two workers against one is how the rate scales with workers, one
worker of every core against the local run is the overhead of the driver, the actor calls and
the records' trip. On Ray the driver's CPU time per episode (feeding the workers, writing
the records) is kept too: it bounds how many workers one driver can feed. Every run's records
must be the local run's. Writes ``--out``/ray.json.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import statistics
from pathlib import Path

from eval.bench.report import ray_table
from eval.bench.stamp import describe, write_result

__all__ = ["run", "CONFIGS"]

# (name, run.ray, run.ray_cpus_per_worker)
CONFIGS = (("local", None, None), ("1 worker x 1 core", "local:1", 1),
           ("2 workers x 1 core", "local:2", 1), ("1 worker x 2 cores", "local:1", 2))


def _once(cfg, out: Path, ray: str | None, cpus: int | None) -> tuple[dict, list]:
    from eval.run.evaluate import run_eval

    cfg = dataclasses.replace(cfg, run=dataclasses.replace(
        cfg.run, out=str(out), ray=ray, ray_cpus_per_worker=cpus))
    run = run_eval(cfg, progress=False)["run"]
    records = sorted((json.loads(line) for line in (out / "episodes.jsonl").open()),
                     key=lambda r: (r["scene_id"], r["episode_id"]))
    steady = run["last_record_s"] - run["first_record_s"]
    return {"wall_s": run["wall_s"], "start_s": run["first_record_s"],
            "episodes": run["episodes_run"],
            "driver_cpu_s": run["executor"].get("driver_cpu_s"),
            "episodes_per_hour": 3600.0 * (run["episodes_run"] - 1) / steady
            if steady > 0 else None}, records


def run(cfg, repeats: int = 1, out: Path = Path("bench-results/ray")) -> dict:
    """Run the comparison (see the module docstring) on ``cfg``'s episodes; print the table,
    write ``out/ray.json``; return it."""
    from eval.run.config import protocol_of
    from eval.run.ray_executor import close_pool

    out = Path(out).absolute()
    passes: dict[str, list[dict]] = {name: [] for name, _, _ in CONFIGS}
    reference, agree = None, True
    for r in range(repeats):
        shutil.rmtree(out / f"pass{r}", ignore_errors=True)  # an earlier bench's runs
        order = CONFIGS if r % 2 == 0 else CONFIGS[::-1]
        for name, ray, cpus in order:
            folder = out / f"pass{r}" / name.replace(" ", "")
            row, records = _once(cfg, folder, ray, cpus)
            passes[name].append(row)
            reference = records if reference is None else reference
            agree &= records == reference
    close_pool()
    rows = []
    for name, ray, cpus in CONFIGS:
        rates = [p["episodes_per_hour"] for p in passes[name]]
        rows.append({"config": name, "ray": ray, "cpus_per_worker": cpus,
                     "episodes_per_hour": statistics.median(rates), "passes": passes[name],
                     "start_s": statistics.median(p["start_s"] for p in passes[name]),
                     "driver_cpu_ms_per_episode": None if ray is None else statistics.median(
                         1000.0 * p["driver_cpu_s"] / p["episodes"] for p in passes[name])})
    rate = {row["config"]: row["episodes_per_hour"] for row in rows}
    result = {"episodes": cfg.run.episodes, "scenes": cfg.run.scenes,
              "batch_size": cfg.run.batch_size, "seed": cfg.run.seed,
              "max_steps": protocol_of(cfg).max_steps, "repeats": repeats, "rows": rows,
              "two_workers_over_one": rate["2 workers x 1 core"] / rate["1 worker x 1 core"],
              "one_worker_all_cores_over_local": rate["1 worker x 2 cores"] / rate["local"],
              "records_agree": agree}
    write_result(out / "ray.json", result)
    print(f"\n{describe(result['stamp'])}\n\n{ray_table(result)}")
    return result
