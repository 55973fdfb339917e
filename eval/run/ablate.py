"""``mvpnav ablate``: the paper's ablations (``configs/ablations.yaml``) on the same episodes, each
a run in its own subfolder of ``run.out``, and the table in the form of the paper's, with 95%
bootstrap intervals and the paired difference of each row to the first (``eval.run.stats``)."""
from __future__ import annotations

import json
from pathlib import Path

from eval.run.config import EvalConfig, apply_overrides, load_ablations
from eval.run.output_folder import hold, writing
from eval.run.report import ablation_table

__all__ = ["run_ablations"]


def run_ablations(cfg: EvalConfig, path: str | Path | None = None, only=None, *,
                  resume: bool = False) -> str:
    """Run each ablation (all, or the names in ``only``) and write ``ablation.md``; returns it.

    Raises:
      ValueError: a name in ``only`` that is not an ablation (named, with the known ones).
      eval.run.output_folder.FolderInUse: another run writes into ``run.out``.
    """
    from eval.run.evaluate import run_eval

    ablations = load_ablations(path)
    names = list(ablations) if only is None else list(only)
    unknown = [n for n in names if n not in ablations]
    if unknown:
        raise ValueError(f"unknown ablation {unknown[0]!r}; known: {', '.join(ablations)}")
    out = Path(cfg.run.out)
    results, records = {}, {}
    with hold(out):  # each ablation's run holds its own subfolder too
        for name in names:
            run_cfg = apply_overrides(cfg, ablations[name] + [f"run.out={out / name}"])
            results[name] = run_eval(run_cfg, resume=resume)
            lines = (Path(run_cfg.run.out) / "episodes.jsonl").read_text().splitlines()
            records[name] = [json.loads(line) for line in lines if line.strip()]
        table = ablation_table(results, records)
        with writing(out / "ablation.md", "the ablation table"):
            (out / "ablation.md").write_text(table + "\n")
    return table
