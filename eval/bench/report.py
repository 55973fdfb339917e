"""``mvpnav bench report``: the benchmarks' markdown tables, from their JSON results.

The tables are drawn here, one function per benchmark (``TABLES``), and each benchmark prints
its own with the same function, so a table in the docs is the table the benchmark printed. They
live in this module rather than in the benchmarks so that drawing them imports neither JAX nor
torch.

Without ``write`` or ``check`` the tables are printed. ``write=FILE`` replaces what lies between
``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->`` in FILE with a stamp line (machine, date,
commit, versions) and the table of NAME's JSON, and leaves the rest of FILE as it was;
``check=FILE`` exits 1 (with a diff) when those regions differ from what ``write`` would put
there. A malformed JSON or a marker opened and not closed is an error (exit 2).
"""
from __future__ import annotations

import difflib
import json
import math
import re
from pathlib import Path

from eval.bench.stamp import describe

__all__ = ["BENCHMARKS", "RESULT_FILES", "TABLES", "ReportError", "kernels_table", "sim_table",
           "perception_table", "eval_table", "scale_table", "memory_curve", "sweep_table",
           "chat_table", "ray_table", "tune_table",
           "result_path", "load", "render", "splice", "main"]

BENCHMARKS = ("kernels", "sim", "perception", "eval", "scale", "scale-long", "sweep", "chat",
              "ray", "tune")
# where each one's JSON lies in the results folder (the first found); scale-long is a long
# bench scale run (--out bench-results/scale-long), drawn as scale's table
RESULT_FILES = {"scale": ("scale/scale.json", "scale.json"),
                "scale-long": ("scale-long/scale.json",),
                "sweep": ("sweep/sweep.json", "sweep.json"),
                "chat": ("chat/chat.json", "chat.json"),
                "ray": ("ray/ray.json", "ray.json"),
                "tune": ("tune/tune.json", "tune.json")}


class ReportError(ValueError):
    """A result or a docs file that cannot be reported (``mvpnav`` exits 2)."""


# --- the tables, one per benchmark (each benchmark prints its own with these) -------------------

