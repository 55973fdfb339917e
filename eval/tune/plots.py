"""``DIR/tune.png``: the tuning's losses and each parameter over the steps."""
from __future__ import annotations

from pathlib import Path

__all__ = ["plot_tuning"]


def plot_tuning(path: str | Path, summary: dict) -> Path:
    """Two panels: the training loss before each step and the validation loss (soft, and the
    hard argmax's cost) after it; each tuned parameter over the steps, as a ratio to its
    starting value (log scale). The kept step is marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12.0, 4.2))
    steps = range(1, len(summary["loss"]) + 1)
    ax.plot(steps, summary["loss"], label="training loss (the soft goal's cost)")
    ax.plot(range(len(summary["validation_loss"])), summary["validation_loss"],
            label="validation loss")
    ax.plot(range(len(summary["validation_hard_cost"])), summary["validation_hard_cost"], "--",
            label="validation: the argmax's cost")
    best = summary["best_step"]
    ax.axvline(best, color="grey", lw=0.8)
    ax.set_xlabel("step")
    ax.set_ylabel(f"mean cost ({summary['objective']['name']})")
    ax.set_title(f"losses (kept: step {best})")
    ax.legend(fontsize=8)
    start = summary["params"][0]
    for name in start:
        bx.plot([p[name] / start[name] for p in summary["params"]], label=name)
    bx.axvline(best, color="grey", lw=0.8)
    bx.set_yscale("log")
    bx.set_xlabel("step")
    bx.set_ylabel("value / starting value")
    bx.set_title("parameters")
    bx.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
