"""Results of an evaluation run: the summary, terminal and markdown tables, and the report's plots.

Per-episode records are dicts, one JSON line each in ``episodes.jsonl``, with at least:
``episode_id`` (str), ``scene_id`` (str), ``object_category`` (str), ``success`` (0.0 or 1.0),
``spl``, ``soft_spl``, ``distance_to_goal`` (metres), ``num_steps``, ``path_length``,
``geodesic_distance``, ``collisions``, ``stop_reason`` ("stop", "max_steps", "error", ...),
``error`` (str or None) and ``fallbacks`` (list of str). A record with a non-null ``error`` (a
malformed scene or episode) has null metrics and counts as an error, not as an episode.

Aggregation sorts the records by ``(scene_id, episode_id)`` and sums with ``math.fsum``, so the
summary does not depend on the order in which episodes finished.

Plots use matplotlib's Agg canvas directly (no pyplot state). Map panels draw in world metres:
a top-down image from ``eval.world.drawing.topdown_image`` has +y up (its row 0 is the map's top row,
the grid's last), so it is shown with ``origin="upper"``; planner layers ``f32[H, W]`` are in grid
order (row ``i = (y - y0) / cell``, column ``j = (x - x0) / cell``, as ``GridSpec.world_to_cell``),
so they are shown with ``origin="lower"``. Either way a world point ``(x, y)`` is plotted at
``(x, y)`` and lands on its cell.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patheffects import Normal, Stroke

from eval.run.output_folder import writing

__all__ = ["METRICS", "ABLATION_ORDER", "PATH_COLOUR", "summarize", "results_table",
           "write_summary", "write_report", "ablation_table", "trajectory_sample",
           "plot_trajectories", "plot_value_layers", "plot_per_category"]

METRICS = ("success", "spl", "soft_spl", "distance_to_goal")
# The paper's Table "Ablation Results": (ablation name, row label), in its order.
ABLATION_ORDER = (("no_sem_reproj", "w/o Sem. Re-proj."),
                  ("no_explore_memory", "w/o explore memory"),
                  ("no_llm_rating", "w/o LLM rating"),
                  ("full", "full MVP-Nav"))
PATH_COLOUR = "#ff8c00"  # trajectories, drawn with a black outline to stand out on any category
_START_COLOUR, _END_COLOUR, _GOAL_COLOUR = "#1e78ff", "#ffd400", "#e62828"
_LAYERS = ("semantic", "directional", "traversability", "total")


# ---------------------------------------------------------------------------------------------
# Summary.

def _mean(values: Sequence[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


def _metric_means(records: Sequence[dict]) -> dict:
    return {m: _mean([float(r[m]) for r in records]) for m in METRICS}


def summarize(records: Iterable[dict], protocol: dict, config: dict,
              notes: dict | None = None) -> dict:
    """Aggregate per-episode records into a run summary (plain JSON types).

    Args:
      records: per-episode records (module docstring), in any order.
      protocol: the protocol's fields (``Protocol.as_dict()``).
      config: the run's config (``eval.run.config.config_to_dict``).
      notes: free-form facts for the report, e.g. what the simulated backends stand in for.

    Returns:
      ``success``, ``spl``, ``soft_spl``, ``distance_to_goal``: means over the records without
      error (None if there are none); ``num_episodes`` (without error), ``num_errors``,
      ``errors`` [{scene_id, episode_id, error}], ``num_fallbacks`` (fallback events in all),
      ``fallback_counts`` {kind: count}, ``stop_reasons`` {reason: count}, ``per_category``
      {category: {num_episodes, success, spl, soft_spl, distance_to_goal}} sorted by name,
      ``mean_num_steps``, ``protocol``, ``config``, ``notes``.
    """
    ordered = sorted(records, key=lambda r: (str(r["scene_id"]), str(r["episode_id"])))
    ok = [r for r in ordered if r.get("error") is None]
    failed = [r for r in ordered if r.get("error") is not None]
    by_category: dict[str, list[dict]] = {}
    for r in ok:
        by_category.setdefault(str(r["object_category"]), []).append(r)
    fallbacks = Counter(f for r in ordered for f in (r.get("fallbacks") or ()))
    return {
        **_metric_means(ok),
        "num_episodes": len(ok),
        "num_errors": len(failed),
        "errors": [{"scene_id": r["scene_id"], "episode_id": r["episode_id"], "error": r["error"]}
                   for r in failed],
        "num_fallbacks": sum(fallbacks.values()),
        "fallback_counts": dict(sorted(fallbacks.items())),
        "stop_reasons": dict(sorted(Counter(str(r.get("stop_reason")) for r in ordered).items())),
        "per_category": {c: {"num_episodes": len(rs), **_metric_means(rs)}
                         for c, rs in sorted(by_category.items())},
        "mean_num_steps": _mean([float(r["num_steps"]) for r in ok]),
        "protocol": dict(protocol),
        "config": dict(config),
        "notes": dict(notes or {}),
    }


# ---------------------------------------------------------------------------------------------
# Tables.

def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"


def _metres(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _row(name: str, s: dict) -> list[str]:
    return [name, _pct(s["success"]), _pct(s["spl"]), _pct(s["soft_spl"]),
            _metres(s["distance_to_goal"]), str(s["num_episodes"])]


_HEADER = ["", "SR (%)", "SPL (%)", "Soft-SPL (%)", "DTG (m)", "episodes"]


def results_table(summary: dict) -> str:
    """A fixed-width text table for the terminal: the run's SR, SPL, Soft-SPL (percent), DTG
    (metres) and episodes, then one indented row per category."""
    rows = [_row("all", summary)] + [_row(f"  {c}", s) for c, s in summary["per_category"].items()]
    widths = [max(len(r[k]) for r in rows + [_HEADER]) for k in range(len(_HEADER))]
    lines = ["  ".join(cell.ljust(w) if k == 0 else cell.rjust(w)
                       for k, (cell, w) in enumerate(zip(r, widths))) for r in [_HEADER] + rows]
    lines.insert(1, "-" * len(lines[0]))
    tail = f"errors: {summary['num_errors']}  fallbacks: {summary['num_fallbacks']}"
    return "\n".join(lines + [tail])


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def ablation_table(results: Mapping[str, dict],
                   records: Mapping[str, Sequence[dict]] | None = None) -> str:
    """Markdown in the form of the paper's Table "Ablation Results".

    Args:
      results: ablation name -> its summary (``summarize``). Rows follow ``ABLATION_ORDER``, then
        any other names in the mapping's order (``oracle_perception`` -> "oracle perception");
        names not present are skipped.
      records: ablation name -> its per-episode records (the runs share their episodes); given,
        SR, SPL and Soft-SPL get 95% bootstrap intervals, and two columns the paired difference
        of each row's SR and SPL to the first row's, with its interval (``eval.run.stats``).

    Returns:
      Columns Module | SR (%) | SPL (%) | Soft-SPL (%) | Episodes (and, with ``records``, ΔSR
      and ΔSPL against the first row); the best SR and the best SPL over the rows shown are bold
      (every row that ties).
    """
    from eval.run.stats import compare_runs

    labels = dict(ABLATION_ORDER)
    names = [n for n, _ in ABLATION_ORDER if n in results]
    names += [n for n in results if n not in labels]
    best = {m: max((results[n][m] for n in names if results[n][m] is not None), default=None)
            for m in ("success", "spl")}
    stats = None
    if records is not None and names:
        stats = compare_runs({n: records[n] for n in names}, ("success", "spl", "soft_spl"))

    def interval(ci) -> str:
        return "" if ci is None else f" [{_pct(ci[0])}, {_pct(ci[1])}]"

    def cell(name: str, metric: str) -> str:
        v = results[name][metric]
        text = _pct(v)
        text = f"**{text}**" if metric in best and v is not None and v == best[metric] else text
        if stats is not None and v is not None:
            text += interval(stats[name]["ci95"][metric])
        return text

    def diff(name: str, metric: str) -> str:
        d = stats[name]["vs_first"].get(metric)
        if d is None or d["diff"] is None:
            return "-"
        left = f" ({d['left_out']} left out)" if d["left_out"] else ""
        return f"{100.0 * d['diff']:+.1f}{interval(d['ci95'])}{left}"

    header = ["Module", "SR (%)", "SPL (%)", "Soft-SPL (%)", "Episodes"]
    rows = [[labels.get(n, n.replace("_", " ")), cell(n, "success"), cell(n, "spl"),
             cell(n, "soft_spl"), str(results[n]["num_episodes"])] for n in names]
    if stats is None:
        return _md_table(header, rows)
    first = labels.get(names[0], names[0].replace("_", " "))
    header += [f"ΔSR vs {first}", f"ΔSPL vs {first}"]
    rows = [row + [diff(n, "success"), diff(n, "spl")] for row, n in zip(rows, names)]
    return (_md_table(header, rows) + "\n\nMeans with 95% bootstrap intervals over the "
            f"episodes; Δ: the row minus the first row ({first}), paired by episode.")


# ---------------------------------------------------------------------------------------------
# Files.

def write_summary(out_dir: str | Path, summary: dict) -> Path:
    """Write ``summary.json`` into ``out_dir`` (created); returns its path."""
    path = Path(out_dir) / "summary.json"
    with writing(path, "the summary"):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=2) + "\n")
    return path


def write_report(out_dir: str | Path, summary: dict, plots: Mapping[str, str | Path],
                 videos: Mapping[str, str] | None = None, records: list[dict] | None = None
                 ) -> Path:
    """Write ``report.md`` into ``out_dir``: protocol, results, per category, notes, errors and
    fallbacks, the failed episodes, the plots, the videos and the config.

    Args:
      plots: caption -> image file, absolute or relative to ``out_dir`` (not to the working
        folder). Existing files are embedded as links relative to ``out_dir``; a missing one is
        listed as not written.
      videos: episode key ("scene/episode") -> its video, relative to ``out_dir``.
      records: the run's records: every failed episode (no success, no error) is listed with
        its stop reason and the command that replays it.

    Returns:
      The report's path.
    """
    out_dir = Path(out_dir)
    with writing(out_dir / "report.md", "the report"):
        out_dir.mkdir(parents=True, exist_ok=True)
    proto = summary["protocol"]
    steps = "-" if summary["mean_num_steps"] is None else f"{summary['mean_num_steps']:.1f}"
    parts = [f"# MVP-Nav evaluation: protocol {proto.get('name', '?')}",
             "## Protocol", _md_table(["field", "value"], [[k, str(v)] for k, v in proto.items()]),
             "## Results",
             _md_table(_HEADER[1:] + ["errors", "mean steps"],
                       [_row("", summary)[1:] + [str(summary["num_errors"]), steps]]),
             "## Per category",
             _md_table(["category"] + _HEADER[1:],
                       [_row(c, s) for c, s in summary["per_category"].items()])]
    if summary["notes"]:
        parts += ["## Notes", "\n".join(f"- **{k}**: {v}" for k, v in summary["notes"].items())]
    parts += ["## Errors and fallbacks",
              f"{summary['num_errors']} episode(s) failed; {summary['num_fallbacks']} fallback(s)."]
    if summary["errors"]:
        parts.append(_md_table(["scene", "episode", "error"],
                               [[str(e["scene_id"]), str(e["episode_id"]), str(e["error"])]
                                for e in summary["errors"]]))
    if summary["fallback_counts"]:
        parts.append(_md_table(["fallback", "count"],
                               [[k, str(v)] for k, v in summary["fallback_counts"].items()]))
    parts.append(_md_table(["stop reason", "count"],
                           [[k, str(v)] for k, v in summary["stop_reasons"].items()]))
    requests = (summary.get("run") or {}).get("reasoning")
    if requests:
        parts += _requests(requests)
    if records:
        parts += _failures(out_dir, records, videos or {})
    if plots:
        parts.append("## Plots")
        for caption, file in plots.items():
            image = out_dir / file  # an absolute file stays itself
            if image.exists():
                rel = Path(os.path.relpath(image.resolve(), out_dir.resolve())).as_posix()
                parts.append(f"![{caption}]({rel})")
            else:
                parts.append(f"_{caption}: not written ({file})_")
    if videos:
        parts += ["## Videos", "\n".join(f"- [{key}]({Path(file).as_posix()})"
                                         for key, file in videos.items())]
    parts += ["## Config", "```yaml\n" + yaml.safe_dump(summary["config"], sort_keys=False)
              + "```"]
    path = out_dir / "report.md"
    with writing(path, "the report"):
        path.write_text("\n\n".join(parts) + "\n")
    return path


def _requests(stats: dict) -> list[str]:
    """The report's lines on a model backend's requests (``ChatReasoner.stats``)."""
    latency = stats["latency_s"]
    answered = stats["requests"]
    share = f" ({100.0 * stats['valid_replies'] / answered:.0f}%)" if answered else ""
    lines = [f"{answered} request(s) answered, {stats['valid_replies']} valid repl(ies){share}, "
             f"{stats['cache_hits']} cache hit(s), {stats['fallbacks']} answered by the fallback; "
             f"{stats['concurrency']} in flight at most; response format "
             f"{stats['response_format']}"
             + (f" ({stats['response_format_note']})" if stats["response_format_note"] else "")
             + "."]
    if latency:
        lines.append(f"Latency per request: median {latency['median']:.2f} s, 95th percentile "
                     f"{latency['p95']:.2f} s, longest {latency['max']:.2f} s.")
    parts = [f"## Reasoning requests ({stats['model']})", " ".join(lines)]
    if stats["failures"]:
        parts.append(_md_table(["failed attempt", "count"],
                               [[k, str(v)] for k, v in stats["failures"].items()]))
    return parts


def _failures(out_dir: Path, records: list[dict], videos: Mapping[str, str]) -> list[str]:
    """The report's table of failed episodes, in key order, with the command that replays each
    (and its video when there is one)."""
    failed = sorted((r for r in records if r.get("error") is None and not r.get("success")),
                    key=lambda r: (str(r.get("point", "")), str(r["scene_id"]),
                                   str(r["episode_id"])))
    rows = []
    for r in failed:
        key = f"{r['scene_id']}/{r['episode_id']}"
        video = f" ([video]({Path(videos[key]).as_posix()}))" if key in videos else ""
        rows.append([key, str(r["object_category"]), str(r["stop_reason"]), str(r["num_steps"]),
                     f"{r['distance_to_goal']:.2f}", f"`mvpnav replay {out_dir} {key}`{video}"])
    return [f"## Failed episodes ({len(failed)})",
            _md_table(["episode", "goal", "stop reason", "steps", "distance to goal (m)",
                       "replay"], rows) if rows else "None."]


# ---------------------------------------------------------------------------------------------
# Plots.

def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    with writing(path, "the plot"):
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png")
    return path


def trajectory_sample(scene, positions, goal_points, title: str, max_width: int = 480) -> dict:
    """A ``plot_trajectories`` sample for an episode in ``scene`` (an ``eval.world.scenes.Scene``).

    Args:
      positions: f32[T, 2] world (x, y) of the agent per step.
      goal_points: f32[K, 2] world (x, y) of the goal's view points or object centres.
      title: the panel's title.
      max_width: pixels of the top-down image (``eval.world.drawing.topdown_image``).
    """
    from eval.world.drawing import topdown_image

    image = topdown_image(scene, legend=False, max_width=max_width)
    return {"topdown": image, "origin": tuple(float(v) for v in scene.grid.origin),
            "cell_size": float(scene.grid.cell_size),
            "scale": image.shape[1] // scene.grid.shape[1],
            "positions": np.asarray(positions, np.float32),
            "goal_points": np.asarray(goal_points, np.float32).reshape(-1, 2), "title": title}


def _map_extent(shape_hw: tuple[int, int], origin, cell_size: float, scale: int = 1):
    """(left, right, bottom, top) metres of an image of ``shape_hw`` pixels, ``scale`` per cell."""
    h, w = shape_hw
    x0, y0 = float(origin[0]), float(origin[1])
    return (x0, x0 + w / scale * cell_size, y0, y0 + h / scale * cell_size)


def plot_trajectories(path: str | Path, samples: Sequence[dict], columns: int = 4) -> Path:
    """A grid of top-down panels, one per episode: the path (``PATH_COLOUR``, black outline),
    its start (blue dot), its end (yellow cross) and the goal points (red dots).

    Args:
      path: the PNG to write.
      samples: dicts with ``topdown`` u8[h, w, 3] (as ``eval.world.drawing.topdown_image`` with
        ``legend=False`` draws it: +y up), ``origin`` (x0, y0) and ``cell_size`` of the scene's
        grid, optional ``scale`` (image pixels per cell, default 1), ``positions`` f32[T, 2] and
        ``goal_points`` f32[K, 2] world (x, y), ``title`` (str). ``trajectory_sample`` makes one.
      columns: panels per row at most.

    Returns:
      ``path``. Raises ValueError if ``samples`` is empty.
    """
    if not samples:
        raise ValueError("plot_trajectories needs at least one sample")
    cols = min(columns, len(samples))
    rows = math.ceil(len(samples) / cols)
    h, w = np.asarray(samples[0]["topdown"]).shape[:2]
    fig = _figure(4.0 * cols, (4.0 * h / w + 0.4) * rows)
    for k, s in enumerate(samples):
        ax = fig.add_subplot(rows, cols, k + 1)
        image = np.asarray(s["topdown"])
        extent = _map_extent(image.shape[:2], s["origin"], s["cell_size"], s.get("scale", 1))
        ax.imshow(image, origin="upper", extent=extent, interpolation="nearest")
        p = np.asarray(s["positions"], np.float32).reshape(-1, 2)
        g = np.asarray(s["goal_points"], np.float32).reshape(-1, 2)
        if len(g):
            ax.scatter(g[:, 0], g[:, 1], s=18, c=_GOAL_COLOUR, marker="o", edgecolors="white",
                       linewidths=0.5, zorder=2)
        if len(p):
            ax.plot(p[:, 0], p[:, 1], color=PATH_COLOUR, linewidth=2.5, zorder=3,
                    path_effects=[Stroke(linewidth=4.0, foreground="black"), Normal()])
            ax.scatter(p[:1, 0], p[:1, 1], s=40, c=_START_COLOUR, marker="o",
                       edgecolors="black", zorder=4)
            ax.scatter(p[-1:, 0], p[-1:, 1], s=50, c=_END_COLOUR, marker="X",
                       edgecolors="black", zorder=4)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_title(str(s.get("title", "")), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return _save(fig, path)


def plot_value_layers(path: str | Path, snapshot: dict) -> Path:
    """The multi-layer value map (the paper's MVM figure): semantic, directional, traversability
    and total, each with the agent's pose arrow and g_mid.

    Args:
      path: the PNG to write.
      snapshot: ``semantic``, ``directional``, ``traversability``, ``total``: f32[H, W] in [0, 1],
        grid order (row ``i = (y - y0) / cell``); ``pose`` (x, y, yaw) metres and radians;
        ``goal`` (x, y) of g_mid; ``origin`` (x0, y0); ``cell_size``; ``title``. The total layer,
        a product of three, is shown scaled to its own maximum (named in its panel title).

    Returns:
      ``path``.
    """
    layers = [np.asarray(snapshot[name], np.float32) for name in _LAYERS]
    shape = layers[0].shape
    if any(layer.shape != shape or layer.ndim != 2 for layer in layers):
        raise ValueError(f"value layers must share one [H, W] shape, got "
                         f"{[layer.shape for layer in layers]}")
    extent = _map_extent(shape, snapshot["origin"], snapshot["cell_size"])
    x, y, yaw = (float(v) for v in snapshot["pose"])
    gx, gy = (float(v) for v in snapshot["goal"])
    arrow = 0.08 * max(extent[1] - extent[0], extent[3] - extent[2])
    fig = _figure(16.0, 4.6)
    for k, (name, layer) in enumerate(zip(_LAYERS, layers)):
        ax = fig.add_subplot(1, 4, k + 1)
        top = float(layer.max()) if name == "total" else 1.0
        image = ax.imshow(layer, origin="lower", extent=extent, vmin=0.0,
                          vmax=top if top > 0 else 1.0, cmap="viridis", interpolation="nearest")
        ax.annotate("", xy=(x + arrow * math.cos(yaw), y + arrow * math.sin(yaw)), xytext=(x, y),
                    arrowprops={"arrowstyle": "-|>", "color": "white", "lw": 2})
        ax.scatter([x], [y], s=30, c="white", zorder=3)
        ax.scatter([gx], [gy], s=120, c=_GOAL_COLOUR, marker="*", edgecolors="white", zorder=3)
        ax.set_title(f"total (max {top:.3g})" if name == "total" else name, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02)
    fig.suptitle(str(snapshot.get("title", "")))
    fig.tight_layout()
    return _save(fig, path)


def plot_per_category(path: str | Path, summary: dict) -> Path:
    """Grouped bars of SR and SPL (percent) per category of a ``summarize`` result.

    Returns:
      ``path``.
    """
    cats = list(summary["per_category"])
    values = {m: [100.0 * (summary["per_category"][c][m] or 0.0) for c in cats]
              for m in ("success", "spl")}
    fig = _figure(max(5.0, 0.7 * len(cats) + 2.0), 4.0)
    ax = fig.add_subplot(1, 1, 1)
    at = np.arange(len(cats))
    ax.bar(at - 0.2, values["success"], 0.4, label="SR")
    ax.bar(at + 0.2, values["spl"], 0.4, label="SPL")
    ax.set_xticks(at, cats, rotation=45, ha="right")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.set_title(f"per category ({summary['num_episodes']} episodes)")
    fig.tight_layout()
    return _save(fig, path)
