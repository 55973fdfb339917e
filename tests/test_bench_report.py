"""mvpnav bench report: tables from the benchmarks' JSON, spliced between a file's markers."""
import copy
import json
import math
import os
import subprocess
from pathlib import Path

import pytest

from eval.bench import report, scale
from eval.bench.stamp import describe, git_commit, stamp
from eval.run.cli import main

STAMP = {"machine": {"arch": "x86_64", "processor": None, "cores": 16, "backend": "gpu",
                     "device": "NVIDIA H100 80GB HBM3", "devices": 1},
         "date": "2025-06-01T12:00:00Z", "commit": "abc1234+dirty",
         "versions": {"python": "3.11.7", "jax": "0.10.2", "numpy": "2.4.6", "torch": "2.13.0"}}
STAMP_LINE = ("stamp: x86_64, 16 cores, jax gpu (NVIDIA H100 80GB HBM3); 2025-06-01T12:00:00Z; "
              "commit abc1234+dirty; python 3.11.7, jax 0.10.2, numpy 2.4.6, torch 2.13.0")


def _batch(reference, stage, step, amortised, compile_stage, compile_step):
    return {"compile_s": {"plan_stage": compile_stage, "plan_step": compile_step},
            "per_episode_ms": {"reference_full_recompute": reference, "plan_stage": stage,
                               "plan_step": step, "amortised_step": amortised},
            "speedup_vs_reference": {"amortised_step": reference / amortised,
                                     "stage_and_step_every_step": reference / (stage + step),
                                     "step_only": reference / step},
            "reference_episodes_timed": 1}


# the shapes of eval.bench.kernels / sim / perception / eval / scale's JSON
KERNELS = {
    "maps": ["procedural_0"], "map_source": "procedural houses (ProcTHOR houses not found)",
    "backend": "gpu", "devices": 1,
    "kernels": {"compile_s": {"eikonal_distance": 1.25, "distance_transform": 0.5},
                "by_kind": {"known_procthor": {
                    "maps": 28, "traversable_share": [0.02, 0.47],
                    "median_ms": {"skfmm_order1": 41.5, "skfmm_order2": 60.25,
                                  "eikonal_distance": 5.75, "scipy_edt": 3.5,
                                  "distance_transform": 1.75},
                    "speedup": {"eikonal_vs_skfmm_order1": 41.5 / 5.75,
                                "eikonal_vs_skfmm_order2": 60.25 / 5.75, "edt_vs_scipy": 2.0},
                    "max_abs_error_m": {"eikonal_vs_skfmm1": 0.00012, "edt_vs_scipy": 0.0},
                    "samples": 20}}},
    "planning_step": {"strategy": "sharded", "replan_interval": 10,
                      "by_batch": {"1": _batch(250.0, 20.0, 0.5, 2.5, 3.0, 1.0),
                                   "64": _batch(250.0, 4.0, 0.125, 0.525, 6.0, 2.0)}},
    "stamp": STAMP}
SIM = {"scenes": ["procedural_0"], "skipped": [], "grid": [272, 304],
       "camera": {"width": 160, "height": 120, "hfov_deg": 79.0}, "machine": "x86_64",
       "jax_devices": ["cuda:0"], "repeats": 5,
       "rows": [{"batch": 1, "render_s": 0.004, "frames_per_s": 250.0, "render_compile_s": 2.5,
                 "step_s": 0.0002, "steps_per_s": 5000.0, "step_compile_s": 0.5},
                {"batch": 16, "render_s": 0.025, "frames_per_s": 640.0, "render_compile_s": 4.5,
                 "step_s": 0.00125, "steps_per_s": 12800.0, "step_compile_s": 0.5}],
       "stamp": STAMP}
