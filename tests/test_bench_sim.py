"""mvpnav bench sim: the command runs, writes its figures, and times what it claims to."""
import json

from eval.run.cli import main


def test_bench_sim_writes_a_row_per_batch_size(tmp_path, capsys):
    out = tmp_path / "sim.json"
    assert main(["bench", "sim", "--scenes", "procedural:1", "--batch-sizes", "1,3",
                 "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["scenes"] == ["procedural_0"] and result["camera"]["width"] == 160
    assert [r["batch"] for r in result["rows"]] == [1, 3]
    for r in result["rows"]:
        assert abs(r["frames_per_s"] * r["render_s"] - r["batch"]) < 1e-6
        assert r["steps_per_s"] > 0 and r["render_compile_s"] > 0
    table = capsys.readouterr().out
    assert "| 3 |" in table and "frames/s" in table
