"""``mvpnav bench scale``: does a run's cost follow its episodes, not its houses?

Each source (by default 10, 100 and 1,000 procedural houses and the ProcTHOR dev houses) runs the
same number of episodes as ``mvpnav eval`` in a subprocess of its own, twice: first with an empty
scene cache (every house converted), then again with the conversion cache and JAX's compilation
cache warm. Per run it prints the time from the process's start to its first finished episode,
episodes per hour over the whole process (start-up included), the peak resident memory of the
process (``ru_maxrss`` from ``wait4``) and how memory moved during the run: the resident set
sampled every half second, reported at each quarter of the episodes (with the time each quarter
was reached), so a long run shows whether it is flat after warm-up; ``scale.json`` keeps the curve
every 10 s (and the first sample with every record) and when the run compiled a kernel, from
which ``bench report`` tells a creep that would follow the episodes from the steps a compilation
or a house makes. Ratios are against the first source.

The compilation cache is a folder of the benchmark's own (``--out``/xla), empty at the start: the
first run of the first source compiles, later runs load what they need.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from eval.bench.report import scale_table
from eval.bench.stamp import stamp

__all__ = ["run", "DEFAULT_SOURCES"]

DEFAULT_SOURCES = ("procedural:10", "procedural:100", "procedural:1000", "procthor-dev")


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _records(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except OSError:
        return 0


def _one_run(scenes: str, asset_db: str | None, episodes: int, batch_size: int, seed: int,
             out: Path, env: dict, overrides: list[str]) -> dict:
    """One ``mvpnav eval`` in a subprocess, watched: its figures."""
    if out.exists():
        shutil.rmtree(out)
    command = [sys.executable, "-m", "eval.run.cli", "eval", "--scenes", scenes, "--episodes",
               str(episodes), "--batch-size", str(batch_size), "--seed", str(seed), "--out",
               str(out), *(["--asset-db", asset_db] if asset_db else []), *overrides]
    records = out / "episodes.jsonl"
    start, launched = time.perf_counter(), time.time()
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parents[2])
    samples: list[tuple[float, int, float]] = []  # (seconds, records, MB)
    first = [None]
    stderr = []
    reader = threading.Thread(target=lambda: stderr.append(proc.stderr.read()), daemon=True)
    reader.start()
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)  # the child's own peak memory
        if pid:
            break
        n = _records(records)
        if n and first[0] is None:
            first[0] = time.perf_counter() - start
        mb = _rss_mb(proc.pid)
        if mb is not None:
            samples.append((time.perf_counter() - start, n, mb))
        time.sleep(0.5)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    reader.join(timeout=5)
    if proc.returncode:
        tail = (stderr[0] if stderr else b"").decode(errors="replace")[-2000:]
        raise RuntimeError(f"bench scale: {' '.join(command)} failed ({proc.returncode}):\n{tail}")
    summary = json.loads((out / "summary.json").read_text())
    done = summary["run"]["episodes_run"]
    peak = usage.ru_maxrss / 1024.0  # kB on Linux
    quarters, reached = [], []
    for q in (0.25, 0.5, 0.75, 1.0):
        at = [(t, m) for t, n, m in samples if n >= q * done]
        quarters.append(round(at[0][1], 1) if at else round(peak, 1))
        reached.append(round(at[0][0], 1) if at else round(wall, 1))
    curve, last = [], -1e9  # (seconds, records, MB) every 10 s: the memory curve of a long run
    ended = False  # and the first sample with every record: a run can end between two
    for t, n, m in samples:
        if t - last >= 10.0 or (n >= done and not ended):
            curve.append((round(t, 1), n, round(m, 1)))
            last = t
        ended = ended or n >= done
    stepped = summary["run"]["first_step_unix"]
    return {"scenes": scenes, "episodes": done, "wall_s": wall,
            "first_step_s": stepped - launched if stepped else wall,
            "first_record_s": first[0] if first[0] is not None else wall,
            "episodes_per_hour": 3600.0 * done / wall, "peak_rss_mb": peak,
            "rss_mb_at_quarters": quarters, "seconds_at_quarters": reached,
            "rss_curve": curve,
            "compile_s": [round(t - launched, 2) for t in summary["run"].get("compile_unix", [])],
            "houses": summary["run"]["houses"],
            "houses_loaded": summary["run"]["houses_loaded"],
            "scene_cache": summary["run"]["scene_cache"],
            "pool_shapes": summary["run"]["pool"]["shapes"],
            "compilations": summary["run"]["compilations"],
            "sr": summary.get("success"), "spl": summary.get("spl")}


def run(sources=DEFAULT_SOURCES, episodes: int = 48, batch_size: int = 8, seed: int = 0,
        out: Path = Path("bench-results/scale"), procthor: Path | None = None,
        overrides: list[str] | None = None, passes: int = 2) -> list[dict]:
    """Run every source ``passes`` times (1: a cold scene cache; 2: then warm), print the
    table, write ``out/scale.json`` (``{"stamp": ..., "rows": [...]}``); returns the rows."""
    if passes not in (1, 2):
        raise ValueError(f"bench scale: passes must be 1 or 2, got {passes}")
    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    xla, scene_cache = out / "xla", out / "scenes"
    for d in (xla, scene_cache):
        shutil.rmtree(d, ignore_errors=True)
    env = {**os.environ, "MVPNAV_JAX_CACHE": str(xla), "MVPNAV_SCENE_CACHE": str(scene_cache)}
    rows = []
    for source in sources:
        scenes, asset_db = source, None
        if source == "procthor-dev":
            if procthor is None or not (procthor / "dev").exists():
                print(f"bench scale: skipping {source}: no ProcTHOR houses at {procthor}")
                continue
            scenes, asset_db = str(procthor / "dev"), str(procthor / "asset-database.json")
        shutil.rmtree(scene_cache, ignore_errors=True)
        for cache in ("cold", "warm")[:passes]:
            row = _one_run(scenes, asset_db, episodes, batch_size, seed, out / "run", env,
                           list(overrides or []))
            row.update(source=source, scene_cache_state=cache)
            rows.append(row)
            print(f"  {source} ({cache} caches): {row['episodes']} episodes, "
                  f"{row['episodes_per_hour']:.0f} ep/h, first step at {row['first_step_s']:.1f} s, "
                  f"peak {row['peak_rss_mb']:.0f} MB", flush=True)
    print(f"\n{episodes} episodes per source, batch {batch_size}, seed {seed}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(scale_table(rows))
    (out / "scale.json").write_text(json.dumps({"stamp": stamp(), "rows": rows}, indent=2))
    return rows