PERCEPTION = {
    "scenes": ["procedural_0", "procedural_1"], "skipped": [], "frames_per_stage": 30,
    "image": [160, 120], "torch_threads": 2, "machine": "x86_64", "repeats": 3,
    "rows": [{"batch": 8, "stage_update_s": 0.4, "per_episode_ms": 50.0,
              "without_free_space_per_episode_ms": 31.25, "backend_per_episode_ms": 12.5}],
    "precision_recall": {
        "default": {"chair": {"precision": 0.75, "recall": 0.5, "entities": 4, "objects": 6},
                    "tv": {"precision": math.nan, "recall": 0.0, "entities": 0, "objects": 2}},
        "oracle": {"chair": {"precision": 1.0, "recall": 5 / 6, "entities": 5, "objects": 6}}},
    "backend": "simulated geometry and segmentation", "stamp": STAMP}
EVAL = {"machine": "x86_64, vm", "scenes": "procedural", "episodes": 48, "batch_size": 8,
        "repeats": 3,
        "episodes_per_hour": {"batched_cold": 990.4, "batched_warm": 1031.8, "reference": 112.0},
        "runs": {"batched_warm": [1001.2, 1031.8, 1050.0], "reference": [110.0, 112.0, 113.0]},
        "speedup_warm_vs_reference": 1031.8 / 112.0,
        "mean_steps": {"batched": 226.0, "reference": 311.4},
        "success": {"batched": 0.8958, "reference": 0.5}, "stamp": STAMP}


def _scale_row(source, cache, eph, seconds=True):
    row = {"scenes": source, "episodes": 48, "wall_s": 3600 * 48 / eph, "first_step_s": 9.96,
           "first_record_s": 39.5, "episodes_per_hour": eph, "peak_rss_mb": 1362.8,
           "rss_mb_at_quarters": [1314.0, 1325.6, 1337.9, 1355.2],
           "seconds_at_quarters": [40.2, 80.0, 120.0, 151.0], "rss_curve": [[0.5, 0, 300.0]],
           "houses": int(source.split(":")[1]), "houses_loaded": 10,
           "scene_cache": {"hits": 0, "misses": 10}, "pool_shapes": [[320, 320]],
           "compilations": {"step per pool shape": {"320x320": 1, "320x384": 2},
                            "stage solver crop shapes": ["128x256"]},
           "sr": 0.9, "spl": 0.31, "source": source, "scene_cache_state": cache}
    if not seconds:
        del row["seconds_at_quarters"]
    return row


SCALE = {"stamp": STAMP, "rows": [_scale_row("procedural:10", "cold", 1000.0),
                                  _scale_row("procedural:10", "warm", 1100.0),
                                  _scale_row("procedural:100", "cold", 1200.0),
                                  _scale_row("procedural:100", "warm", 990.0)]}
SWEEP = {"stamp": STAMP, "spec": "configs/sweeps/sigma_theta.yaml", "points": 3, "groups": 1,
         "episodes_per_point": 8, "batch_size": 8, "seed": 0, "repeats": 2, "overrides": [],
         "rows": [{"run": "eval", "episodes": 24, "wall_s": 180.0, "walls_s": [186.0, 174.0],
                   "episodes_per_hour": 480.0},
                  {"run": "sweep", "episodes": 24, "wall_s": 150.0, "walls_s": [152.0, 148.0],
                   "episodes_per_hour": 576.0}],
         "ratio": 1.2}
# a long run: 2,000 episodes; the resident set climbs by 100 MB over the first 500 episodes, then
# by 2 MB per 100 episodes, sampled every 50 episodes
LONG_CURVE = [[5.0 * n, n, 1000.0 + (n / 5 if n <= 500 else 100 + (n - 500) / 50)]
              for n in range(0, 2001, 50)]
LONG = {"stamp": STAMP, "rows": [{**_scale_row("procedural:1000", "cold", 1200.0),
                                  "episodes": 2000, "rss_curve": LONG_CURVE}]}
def _chat_row(concurrency, eph, valid, failures):
    return {"backend": "chat", "concurrency": concurrency, "episodes": 8, "wall_s": 28800 / eph,
            "episodes_per_hour": eph, "sr": 0.5, "spl": 0.2, "errors": 0,
            "requests": {"backend": "chat", "model": "smollm2", "requests": 40,
                         "valid_replies": valid, "cache_hits": 0, "fallbacks": 5,
                         "failures": failures,
                         "latency_s": {"median": 1.5, "p95": 4.3, "max": 6.0},
                         "response_format": "json_object+schema",
                         "response_format_note": "json_schema refused (HTTP 500)",
                         "concurrency": concurrency}}


