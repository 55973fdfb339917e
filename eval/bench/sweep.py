"""``mvpnav bench sweep``: does a sweep of K points x E episodes run as fast as one eval of K x E?

Side by side, each in a subprocess of its own and timed whole (start-up included, as a user
waits for it): ``mvpnav sweep SPEC --episodes E`` (K points, so K x E episodes) and ``mvpnav eval
--episodes K*E`` on the same scenes, batch and seed. Both share one JAX compilation cache
(``--out``/xla), warmed first by an untimed eval of a few episodes, so neither pays the first
compilation; ``--repeats N`` runs both N times, alternating which goes first, and reports
medians. The ratio is the sweep's episodes per hour over the eval's (the issue's target: at
least 0.8x). Writes ``--out``/sweep.json.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from eval.bench.report import sweep_table
from eval.bench.stamp import stamp

__all__ = ["run"]

REPO = Path(__file__).resolve().parents[2]


def _timed(command: list[str], env: dict) -> float:
    """Run ``command`` (from the repository root); its wall time in seconds."""
    start = time.perf_counter()
    done = subprocess.run(command, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"bench sweep: {' '.join(command)} failed ({done.returncode}):\n"
                           f"{done.stderr[-2000:]}")
    return wall


def run(spec: Path, episodes: int = 16, batch_size: int = 8, seed: int = 0,
        out: Path = Path("bench-results/sweep"), overrides: list[str] | None = None,
        repeats: int = 1, config: Path | None = None) -> dict:
    """Time the sweep ``spec`` (a grid or points SPEC) of ``episodes`` per point against one
    eval of as many episodes in all; print the table, write ``out/sweep.json``; return it."""
    from eval.run.config import load_config
    from eval.run.sweep_spec import group_points, load_spec

    out = Path(out).absolute()
    overrides = list(overrides or [])
    base = load_config(config, overrides + [f"run.episodes={episodes}"])
    loaded = load_spec(spec, base)
    if loaded.kind == "search":
        raise ValueError(f"bench sweep: {spec} is a search; give a grid or points SPEC (its "
                         "points are known before it runs)")
    k = len(loaded.points)
    groups = len(group_points(loaded.points, base))
    xla = out / "xla"
    shutil.rmtree(xla, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "MVPNAV_JAX_CACHE": str(xla)}
    common = ["--batch-size", str(batch_size), "--seed", str(seed),
              *(["--config", str(config)] if config else []), *overrides]
    cli = [sys.executable, "-m", "eval.run.cli"]
    commands = {
        "eval": lambda: cli + ["eval", "--episodes", str(k * episodes), "--out",
                               str(out / "eval"), *common],
        "sweep": lambda: cli + ["sweep", str(spec), "--episodes", str(episodes), "--out",
                                str(out / "sweep"), *common]}
    _timed(cli + ["eval", "--episodes", str(min(batch_size, k * episodes)), "--out",
                  str(out / "warm-up"), *common], env)  # compiles into the shared cache
    walls: dict[str, list[float]] = {"eval": [], "sweep": []}
    done: dict[str, int] = {}
    for r in range(repeats):
        for what in (("eval", "sweep") if r % 2 == 0 else ("sweep", "eval")):
            shutil.rmtree(out / what, ignore_errors=True)
            walls[what].append(_timed(commands[what](), env))
        done["eval"] = json.loads((out / "eval" / "summary.json").read_text())[
            "run"]["episodes_run"]
        done["sweep"] = json.loads((out / "sweep" / "sweep.json").read_text())[
            "run"]["episodes_run"]
    rows = []
    for what in ("eval", "sweep"):
        wall = statistics.median(walls[what])
        rows.append({"run": what, "episodes": done[what], "wall_s": wall,
                     "walls_s": walls[what], "episodes_per_hour": 3600.0 * done[what] / wall})
    shown = Path(spec).absolute()
    shown = shown.relative_to(REPO) if shown.is_relative_to(REPO) else shown
    result = {"stamp": stamp(), "spec": str(shown), "points": k, "groups": groups,
              "episodes_per_point": episodes, "batch_size": batch_size, "seed": seed,
              "repeats": repeats, "overrides": overrides, "rows": rows,
              "ratio": rows[1]["episodes_per_hour"] / rows[0]["episodes_per_hour"]}
    print(f"\n{k} points x {episodes} episodes against one eval of {k * episodes}, batch "
          f"{batch_size}, seed {seed}, medians of {repeats}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(sweep_table(result))
    (out / "sweep.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
