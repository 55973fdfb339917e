"""mvpnav bench perception: the command runs, times the stage, and scores the GSSL."""
import json
import math

from eval.run.cli import main


def test_bench_perception_writes_times_and_scores(tmp_path, capsys):
    out = tmp_path / "perception.json"
    assert main(["bench", "perception", "--scenes", "procedural:2", "--batch-sizes", "2",
                 "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (row,) = result["rows"]
    assert row["batch"] == 2 and row["per_episode_ms"] > 0 and row["backend_per_episode_ms"] > 0
    assert 0 < row["without_free_space_per_episode_ms"]
    oracle, default = result["precision_recall"]["oracle"], result["precision_recall"]["default"]
    assert oracle and set(default) <= set(oracle) | set(default)
    # oracle perception invents nothing, and finds at least as much as the noisy default overall
    assert all(v["precision"] == 1.0 for v in oracle.values() if v["entities"])
    found = lambda d: sum(v["recall"] * v["objects"] for v in d.values() if not math.isnan(v["recall"]))  # noqa: E731
    assert found(oracle) >= found(default)
    assert "simulated" in result["backend"] and "| 2 |" in capsys.readouterr().out