CHAT = {"stamp": STAMP, "model": "SmolLM2-135M-Instruct.Q4_1.gguf (llama-cpp-python server, 2 "
                                 "threads)", "episodes": 8, "batch_size": 8, "seed": 5,
        "scenes": "procedural", "timeout_s": 60.0, "chat_records_agree": True,
        "rows": [{"backend": "cooccurrence", "concurrency": None, "episodes": 8, "wall_s": 32.0,
                  "episodes_per_hour": 900.0, "sr": 0.75, "spl": 0.25, "errors": 0,
                  "requests": None},
                 _chat_row(1, 60.0, 30, {"timeout after 60 s": 2, "invalid reply (bad mode)": 8}),
                 _chat_row(8, 120.0, 31, {"invalid reply (bad mode)": 8})]}
RAY = {"stamp": STAMP, "episodes": 32, "scenes": "procedural", "batch_size": 8, "seed": 0,
       "max_steps": 500, "repeats": 2, "records_agree": False,
       "two_workers_over_one": 1.8, "one_worker_all_cores_over_local": 0.95,
       "rows": [{"config": c, "ray": r, "cpus_per_worker": n, "episodes_per_hour": e,
                 "start_s": s, "passes": [],
                 "driver_cpu_ms_per_episode": None if r is None else 12.0}
                for c, r, n, e, s in [("local", None, None, 1600.0, 20.0),
                                      ("1 worker x 1 core", "local:1", 1, 1000.0, 30.0),
                                      ("2 workers x 1 core", "local:2", 1, 1800.0, 25.5),
                                      ("1 worker x 2 cores", "local:1", 2, 1520.0, 27.0)]]}
TUNE = {"stamp": STAMP, "decisions": 1000, "recorded": 412, "from_run": "x",
        "groups": [{"decisions": 600, "cells": 1024, "entities": 32},
                   {"decisions": 400, "cells": 4096, "entities": 32}],
        "live_cells": 2_100_000, "prepare_s": 41.0, "compile_s": 6.5,
        "step_s": 0.25, "steps_timed": 10, "reference_step_s": 170.0, "reference_sample": 20,
        "speedup": 680.0}
RESULTS = {"kernels": KERNELS, "sim": SIM, "perception": PERCEPTION, "eval": EVAL,
           "scale": SCALE, "scale-long": LONG, "sweep": SWEEP, "chat": CHAT, "ray": RAY, "tune": TUNE}


def _write_results(folder: Path, names=report.BENCHMARKS) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        path = folder / report.RESULT_FILES.get(name, (f"{name}.json",))[0]
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(RESULTS[name], indent=2))
    return folder


