"""Paired bootstrap statistics (eval.run.stats) against numpy references on synthetic data."""
import numpy as np
import pytest

from eval.run.report import ablation_table, summarize
from eval.run.stats import bootstrap_mean, compare_runs, episode_values, paired_difference


def _keyed(values, prefix="s"):
    return {(f"{prefix}{k % 7}", str(k)): float(v) for k, v in enumerate(values)}


def test_bootstrap_mean_matches_the_normal_interval_of_numpy():
    x = np.random.default_rng(1).normal(0.3, 1.0, 800)
    b = bootstrap_mean(_keyed(x))
    assert b["mean"] == pytest.approx(np.mean(x), abs=1e-12) and b["n"] == 800
    half = 1.96 * np.std(x, ddof=1) / np.sqrt(len(x))
    lo, hi = b["ci95"]
    assert lo == pytest.approx(np.mean(x) - half, abs=0.15 * half)
    assert hi == pytest.approx(np.mean(x) + half, abs=0.15 * half)
    assert bootstrap_mean(_keyed(x)) == b  # seeded
    assert bootstrap_mean([]) == {"mean": None, "ci95": None, "n": 0}
    assert bootstrap_mean([0.5])["ci95"] == [0.5, 0.5]


def _pair(n, effect, rng):
    """Correlated runs on n episodes: a shared per-episode difficulty, a small own noise."""
    difficulty = rng.normal(0.0, 1.0, n)
    a = difficulty + effect + rng.normal(0.0, 0.2, n)
    b = difficulty + rng.normal(0.0, 0.2, n)
    return _keyed(a), _keyed(b)


def test_the_paired_interval_covers_the_true_difference():
    rng = np.random.default_rng(2)
    hits = 0
    trials = 200
    for _ in range(trials):
        a, b = _pair(60, 0.25, rng)
        lo, hi = paired_difference(a, b, resamples=400)["ci95"]
        hits += lo <= 0.25 <= hi
    assert 0.88 <= hits / trials <= 0.99


def test_the_paired_interval_shrinks_with_n_and_beats_the_unpaired_one():
    rng = np.random.default_rng(3)
    widths = {}
    for n in (100, 1600):
        a, b = _pair(n, 0.1, rng)
        d = paired_difference(a, b)
        keys = sorted(a)
        diff = np.array([a[k] - b[k] for k in keys])
        assert d["diff"] == pytest.approx(diff.mean(), abs=1e-12) and d["n"] == n
        lo, hi = d["ci95"]
        assert lo <= 0.1 <= hi
        widths[n] = hi - lo
        # numpy reference: the unpaired interval of the same difference, resampling each run
        # on its own
        g = np.random.default_rng(0)
        va, vb = np.array([a[k] for k in keys]), np.array([b[k] for k in keys])
        unpaired = (va[g.integers(0, n, (2000, n))].mean(1)
                    - vb[g.integers(0, n, (2000, n))].mean(1))
        ulo, uhi = np.percentile(unpaired, [2.5, 97.5])
        assert hi - lo < 0.5 * (uhi - ulo)
    assert widths[1600] == pytest.approx(widths[100] / 4, rel=0.25)  # 1 / sqrt(n)


def test_errors_and_missing_episodes_are_left_out_of_a_difference_and_counted():
    def rec(scene, ep, spl, error=None):
        return {"scene_id": scene, "episode_id": ep, "spl": None if error else spl,
                "success": None if error else float(spl > 0), "error": error}

    first = [rec("a", "0", 0.5), rec("a", "1", 0.2), rec("b", "0", 0.1), rec("c", "-", 0, "bad")]
    second = [rec("a", "0", 0.7), rec("a", "1", 0.1, "boom"), rec("b", "0", 0.4)]
    assert episode_values(first, "spl") == {("a", "0"): 0.5, ("a", "1"): 0.2, ("b", "0"): 0.1}
    out = compare_runs({"first": first, "second": second}, ("success", "spl"))
    assert out["first"]["vs_first"] == {} and out["first"]["episodes"] == 3
    d = out["second"]["vs_first"]["spl"]
    assert d["n"] == 2 and d["left_out"] == 1
    assert d["diff"] == pytest.approx(((0.7 - 0.5) + (0.4 - 0.1)) / 2)
    assert out["second"]["spl"] == pytest.approx(0.55)
    lo, hi = out["second"]["ci95"]["spl"]
    assert 0.4 <= lo <= hi <= 0.7


def test_the_ablation_table_gets_intervals_and_paired_differences_to_its_first_row():
    def run(spl):
        return [{"scene_id": "h", "episode_id": str(k), "object_category": "bed",
                 "success": float(v > 0), "spl": v, "soft_spl": v, "distance_to_goal": 1.0,
                 "num_steps": 5, "error": None, "fallbacks": []} for k, v in enumerate(spl)]

    records = {"full": run([0.5, 0.0, 0.25, 0.75]), "no_llm_rating": run([0.25, 0.0, 0.0, 0.5])}
    results = {n: summarize(r, {}, {}) for n, r in records.items()}
    lines = ablation_table(results, records).splitlines()
    assert lines[0] == ("| Module | SR (%) | SPL (%) | Soft-SPL (%) | Episodes | "
                        "ΔSR vs w/o LLM rating | ΔSPL vs w/o LLM rating |")
    no_llm, full = lines[2], lines[3]
    assert no_llm.startswith("| w/o LLM rating | 50.0 [0.0, 100.0] | 18.8 [")
    assert no_llm.endswith("| 4 | - | - |")
    assert full.startswith("| full MVP-Nav | **75.0** [") and "| +25.0 [0.0, 75.0] |" in full
    assert full.endswith("| +18.8 [6.2, 25.0] |")
    assert ablation_table(results).splitlines()[0].endswith("| Episodes |")  # no records: as before
