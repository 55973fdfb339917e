"""``mvpnav decisions show DIR KEY``: one episode's recorded stage decisions, listed, and one of
them planned again from its record and drawn with its value layers. ``mvpnav decisions summary
DIR ...``: how runs explore, from their decisions."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from eval.agent.decision_records import decisions_path, load_decisions

__all__ = ["show", "summary", "exploration_stats"]


def show(run_dir: Path, key: str, stage: int | None = None, out: Path | None = None,
         stream=None) -> Path:
    """List ``key``'s decisions in ``run_dir`` and draw decision ``stage`` (default the first):
    its semantic, directional, traversability and fused layers planned again with the recorded
    parameters (``plan_stage``), the pose and g_mid. Writes ``out`` (default
    ``DIR/decisions/KEY-stageK.png``); returns it.

    Raises:
      FileNotFoundError: the run has no decisions for ``key``.
      ValueError: no decision of that stage.
    """
    from eval.run.report import plot_value_layers
    from mvpnav_jax import plan_stage

    stream = sys.stdout if stream is None else stream
    path = decisions_path(Path(run_dir) / "decisions", key)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no decisions of episode {key!r} (was the run made with "
                                "run.record_decisions=true?)")
    dec = load_decisions(path)
    a = dec.arrays
    print(f"{key}: goal {dec.object_category}, {len(dec)} decisions, map "
          f"{dec.obstacle.shape[1]}x{dec.obstacle.shape[2]} cells of {dec.cell_size} m",
          file=stream)
    print("stage  step  mode     entities  g_mid (map frame)  from", file=stream)
    for k in range(len(dec)):
        source = "given" if a["use_goal"][k] else ("argmax" if a["has_goal"][k] else "none")
        print(f"{a['stage'][k]:5d} {a['step'][k]:5d}  {a['mode'][k]:<8} "
              f"{int(a['entity_valid'][k].sum()):8d}  ({a['g_mid'][k][0]:6.2f}, "
              f"{a['g_mid'][k][1]:6.2f})   {source}", file=stream)
    rows = np.flatnonzero(a["stage"] == (a["stage"][0] if stage is None else stage))
    if not len(rows):
        raise ValueError(f"{key} has no decision at stage {stage} (stages "
                         f"{a['stage'].min()}..{a['stage'].max()})")
    k = int(rows[0])
    s = dec.stage(k)
    plan = plan_stage(s.obstacle, s.unknown, s.entities, s.pose, s.heading, s.params, s.grid,
                      s.explore, s.goal, s.use_goal, return_layers=True)
    same = bool(np.allclose(np.asarray(plan.goal), a["g_mid"][k], atol=1e-4))
    snapshot = {**{n: np.asarray(v) for n, v in plan.layers._asdict().items()},
                "pose": a["pose"][k], "goal": np.asarray(plan.goal),
                "origin": np.zeros(2, np.float32), "cell_size": dec.cell_size,
                "title": f"{key} stage {a['stage'][k]}: {a['mode'][k]}, {dec.object_category}"}
    out = Path(out) if out is not None else path.with_name(
        f"{path.stem}-stage{a['stage'][k]}.png")
    plot_value_layers(out, snapshot)
    print(f"stage {a['stage'][k]} planned again: g_mid {'equals' if same else 'DIFFERS FROM'} "
          f"the recorded one; figure: {out}", file=stream)
    return out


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
    from collections import Counter

    from eval.tune.decision_data import run_decisions

    found, _ = run_decisions(Path(run_dir))
    if not found:
        raise FileNotFoundError(f"{run_dir}: no finished episode has decisions (was the run made "
                                "with run.record_decisions=true?)")
    sources, modes, before = Counter(), Counter(), []
    back = pairs = 0
    for record, path in found:
        a = load_decisions(path).arrays
        modes.update(str(m) for m in a["mode"])
        sources.update("given" if g else ("argmax" if h else "none")
                       for g, h in zip(a["use_goal"], a["has_goal"]))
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