def test_each_table_carries_the_figures_and_ratios_of_its_json():
    rendered = {name: report.render(name, result) for name, result in RESULTS.items()}
    assert all(text.splitlines()[0] == STAMP_LINE for text in rendered.values())
    k = rendered["kernels"]
    assert "compile apart: eikonal_distance 1.25 s, distance_transform 0.50 s" in k
    # maps, n, traversable, eikonal, skfmm 1, skfmm 2, x 1, x 2, EDT, scipy, x scipy, errors
    assert ("| known_procthor | 28 | 2% to 47% | 5.75 | 41.50 | 60.25 | 7.22x | 10.48x "
            "| 1.75 | 3.50 | 2.00x | 0.00012 / 0 |") in k
    assert "strategy sharded, replan every 10 steps" in k
    # B, reference, stage, step, amortised, x amortised, x every step, compile
    assert "| 64 | 250.0 | 4.00 | 0.125 | 0.53 | 476.2x | 60.6x | 8.0 |" in k
    assert "| 1 | 250.0 | 20.00 | 0.500 | 2.50 | 100.0x | 12.2x | 4.0 |" in k
    s = rendered["sim"]
    assert "| B | render (ms/batch) | frames/s | compile (s) | sim step (ms/batch) | steps/s |" in s
    assert "| 16 | 25.0 | 640 | 4.5 | 1.25 | 12800 |" in s and "| 1 | 4.0 | 250 | 2.5 | 0.20 | 5000 |" in s
    p = rendered["perception"]
    assert "| 8 | 50.0 | 31.2 | 12.5 |" in p
    assert "| chair | 0.75 | 0.50 | 1.00 | 0.83 | 6 |" in p
    assert "| tv | nan | 0.00 | nan | nan | 2 |" in p  # no entity, and no oracle score
    e = rendered["eval"]
    assert "| batched, first pass (compiling, or loading the cache) | 990 | 226 | 0.90 |" in e
    assert "| batched, warm | 1032 | 226 | 0.90 |" in e and "| reference | 112 | 311 | 0.50 |" in e
    assert "warm batched / reference: 9.2x" in e
    assert "passes, episodes per hour: warm 1001, 1032, 1050; reference 110, 112, 113" in e
    sc = rendered["scale"]
    # ratios against the first source with the same caches
    assert "| procedural:100 | 100 (10) | cold | 10.0 | 39.5 | 1200 | 1.20x | 1363 | " \
           "1314 / 1326 / 1338 / 1355 | 40 / 80 / 120 / 151 | 3 |" in sc
    assert "| procedural:100 | 100 (10) | warm | 10.0 | 39.5 | 990 | 0.90x |" in sc
    assert "| procedural:10 | 10 (10) | warm | 10.0 | 39.5 | 1100 | 1.00x |" in sc
    assert "memory (MB) of each run" not in sc  # runs of 48 episodes: no slope
    long = rendered["scale-long"]
    assert "| procedural:1000 | 1000 (10) | cold |" in long
    # at 200, 400, ..., 2000 episodes; from 500 on: 1100 to 1130, 2 MB per 100 episodes, in
    # moves of 1 MB per sample: a creep, no step
    assert ("- procedural:1000 (cold caches), 2000 episodes: 1040 / 1080 / 1102 / 1106 / 1110 / "
            "1114 / 1118 / 1122 / 1126 / 1130; after warm-up 1100 to 1130, +20 per 1,000 "
            "episodes; 0 steps of 2 MB or more (+0 MB); between them +20.0 per 1,000 episodes: "
            "grows (below 10 per 1,000 counts as flat)") in long
    # flat but for two steps (a compilation, a house): the slope sees them, the creep does not
    stepped = [[t, n, 1100.0 + 15 * (n >= 1000) + 15 * (n >= 1500)] for t, n, _ in LONG_CURVE]
    line = report.memory_curve({**LONG["rows"][0], "rss_curve": stepped})
    assert "2 steps of 2 MB or more (+30 MB: at 1000 (+15), 1500 (+15) episodes); between " \
           "them +0.0 per 1,000 episodes: flat" in line
    # samples every 250 s; a compilation 3 s before the first step's later sample
    line = report.memory_curve({**LONG["rows"][0], "rss_curve": stepped, "compile_s": [4997.0]})
    assert "2 steps of 2 MB or more (+30 MB, 1 of them with a compilation: at 1000 (+15)" in line
    sw = rendered["sweep"]
    assert "| `mvpnav eval`, 24 episodes | 24 | 180 | 480 |" in sw
    assert "| `mvpnav sweep`, 3 points x 8 episodes (1 group) | 24 | 150 | 576 |" in sw
    assert "sweep / eval: 1.20x (medians of 2; SPEC configs/sweeps/sigma_theta.yaml" in sw
    ch = rendered["chat"]
    assert "| cooccurrence | - | 8 | 900 | 75.0 | 25.0 | - | - | - |" in ch
    assert "| chat | 1 | 8 | 60 | 50.0 | 20.0 | 30 of 40 (75%) | 1.5 / 4.3 | 5 |" in ch
    assert "| chat | 8 | 8 | 120 | 50.0 | 20.0 | 31 of 40 (78%) | 1.5 / 4.3 | 5 |" in ch
    assert "records agree across concurrency" in ch
    assert "Failed attempts: invalid reply (bad mode) 16, timeout after 60 s 2." in ch
    ray = rendered["ray"]
    assert "| 2 workers x 1 core | 1800 | 25.5 | 12 |" in ray
    assert "| local | 1600 | 20.0 | - |" in ray
    assert "one: 1.80x; one worker of both cores over the local run: 0.95x" in ray
    assert "median of 2 alternating pass(es); records DIFFER between runs." in ray
    tune = rendered["tune"]
    assert "| jit + grad + Adam (compiled) | 0.250 |" in tune
    assert "(17 evaluations) | 170.0 |" in tune and "680x the reference" in tune
    assert "1000 decisions (of 412 recorded, tiled), 2,100,000 cells, padded to 2,252,800 in 2 " \
        "groups" in tune


