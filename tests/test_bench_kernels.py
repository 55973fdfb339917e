"""mvpnav bench kernels: the command keeps working and its parity figures hold."""
import json

import pytest

from eval.bench import kernels as bench_kernels
from eval.run.cli import main

from .conftest import PROCTHOR, procthor_available


def test_bench_kernels_writes_figures(tmp_path):
    out = tmp_path / "kernels.json"
    lines = []
    result = bench_kernels.run(PROCTHOR if procthor_available() else None, out, maps_count=1, repeats=1,
                               batch_sizes=(2,), replan_interval=10, reference_samples=1,
                               known_count=2, procedural_count=1, log=lines.append)
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    kinds = result["kernels"]["by_kind"]
    expected = {"mid_episode", "known_procedural", "open_room"} | (
        {"known_procthor"} if procthor_available() else set())
    assert set(kinds) == expected
    for kind, k in kinds.items():
        assert k["max_abs_error_m"]["eikonal_vs_skfmm1"] < 1e-3, kind
        assert k["max_abs_error_m"]["edt_vs_scipy"] < 1e-5, kind
        assert all(v > 0 for v in k["speedup"].values()), kind
    row = result["planning_step"]["by_batch"]["2"]
    assert row["per_episode_ms"]["amortised_step"] < row["per_episode_ms"]["plan_stage"]
    assert any("planning step per episode" in line for line in lines)


def test_cli_rejects_an_unknown_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "nothing"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
