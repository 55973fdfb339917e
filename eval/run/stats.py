"""Paired statistics over episodes: bootstrap intervals of a run's means and of the difference
between two runs on the same episodes.

A run's records are keyed by episode, ``(scene_id, episode_id)``. An interval resamples episode
keys with replacement (``resamples`` times, from a seeded generator) and takes the percentile
interval of the resampled means. A difference between two runs is paired: both runs' values are
taken at the same resampled keys, so what the episodes have in common (a hard house, a far goal)
cancels; episodes with an error (or missing) in either run are left out of it and counted.
``mvpnav sweep`` and ``mvpnav ablate`` use these.
"""
from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = ["RESAMPLES", "LEVEL", "episode_values", "bootstrap_mean", "paired_difference",
           "compare_runs"]

RESAMPLES = 2000
LEVEL = 0.95
METRICS = ("success", "spl", "soft_spl", "distance_to_goal")


def _key(record: dict) -> tuple[str, str]:
    return str(record["scene_id"]), str(record["episode_id"])


def episode_values(records: Iterable[dict], metric: str) -> dict[tuple[str, str], float]:
    """``metric`` of every record without error, by episode key (scene-level error records and
    episodes with an error are left out)."""
    return {_key(r): float(r[metric]) for r in records
            if r.get("error") is None and r.get(metric) is not None}


def _interval(samples: np.ndarray, level: float) -> list[float]:
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(samples, [tail, 100.0 - tail])
    return [float(lo), float(hi)]


def _indices(n: int, resamples: int, seed: int) -> np.ndarray:
    """i64[R, n]: the resampled positions (the same for every call with equal n and seed)."""
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def bootstrap_mean(values: Mapping | Sequence[float], *, resamples: int = RESAMPLES,
                   seed: int = 0, level: float = LEVEL) -> dict:
    """The mean of ``values`` (a mapping episode key -> value, or a sequence) and its
    bootstrap percentile interval.

    Returns:
      ``{"mean", "ci95": [lo, hi], "n"}``; mean and interval None for no values. The interval of
      one value is that value.
    """
    if isinstance(values, Mapping):
        values = [values[k] for k in sorted(values)]
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return {"mean": None, "ci95": None, "n": 0}
    means = x[_indices(x.size, resamples, seed)].mean(axis=1)
    return {"mean": math.fsum(x) / x.size, "ci95": _interval(means, level), "n": int(x.size)}


def paired_difference(a: Mapping, b: Mapping, *, resamples: int = RESAMPLES, seed: int = 0,
                      level: float = LEVEL) -> dict:
    """The mean of ``a - b`` over the episode keys both hold, with its paired bootstrap interval
    (the same resampled keys for both).

    Args:
      a, b: episode key -> value (``episode_values``); a key in one only (an error, or not run)
        is left out.

    Returns:
      ``{"diff", "ci95": [lo, hi], "n" (paired episodes), "left_out" (keys in one only)}``;
      diff and interval None when no key is shared.
    """
    common = sorted(set(a) & set(b))
    left_out = len(set(a) ^ set(b))
    d = np.asarray([a[k] - b[k] for k in common], np.float64)
    if d.size == 0:
        return {"diff": None, "ci95": None, "n": 0, "left_out": left_out}
    diffs = d[_indices(d.size, resamples, seed)].mean(axis=1)
    return {"diff": math.fsum(d) / d.size, "ci95": _interval(diffs, level), "n": int(d.size),
            "left_out": left_out}


def compare_runs(runs: Mapping[str, Sequence[dict]], metrics: Sequence[str] = METRICS, *,
                 reference: str | None = None, resamples: int = RESAMPLES, seed: int = 0,
                 level: float = LEVEL) -> dict[str, dict]:
    """Each run's means with intervals and its paired difference to the reference run.

    Args:
      runs: name -> the run's records (``eval.run.report``'s fields), on the same episodes.
      reference: the run the others are compared with (default: the first).

    Returns:
      name -> ``{"episodes", metric: mean, "ci95": {metric: [lo, hi]}, "vs_first": {metric:
      {"diff", "ci95", "n", "left_out"}}}`` (``vs_first`` empty for the reference itself).
    """
    names = list(runs)
    reference = names[0] if reference is None and names else reference
    values = {n: {m: episode_values(runs[n], m) for m in metrics} for n in names}
    out = {}
    for n in names:
        row: dict = {"episodes": len(values[n][metrics[0]]) if metrics else 0, "ci95": {},
                     "vs_first": {}}
        for m in metrics:
            b = bootstrap_mean(values[n][m], resamples=resamples, seed=seed, level=level)
            row[m] = b["mean"]
            row["ci95"][m] = b["ci95"]
            if n != reference:
                row["vs_first"][m] = paired_difference(values[n][m], values[reference][m],
                                                       resamples=resamples, seed=seed,
                                                       level=level)
        out[n] = row
    return out