def test_bench_sweep_alternates_the_runs_and_reports_medians_and_their_ratio(tmp_path,
                                                                           monkeypatch):
    """bench sweep, its subprocesses replaced: which runs in which order, the medians, the
    ratio of the sweep's rate to the eval's, and the SPEC named from the repository."""
    from eval.bench import sweep as bench_sweep
    from eval.run.config import CONFIG_DIR

    ran, walls = [], iter([30.0, 180.0, 150.0, 160.0, 200.0])  # warm-up, then the runs

    def timed(command, env):
        what = command[3]
        out = Path(command[command.index("--out") + 1])
        ran.append("warm-up" if out.name == "warm-up" else what)
        assert env["MVPNAV_JAX_CACHE"] == str(tmp_path / "xla")
        out.mkdir(parents=True, exist_ok=True)
        name, run = ("sweep.json", {"run": {"episodes_run": 24}}) if what == "sweep" else (
            "summary.json", {"run": {"episodes_run": int(command[command.index("--episodes")
                                                                 + 1])}})
        (out / name).write_text(json.dumps(run))
        return next(walls)

    monkeypatch.setattr(bench_sweep, "_timed", timed)
    result = bench_sweep.run(CONFIG_DIR / "sweeps" / "sigma_theta.yaml", episodes=8,
                             out=tmp_path, repeats=2)
    assert ran == ["warm-up", "eval", "sweep", "sweep", "eval"]
    rows = {r["run"]: r for r in result["rows"]}
    assert rows["eval"]["walls_s"] == [180.0, 200.0] and rows["eval"]["wall_s"] == 190.0
    assert rows["sweep"]["walls_s"] == [150.0, 160.0] and rows["sweep"]["wall_s"] == 155.0
    assert result["ratio"] == pytest.approx((24 / 155.0) / (24 / 190.0))
    assert result["spec"] == "configs/sweeps/sigma_theta.yaml" and result["points"] == 3
    assert json.loads((tmp_path / "sweep.json").read_text())["ratio"] == result["ratio"]


