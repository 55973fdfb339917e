"""``mvpnav decisions summary DIR ...``: how runs explored, from their decision records: the
decisions by source, the episodes that saw their goal and the steps before it, the explore
stages that turn back. What ``docs/tuning.md`` reads to say where a tuning objective goes wrong."""
from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np

from eval.agent.decision_records import goal_sources, load_decisions
from eval.tune.decision_data import run_decisions

__all__ = ["exploration_stats", "summary"]


# an explore stage "turns back" when its g_mid lies behind the way the last stage moved the agent
# (at least this far: a stage that barely moved has no direction)
_MOVED = 0.3


def exploration_stats(run_dir: Path) -> dict:
    """How ``run_dir``'s finished episodes explored, from their decisions and records:
    ``episodes``, ``success`` and ``spl`` (means); ``decisions`` by source (``argmax``,
    ``given``, ``none``) and by mode; ``seen``: episodes with a find stage (the goal was
    detected); ``steps_before_seen``: the actions before the first find stage (mean, median over
    those episodes); ``turn_backs``: the share of explore stages after an explore stage that moved
    the agent at least 0.3 m whose g_mid is behind that move (a negative dot product), and
    ``stage_pairs``, how many such stages.

    Raises:
      FileNotFoundError: no finished episode of the run has its decisions.
    """
    found, _ = run_decisions(Path(run_dir))
    if not found:
        raise FileNotFoundError(f"{run_dir}: no finished episode has decisions (was the run made "
                                "with run.record_decisions=true?)")
    sources, modes, before = Counter(), Counter(), []
    back = pairs = 0
    for record, path in found:
        a = load_decisions(path).arrays
        modes.update(str(m) for m in a["mode"])
        sources.update(goal_sources(a))
        finds = np.flatnonzero(a["mode"] == "find")
        if len(finds):
            before.append(int(a["step"][finds[0]]))
        for k in range(1, len(a["mode"])):
            if a["mode"][k] == a["mode"][k - 1] == "explore":
                moved = a["pose"][k, :2] - a["pose"][k - 1, :2]
                if np.hypot(*moved) >= _MOVED:
                    pairs += 1
                    back += float(moved @ (a["g_mid"][k] - a["pose"][k, :2])) < 0
    records = [r for r, _ in found]
    return {"episodes": len(found),
            "success": float(np.mean([r["success"] for r in records])),
            "spl": float(np.mean([r["spl"] for r in records])),
            "decisions": dict(sources), "modes": dict(modes), "seen": len(before),
            "steps_before_seen": {"mean": float(np.mean(before)) if before else None,
                                  "median": float(np.median(before)) if before else None},
            "turn_backs": back / pairs if pairs else None, "stage_pairs": pairs}


def summary(run_dirs, stream=None) -> list[dict]:
    """Print ``exploration_stats`` of each run as a table row (to ``stream``, default stdout);
    returns them."""
    stream = sys.stdout if stream is None else stream
    stats = [exploration_stats(d) for d in run_dirs]
    print("| run | episodes | SR (%) | SPL (%) | decisions: argmax / given / none | goal seen | "
          "steps before seen (mean, median) | explore stages turning back |", file=stream)
    print("|---|---|---|---|---|---|---|---|", file=stream)
    for d, s in zip(run_dirs, stats):
        n = s["decisions"]
        seen = s["steps_before_seen"]
        steps = "-" if seen["mean"] is None else f"{seen['mean']:.1f}, {seen['median']:.0f}"
        back = "-" if s["turn_backs"] is None else \
            f"{100 * s['turn_backs']:.1f}% of {s['stage_pairs']}"
        print(f"| {d} | {s['episodes']} | {100 * s['success']:.1f} | {100 * s['spl']:.1f} | "
              f"{n.get('argmax', 0)} / {n.get('given', 0)} / {n.get('none', 0)} | "
              f"{s['seen']} | {steps} | {back} |", file=stream)
    return stats
