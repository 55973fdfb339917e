"""``mvpnav decisions show DIR KEY``: one episode's recorded stage decisions, listed, and one of
them planned again from its record and drawn with its value layers (``mvpnav decisions summary``
is ``eval.tune.exploration``'s)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from eval.agent.decision_records import decisions_path, goal_sources, load_decisions

__all__ = ["show"]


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
    for k, source in enumerate(goal_sources(a)):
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