def test_the_benchmarks_print_the_tables_the_report_draws(tmp_path, monkeypatch, capsys):
    """bench scale, its subprocess runs replaced: the rows it returns, {"stamp", "rows"} in
    scale.json, and the table it prints is the report's."""
    rows = iter(copy.deepcopy(SCALE["rows"][:2]))
    monkeypatch.setattr(scale, "_one_run", lambda *args: next(rows))
    returned = scale.run(["procedural:10"], episodes=48, out=tmp_path / "scale")
    written = json.loads((tmp_path / "scale" / "scale.json").read_text())
    assert set(written) == {"stamp", "rows"} and written["rows"] == returned
    assert [r["scene_cache_state"] for r in returned] == ["cold", "warm"]
    assert report.scale_table(written) in capsys.readouterr().out
    assert written["stamp"]["machine"]["cores"] == os.cpu_count()
    assert main(["bench", "report", "--results", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"## bench scale ({tmp_path / 'scale' / 'scale.json'})" in out
    assert describe(written["stamp"]) in out and "| procedural:10 | 10 (10) | warm |" in out


def test_a_json_from_before_the_stamp_renders_as_not_recorded(tmp_path, capsys):
    old_eval = {k: v for k, v in EVAL.items() if k != "stamp"}
    (tmp_path / "eval.json").write_text(json.dumps(old_eval))
    # an older scale.json: a bare list of rows, without the time to each quarter
    old_rows = [_scale_row("procedural:10", "cold", 1000.0, seconds=False)]
    (tmp_path / "scale.json").write_text(json.dumps(old_rows))
    assert main(["bench", "report", "--results", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("stamp: not recorded") == 2 and "## bench sim" not in out
    assert "| batched, warm | 1032 |" in out and "| procedural:10 | 10 (10) | cold |" in out
    assert "| 1314 / 1326 / 1338 / 1355 | - | 3 |" in out


PROSE_BEFORE = "# Benchmarks\n\nWhat the tables measure.  Trailing spaces stay.  \n\n"
PROSE_BETWEEN = "\n\nThe renderer: <!-- not a bench marker --> and *emphasis*.\n\n"
PROSE_AFTER = "\n\nThe end, without a final newline."


def _doc(kernels="old kernels\n", sim="", scale="\nstale scale table\n"):
    return (PROSE_BEFORE + f"<!-- bench:kernels -->{kernels}<!-- /bench:kernels -->"
            + PROSE_BETWEEN + f"<!-- bench:sim -->{sim}<!-- /bench:sim -->"
            + PROSE_BETWEEN + f"<!-- bench:scale -->{scale}<!-- /bench:scale -->" + PROSE_AFTER)


def test_write_replaces_only_the_marked_regions(tmp_path, capsys):
    results = _write_results(tmp_path / "results", ["sim", "scale", "eval"])
    doc = tmp_path / "benchmarks.md"
    doc.write_text(_doc())
    assert main(["bench", "report", "--results", str(results), "--write", str(doc)]) == 0
    message = capsys.readouterr().out
    assert "wrote sim, scale" in message
    assert "markers with no JSON" in message and "(left as they were): kernels" in message
    assert "results with no marker: eval" in message
    text = doc.read_text()
    sim_block = report.render("sim", SIM)
    scale_block = report.render("scale", SCALE)
    assert text == _doc(sim=f"\n\n{sim_block}\n\n", scale=f"\n\n{scale_block}\n\n")
    # the prose around and between the markers, byte for byte
    assert text.startswith(PROSE_BEFORE + "<!-- bench:kernels -->old kernels\n<!-- /bench:kernels -->"
                           + PROSE_BETWEEN + "<!-- bench:sim -->")
    assert text.endswith("<!-- /bench:scale -->" + PROSE_AFTER)
    assert text.count(PROSE_BETWEEN) == 2 and STAMP_LINE in text
    # writing again changes nothing
    assert main(["bench", "report", "--results", str(results), "--write", str(doc)]) == 0
    assert doc.read_text() == text


def test_check_finds_a_stale_region_and_passes_after_write(tmp_path, capsys):
    results = _write_results(tmp_path / "results")
    doc = tmp_path / "benchmarks.md"
    doc.write_text(_doc())
    args = ["bench", "report", "--results", str(results)]
    assert main(args + ["--check", str(doc)]) == 1
    out = capsys.readouterr().out
    assert "-stale scale table" in out and f"+{STAMP_LINE}" in out and "stale tables" in out
    assert "# Benchmarks" not in out and "The end" not in out  # a short diff: the regions, not the file
    assert doc.read_text() == _doc()  # --check writes nothing
    assert main(args + ["--write", str(doc)]) == 0
    capsys.readouterr()
    assert main(args + ["--check", str(doc)]) == 0
    assert "up to date" in capsys.readouterr().out
    # a newer result makes the region stale again
    newer = copy.deepcopy(SIM)
    newer["rows"][1]["frames_per_s"] = 700.0
    (results / "sim.json").write_text(json.dumps(newer))
    assert main(args + ["--check", str(doc)]) == 1
    out = capsys.readouterr().out
    assert "-| 16 | 25.0 | 640 |" in out and "+| 16 | 25.0 | 700 |" in out


def test_the_stamp_names_the_machine_the_commit_and_the_versions():
    s = stamp()
    m = s["machine"]
    assert m["cores"] == os.cpu_count() and m["backend"] in ("cpu", "gpu", "tpu")
    assert m["device"] and m["devices"] >= 1 and m["arch"]
    assert s["date"].endswith("Z") and s["date"][10] == "T"
    assert {"python", "jax", "numpy"} <= set(s["versions"])
    assert s["commit"] is None or len(s["commit"].split("+")[0]) >= 7
    assert describe(s).startswith("stamp: ") and "jax " in describe(s)
    assert describe(None) == "stamp: not recorded"
    cpu = {**STAMP, "machine": {"arch": "x86_64", "processor": "x86_64", "cores": 2,
                                "backend": "cpu", "device": "cpu", "devices": 2}, "commit": None}
    assert describe(cpu).startswith("stamp: x86_64, 2 cores, jax cpu (2 devices); "
                                    "2025-06-01T12:00:00Z; no git commit; python 3.11.7")


def test_the_commit_is_dirty_with_uncommitted_changes_and_none_outside_git(tmp_path,
                                                                          monkeypatch):
    assert git_commit(tmp_path) is None  # not a checkout
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t",
           "-c", "commit.gpgsign=false"]
    subprocess.run(git + ["init", "-q"], check=True)
    assert git_commit(repo) is None  # no commit yet
    (repo / "a.txt").write_text("one\n")
    subprocess.run(git + ["add", "a.txt"], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "one"], check=True)
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], check=True,
                          capture_output=True, text=True).stdout.strip()
    assert git_commit(repo) == head
    (repo / "new.txt").write_text("untracked\n")
    assert git_commit(repo) == head  # untracked files are no uncommitted change
    (repo / "a.txt").write_text("two\n")
    assert git_commit(repo) == head + "+dirty"
    assert stamp(repo)["commit"] == head + "+dirty"
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))  # no git at all
    assert git_commit(repo) is None