def kernels_single_table(k: dict) -> str:
    """Single-map kernel times per map kind, ratios and errors (``result["kernels"]``)."""
    comp = k["compile_s"]
    lines = [f"single map, medians (compile apart: eikonal_distance {comp['eikonal_distance']:.2f} s, "
             f"distance_transform {comp['distance_transform']:.2f} s):", "",
             "| maps | n | traversable | eikonal (ms) | skfmm 1 (ms) | skfmm 2 (ms) "
             "| x skfmm 1 | x skfmm 2 | EDT (ms) | scipy (ms) | x scipy | max error eik / EDT (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind, row in k["by_kind"].items():
        ms, x, err = row["median_ms"], row["speedup"], row["max_abs_error_m"]
        lo, hi = row["traversable_share"]
        lines.append(
            f"| {kind} | {row['maps']} | {lo:.0%} to {hi:.0%} | {ms['eikonal_distance']:.2f} "
            f"| {ms['skfmm_order1']:.2f} | {ms['skfmm_order2']:.2f} | {x['eikonal_vs_skfmm_order1']:.2f}x "
            f"| {x['eikonal_vs_skfmm_order2']:.2f}x | {ms['distance_transform']:.2f} | {ms['scipy_edt']:.2f} "
            f"| {x['edt_vs_scipy']:.2f}x | {err['eikonal_vs_skfmm1']:.2g} / {err['edt_vs_scipy']:.2g} |")
    return "\n".join(lines)


def kernels_planning_table(p: dict) -> str:
    """The batched planning step per episode against the reference (``result["planning_step"]``)."""
    lines = [f"planning step per episode (strategy {p['strategy']}, replan every "
             f"{p['replan_interval']} steps):", "",
             "| B | reference (ms) | stage (ms) | step (ms) | amortised (ms) | x amortised "
             "| x stage + step every step | compile (s) |", "|---|---|---|---|---|---|---|---|"]
    for B, row in p["by_batch"].items():
        ms, sp = row["per_episode_ms"], row["speedup_vs_reference"]
        comp = sum(row["compile_s"].values())
        lines.append(f"| {B} | {ms['reference_full_recompute']:.1f} | {ms['plan_stage']:.2f} | "
                     f"{ms['plan_step']:.3f} | {ms['amortised_step']:.2f} | "
                     f"{sp['amortised_step']:.1f}x | {sp['stage_and_step_every_step']:.1f}x | "
                     f"{comp:.1f} |")
    return "\n".join(lines)


def kernels_table(result: dict) -> str:
    return kernels_single_table(result["kernels"]) + "\n\n" + \
        kernels_planning_table(result["planning_step"])


def sim_table(result: dict) -> str:
    lines = ["| B | render (ms/batch) | frames/s | compile (s) | sim step (ms/batch) | steps/s |",
             "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['batch']} | {1e3 * r['render_s']:.1f} | {r['frames_per_s']:.0f} | "
                     f"{r['render_compile_s']:.1f} | {1e3 * r['step_s']:.2f} | "
                     f"{r['steps_per_s']:.0f} |")
    return "\n".join(lines)


def perception_table(result: dict) -> str:
    lines = ["| B | stage update, ms per episode | without the free-space rays | simulated "
             "backends, ms per episode |", "|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['batch']} | {r['per_episode_ms']:.1f} | "
                     f"{r['without_free_space_per_episode_ms']:.1f} | "
                     f"{r['backend_per_episode_ms']:.1f} |")
    scores = result["precision_recall"]
    lines += ["", "GSSL per category (confirmed entities vs objects seen in >= 3 frames):", "",
              "| category | precision (default) | recall (default) | precision (oracle) | "
              "recall (oracle) | objects |", "|---|---|---|---|---|---|"]
    for cat, d in scores["default"].items():
        o = scores["oracle"].get(cat, {"precision": math.nan, "recall": math.nan})
        lines.append(f"| {cat} | {d['precision']:.2f} | {d['recall']:.2f} | "
                     f"{o['precision']:.2f} | {o['recall']:.2f} | {d['objects']} |")
    return "\n".join(lines)


def eval_table(row: dict) -> str:
    rates, steps, sr = row["episodes_per_hour"], row["mean_steps"], row["success"]
    lines = ["| loop | episodes per hour | mean steps | SR |", "|---|---|---|---|",
             f"| batched, first pass (compiling, or loading the cache) | "
             f"{rates['batched_cold']:.0f} | {steps['batched']:.0f} | {sr['batched']:.2f} |",
             f"| batched, warm | {rates['batched_warm']:.0f} | {steps['batched']:.0f} | "
             f"{sr['batched']:.2f} |",
             f"| reference | {rates['reference']:.0f} | {steps['reference']:.0f} | "
             f"{sr['reference']:.2f} |",
             "", f"warm batched / reference: {row['speedup_warm_vs_reference']:.1f}x"]
    runs = row.get("runs", {})
    if row.get("repeats", 1) > 1 and runs:
        lines.append("passes, episodes per hour: warm "
                     + ", ".join(f"{x:.0f}" for x in runs["batched_warm"])
                     + "; reference " + ", ".join(f"{x:.0f}" for x in runs["reference"]))
    log = row.get("action_log")
    if log:
        lines.append(f"action logs: {1e6 * log['seconds'] / max(log['steps'], 1):.2f} us per "
                     f"step logged, {100.0 * log['share_of_warm_pass']:.3f}% of a warm pass")
    return "\n".join(lines)


def scale_table(result: dict | list) -> str:
    """``result``: ``{"rows": [...]}`` (or the bare list of rows an older scale.json holds);
    ratios are against the first source with the same caches."""
    rows = result["rows"] if isinstance(result, dict) else result
    lines = ["| source | houses (loaded) | caches | first step (s) | first record (s) | "
             "episodes per hour | vs first source | peak memory (MB) | "
             "memory at 25/50/75/100% (MB) | time to 25/50/75/100% (s) | step compilations |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    base = {r["scene_cache_state"]: r for r in rows if r["source"] == rows[0]["source"]}
    for r in rows:
        first = base.get(r["scene_cache_state"])
        ratio = f"{r['episodes_per_hour'] / first['episodes_per_hour']:.2f}x" if first else "-"
        steps = sum(r["compilations"]["step per pool shape"].values())
        reached = (" / ".join(f"{t:.0f}" for t in r["seconds_at_quarters"])
                   if "seconds_at_quarters" in r else "-")  # not in a scale.json before them
        lines.append(f"| {r['source']} | {r['houses']} ({r['houses_loaded']}) | "
                     f"{r['scene_cache_state']} | {r['first_step_s']:.1f} | "
                     f"{r['first_record_s']:.1f} | {r['episodes_per_hour']:.0f} | {ratio} | "
                     f"{r['peak_rss_mb']:.0f} | "
                     f"{' / '.join(f'{m:.0f}' for m in r['rss_mb_at_quarters'])} | "
                     f"{reached} | {steps} |")
    curves = [line for r in rows if (line := memory_curve(r))]
    if curves:
        lines += ["", f"memory (MB) of each run of {LONG_RUN} episodes or more at every tenth of "
                      "its episodes; after warm-up (the last three quarters of the episodes) its "
                      "range, its least-squares slope, its steps and its creep between them:", ""]
        lines += curves
    return "\n".join(lines)


LONG_RUN = 500  # episodes: a shorter run's slope per 1,000 episodes says nothing
# MB between two samples of the curve (10 s, a few episodes) from which a move counts as a step
# (a kernel compiled for a new shape, a house loaded) rather than the creep a per-episode cost
# (records, samples, caches, plots) would make
STEP_MB = 2.0
# MB per 1,000 episodes of creep after warm-up below which a run's memory counts as flat: at this
# rate a run of 30,000 episodes would grow by less than 300 MB
FLAT_SLOPE = 10.0


def memory_curve(row: dict) -> str | None:
    """One line for a run of ``LONG_RUN`` episodes or more, from its ``rss_curve`` of (seconds,
    records, MB) samples: the resident set at each tenth of ``row``'s episodes and, over the last
    three quarters (after warm-up), its range, its least-squares slope in MB per 1,000 episodes,
    its steps (moves of ``STEP_MB`` or more between two samples; with ``compile_s``, the seconds
    at which the run compiled, how many came with a compilation) and its creep between the steps
    per 1,000 episodes, flat below ``FLAT_SLOPE``. None for a shorter run or a curve that does not
    reach every tenth."""
    curve, done = row.get("rss_curve") or [], row["episodes"]
    if done < LONG_RUN:
        return None
    end = next((i for i, (_, n, _) in enumerate(curve) if n >= done), len(curve) - 1)
    curve = curve[:end + 1]  # not the report written after the last record, nor the exit
    if not curve:
        return None
    # the last tenth: the first sample with every record, or the last before the run ended
    tenths = [next((m for _, n, m in curve if n >= q * done / 10), None) for q in range(1, 10)]
    tenths.append(curve[-1][2])
    timed = [(t, n, m) for t, n, m in curve if n >= done / 4]
    after = [(n, m) for _, n, m in timed]
    if None in tenths or len(after) < 2 or after[-1][0] == after[0][0]:
        return None
    mean_n = sum(n for n, _ in after) / len(after)
    mean_m = sum(m for _, m in after) / len(after)
    spread = sum((n - mean_n) ** 2 for n, _ in after)
    slope = 1000 * sum((n - mean_n) * (m - mean_m) for n, m in after) / spread if spread else 0.0
    low, high = min(m for _, m in after), max(m for _, m in after)
    moves = [(t1, t2, n2, m2 - m1) for (t1, _, m1), (t2, n2, m2) in zip(timed, timed[1:])]
    steps = [(t1, t2, n2, dm) for t1, t2, n2, dm in moves if abs(dm) >= STEP_MB]
    creep = 1000 * sum(dm for *_, dm in moves if abs(dm) < STEP_MB) / (after[-1][0] - after[0][0])
    compiles = row.get("compile_s")
    # a step "with a compilation": one ended between the two samples or in the 10 s before
    with_compile = ("" if compiles is None else
                    f", {sum(any(t1 - 10.0 < c <= t2 for c in compiles) for t1, t2, *_ in steps)} "
                    "of them with a compilation")
    listed = ", ".join(f"{n} ({dm:+.0f})" for _, _, n, dm in steps)
    return (f"- {row['source']} ({row['scene_cache_state']} caches), {done} episodes: "
            f"{' / '.join(f'{m:.0f}' for m in tenths)}; after warm-up {low:.0f} to {high:.0f}, "
            f"{slope:+.0f} per 1,000 episodes; {len(steps)} steps of {STEP_MB:.0f} MB or more "
            f"({sum(dm for *_, dm in steps):+.0f} MB{with_compile}"
            f"{': at ' + listed + ' episodes' if steps else ''}); between them "
            f"{creep:+.1f} per 1,000 episodes: {'flat' if creep < FLAT_SLOPE else 'grows'} "
            f"(below {FLAT_SLOPE:.0f} per 1,000 counts as flat)")


def sweep_table(result: dict) -> str:
    """A sweep of K points x E episodes against one eval of K x E: medians and the ratio."""
    k, e = result["points"], result["episodes_per_point"]
    what = {"eval": f"`mvpnav eval`, {k * e} episodes",
            "sweep": f"`mvpnav sweep`, {k} points x {e} episodes ({result['groups']} "
                     f"group{'s' if result['groups'] != 1 else ''})"}
    lines = ["| run | episodes | wall time (s) | episodes per hour |", "|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {what[r['run']]} | {r['episodes']} | {r['wall_s']:.0f} | "
                     f"{r['episodes_per_hour']:.0f} |")
    lines += ["", f"sweep / eval: {result['ratio']:.2f}x (medians of {result['repeats']}; "
                  f"SPEC {result['spec']}, batch {result['batch_size']})"]
    return "\n".join(lines)


def chat_table(result: dict) -> str:
    """The chat backend on a real model against the co-occurrence prior, same episodes."""
    lines = ["| backend | requests in flight | episodes | episodes per hour | SR | SPL | "
             "valid replies | latency median / p95 (s) | fallbacks |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        q = r["requests"]
        if q is None:
            served = "-", "-", "-"
        else:
            share = f"{q['valid_replies']} of {q['requests']}" + (
                f" ({100.0 * q['valid_replies'] / q['requests']:.0f}%)" if q["requests"] else "")
            lat = q["latency_s"]
            served = (share, "-" if lat is None else f"{lat['median']:.1f} / {lat['p95']:.1f}",
                      str(q["fallbacks"]))
        sr = "-" if r["sr"] is None else f"{100.0 * r['sr']:.1f}"
        spl = "-" if r["spl"] is None else f"{100.0 * r['spl']:.1f}"
        lines.append(f"| {r['backend']} | {r['concurrency'] or '-'} | {r['episodes']} | "
                     f"{r['episodes_per_hour']:.0f} | {sr} | {spl} | {served[0]} | {served[1]} | "
                     f"{served[2]} |")
    failures: dict[str, int] = {}
    for r in result["rows"]:
        for reason, n in ((r["requests"] or {}).get("failures") or {}).items():
            failures[reason] = failures.get(reason, 0) + n
    steps = f", at most {result['max_steps']} steps" if result.get("max_steps") else ""
    lines += ["", f"Model: {result['model']}; {result['episodes']} episodes{steps}, batch "
                  f"{result['batch_size']}, seed {result['seed']}, timeout "
                  f"{result['timeout_s']:g} s. Chat runs' records "
                  + ("agree" if result["chat_records_agree"] else "differ")
                  + " across concurrency. Failed attempts: "
                  + (", ".join(f"{k} {v}" for k, v in sorted(failures.items())) or "none") + "."]
    return "\n".join(lines)


def ray_table(result: dict) -> str:
    """Episodes per hour in this process and on a local Ray cluster, same episodes."""
    lines = ["| run | episodes per hour (first record to last) | start-up to the first record "
             "(s) | driver CPU per episode (ms) |", "|---|---|---|---|"]
    for r in result["rows"]:
        cpu = r.get("driver_cpu_ms_per_episode")
        lines.append(f"| {r['config']} | {r['episodes_per_hour']:.0f} | {r['start_s']:.1f} | "
                     f"{'-' if cpu is None else f'{cpu:.0f}'} |")
    lines += ["", f"Two workers of one core over one: {result['two_workers_over_one']:.2f}x; one "
                  f"worker of both cores over the local run: "
                  f"{result['one_worker_all_cores_over_local']:.2f}x. {result['episodes']} "
                  f"episodes ({result['scenes']}, at most {result['max_steps']} steps), batch "
                  f"{result['batch_size']}, seed {result['seed']}, median of "
                  f"{result['repeats']} alternating pass(es); records "
                  + ("equal in every run." if result["records_agree"] else "DIFFER between runs.")]
    return "\n".join(lines)


def tune_table(result: dict) -> str:
    """One optimisation step of ``mvpnav tune`` (value, gradient, Adam) against numpy with
    central differences, per step over the same decisions."""
    lines = ["| step over the decisions | seconds |", "|---|---|",
             f"| jit + grad + Adam (compiled) | {result['step_s']:.3f} |",
             f"| numpy objective, gradient by central differences (17 evaluations) | "
             f"{result['reference_step_s']:.1f} |", "",
             f"{result['decisions']} decisions (of {result['recorded']} recorded"
             f"{', tiled' if result['recorded'] < result['decisions'] else ''}), "
             f"{result['live_cells']:,} cells, padded to "
             f"{sum(g['decisions'] * g['cells'] for g in result['groups']):,} in "
             f"{len(result['groups'])} groups; median of {result['steps_timed']} steps; "
             f"{result['reference_step_s'] / result['step_s']:.0f}x the reference (timed on "
             f"{result['reference_sample']} decisions, scaled); compilation "
             f"{result['compile_s']:.1f} s, preparing the decisions {result['prepare_s']:.1f} s."]
    return "\n".join(lines)


TABLES = {"kernels": kernels_table, "sim": sim_table, "perception": perception_table,
          "eval": eval_table, "scale": scale_table, "scale-long": scale_table,
          "sweep": sweep_table, "chat": chat_table, "ray": ray_table, "tune": tune_table}


# --- results ----------------------------------------------------------------------------------

def result_path(results: Path, name: str) -> Path | None:
    """Where ``name``'s JSON lies in ``results`` (``RESULT_FILES``, else NAME.json); None when it
    is not there."""
    candidates = [Path(results) / f for f in RESULT_FILES.get(name, (f"{name}.json",))]
    return next((p for p in candidates if p.is_file()), None)


def load(path: Path, name: str) -> dict:
    """A benchmark's JSON as an object (an older scale.json, a bare list of rows, becomes
    ``{"rows": [...]}``, with no stamp)."""
    try:
        result = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not valid JSON: {err.msg} (line {err.lineno}, column "
                          f"{err.colno})") from None
    except UnicodeDecodeError as err:
        raise ReportError(f"{path}: not valid JSON: {err}") from None
    if name in ("scale", "scale-long") and isinstance(result, list):
        result = {"rows": result}
    if not isinstance(result, dict):
        raise ReportError(f"{path}: a bench {name} result is a JSON object, this file holds a "
                          f"{type(result).__name__}")
    return result


def render(name: str, result: dict, path: Path | str = "result") -> str:
    """The stamp line and the table of ``name``'s result (``path`` names it in errors)."""
    try:
        return describe(result.get("stamp")) + "\n\n" + TABLES[name](result)
    except KeyError as err:
        raise ReportError(f"{path}: not a bench {name} result: missing key "
                          f"{err.args[0]!r}") from None
    except (TypeError, ValueError, AttributeError, IndexError, ZeroDivisionError) as err:
        raise ReportError(f"{path}: not a bench {name} result: {err}") from None


def render_all(results: Path) -> dict[str, tuple[Path, str]]:
    """``{name: (json path, stamp line and table)}`` for each benchmark with a JSON in
    ``results``."""
    found = {}
    for name in BENCHMARKS:
        path = result_path(results, name)
        if path is not None:
            found[name] = (path, render(name, load(path, name), path))
    return found


# --- the docs file ----------------------------------------------------------------------------

MARKER = re.compile(r"<!--\s*(/?)bench:([A-Za-z0-9_.-]+)\s*-->")


def regions(text: str, path: Path | str = "file") -> list[tuple[str, int, int]]:
    """``(name, start, end)`` of what lies between each pair of markers in ``text``."""
    found, open_ = [], None
    for m in MARKER.finditer(text):
        closing, name = bool(m.group(1)), m.group(2)
        line = text.count("\n", 0, m.start()) + 1
        if name not in BENCHMARKS:
            raise ReportError(f"{path}:{line}: {m.group(0)} names no benchmark (one of "
                              f"{', '.join(BENCHMARKS)})")
        if open_ is None and closing:
            raise ReportError(f"{path}:{line}: {m.group(0)} closes a marker that was not opened")
        if open_ is not None and not (closing and name == open_[0]):
            raise ReportError(f"{path}:{open_[2]}: <!-- bench:{open_[0]} --> is opened and not "
                              f"closed (the next marker is {m.group(0)} on line {line})")
        if closing:
            found.append((name, open_[1], m.start()))
            open_ = None
        else:
            open_ = (name, m.end(), line)
    if open_ is not None:
        raise ReportError(f"{path}:{open_[2]}: <!-- bench:{open_[0]} --> is opened and not closed")
    return found


def splice(text: str, blocks: dict[str, str], path: Path | str = "file"
           ) -> tuple[str, list[str], list[str]]:
    """``text`` with each marked region whose benchmark is in ``blocks`` replaced by its block;
    (new text, the names written, the names of markers with no block, left as they were)."""
    out, last, written, missing = [], 0, [], []
    for name, start, end in regions(text, path):
        if name not in blocks:
            missing.append(name)
            continue
        out += [text[last:start], "\n\n" + blocks[name] + "\n\n"]
        last = end
        written.append(name)
    return "".join(out) + text[last:], written, missing


def _names(names) -> str:
    return ", ".join(dict.fromkeys(names)) or "none"


def main(results: Path = Path("bench-results"), write: Path | None = None,
         check: Path | None = None, out=print) -> int:
    """Print the tables, or write them into ``write``, or compare them with ``check``'s (1 when
    they differ); a bad JSON or docs file raises ``ReportError``."""
    if write is not None and check is not None:
        raise ReportError("give --write or --check, not both")
    found = render_all(results)
    if write is None and check is None:
        if not found:
            raise FileNotFoundError(f"no benchmark results in {results} (looked for "
                                    f"{', '.join(f'{n}.json' for n in BENCHMARKS)})")
        out("\n\n".join(f"## bench {name} ({path})\n\n{block}"
                        for name, (path, block) in found.items()))
        return 0
    target = Path(write if write is not None else check)
    text = target.read_text()
    new, written, missing = splice(text, {n: b for n, (_, b) in found.items()}, target)
    unplaced = [n for n in found if n not in written]
    if write is not None:
        if new != text:
            target.write_text(new)
        out(f"{target}: wrote {_names(written)}; markers with no JSON in {results} (left as "
            f"they were): {_names(missing)}"
            + (f"; results with no marker: {_names(unplaced)}" if unplaced else ""))
        return 0
    if new == text:
        out(f"{target}: the tables of {_names(written)} are up to date"
            + (f"; markers with no JSON in {results}: {_names(missing)}" if missing else ""))
        return 0
    diff = difflib.unified_diff(text.splitlines(keepends=True), new.splitlines(keepends=True),
                                str(target), f"{target} (from {results})", n=1)
    out("".join(diff).rstrip("\n"))
    out(f"{target}: stale tables; run mvpnav bench report --results {results} --write {target}")
    return 1