@pytest.mark.parametrize("content, complaint", [
    ("{\"rows\": [", "not valid JSON: Expecting value (line 1, column 11)"),
    ("[1, 2]", "a bench sim result is a JSON object, this file holds a list"),
    ("{\"stamp\": null}", "not a bench sim result: missing key 'rows'"),
    ("{\"rows\": [{\"batch\": 1, \"render_s\": \"fast\"}]}", "not a bench sim result"),
    ("{\"rows\": [], \"stamp\": \"today\"}", "stamp is a str, not an object"),
])
def test_a_malformed_json_is_an_error_that_names_the_file(tmp_path, capsys, content, complaint):
    (tmp_path / "sim.json").write_text(content)
    assert main(["bench", "report", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"mvpnav: error: {tmp_path / 'sim.json'}: " in err and complaint in err


def test_a_marker_opened_and_not_closed_is_an_error(tmp_path, capsys):
    results = _write_results(tmp_path / "results", ["sim"])
    doc = tmp_path / "benchmarks.md"
    for text, complaint in [
            ("intro\n<!-- bench:sim -->\nold\n", "<!-- bench:sim --> is opened and not closed"),
            ("<!-- bench:kernels -->\n<!-- bench:sim --><!-- /bench:sim -->\n",
             "<!-- bench:kernels --> is opened and not closed (the next marker is "
             "<!-- bench:sim --> on line 2)"),
            ("x\n\n<!-- /bench:sim -->", ":3: <!-- /bench:sim --> closes a marker that was not opened"),
            ("<!-- bench:typo --><!-- /bench:typo -->", "<!-- bench:typo --> names no benchmark")]:
        doc.write_text(text)
        for flag in ("--write", "--check"):
            assert main(["bench", "report", "--results", str(results), flag, str(doc)]) == 2
            err = capsys.readouterr().err
            assert str(doc) in err and complaint in err, err
            assert doc.read_text() == text
    assert main(["bench", "report", "--results", str(tmp_path / "none")]) == 2
    assert "no benchmark results in" in capsys.readouterr().err
