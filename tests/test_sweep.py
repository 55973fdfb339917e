"""``mvpnav sweep``: the SPEC and its errors, groups, the per-point feed, and a sweep killed and
resumed whose base point equals a plain ``mvpnav eval`` bit for bit."""
import json
import sys
from pathlib import Path

import pytest
import yaml

from eval.run import cli
from eval.run.config import CONFIG_DIR, ConfigError, EvalConfig, load_config
from eval.run.sweep import PointFeed, write_outputs
from eval.run.sweep_spec import _names, group_points, load_spec, parse_spec

from .conftest import TINY, killed_and_resumed
from .test_eval_run import _by_key, _records

REPO = Path(__file__).resolve().parents[1]
# TINY: two houses, an episode each, 40 steps: six jobs over the three points below
SPEC = {"points": [{},  # the base config
                   {"planner.explore_weight": 0, "planner.sigma_theta_deg": 5},
                   {"planner": {"window_radius": 2.0}}]}
NAMES = ["base", "explore_weight=0,sigma_theta_deg=5", "window_radius=2.0"]


def _spec(tmp_path, data, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


# ------------------------------------------------------------------------------- the SPEC

def test_a_grid_is_the_cartesian_product_in_file_order_with_readable_names(tmp_path):
    base = EvalConfig()
    spec = load_spec(CONFIG_DIR / "sweeps" / "sigma_theta.yaml", base)
    assert [p.name for p in spec.points] == [f"sigma_theta_deg={v}" for v in (15, 30, 60)]
    assert [p.config.planner.sigma_theta_deg for p in spec.points] == [15.0, 30.0, 60.0]
    spec = parse_spec({"grid": {"planner.sigma_theta_deg": [15, 30],
                                "agent.llm_rating": [True, False]}}, base)
    assert spec.keys == ("planner.sigma_theta_deg", "agent.llm_rating")
    assert [p.overrides for p in spec.points] == [
        ("planner.sigma_theta_deg=15", "agent.llm_rating=true"),
        ("planner.sigma_theta_deg=15", "agent.llm_rating=false"),
        ("planner.sigma_theta_deg=30", "agent.llm_rating=true"),
        ("planner.sigma_theta_deg=30", "agent.llm_rating=false")]
    assert spec.points[1].name == "sigma_theta_deg=15,llm_rating=false"
    points = parse_spec(SPEC, base).points
    assert [p.name for p in points] == NAMES
    assert points[2].config.planner.window_radius == 2.0 and points[0].config == base
    # the section stays where the last part is ambiguous; names are filesystem-safe and unique
    keys = ["a.x", "b.x", "c.y"]
    assert _names([{"a.x": 1, "b.x": 2}, {"c.y": "p/q"}, {"c.y": "p:q"}], keys) == \
        ["a.x=1,b.x=2", "y=p_q", "y=p_q~2"]
    scale = parse_spec({"points": [{"perception.simulated.scale_range": [1, 1]}]}, base)
    assert scale.points[0].name == "scale_range=1_1"
    assert scale.points[0].config.perception.simulated.scale_range == (1.0, 1.0)


@pytest.mark.parametrize("data, named", [
    ({"grid": {"planner.sigma_theta_deg": [15]}, "extra": 1}, "unknown key 'extra'"),
    ({}, "exactly one of 'grid', 'points' and 'search'"),
    ({"grid": {"planner.sigma_theta_deg": [15]}, "points": [{}]}, "got grid and points"),
    ({"grid": {}}, "grid is empty"),
    ({"grid": {"planner.sigma_theta_deg": []}}, "grid key 'planner.sigma_theta_deg': the list"),
    ({"grid": {"planner.sigma_theta_deg": 15}}, "grid key 'planner.sigma_theta_deg': expected a "
                                                "list"),
    ({"points": []}, "points is empty"),
    ({"points": [{}, "planner.sigma_theta_deg=15"]}, "points[1]: expected a mapping"),
    ({"points": [{}, {"planner.sigma_theta_deg": 30.0}]}, "points 1 and 2 give the same config"),
    ({"grid": {"planner.sigma_theta_deg": [15, 15.0]}}, "points 1 and 2 give the same config"),
    ({"grid": {"planner.sigma_thetta_deg": [15]}}, "planner.sigma_thetta_deg"),
    ({"grid": {"planner.sigma_theta_deg": ["wide"]}}, "planner.sigma_theta_deg"),
    ({"points": [{"planner.explore_weight": -1}]}, "planner.explore_weight"),
    ({"points": [{"run.seed": 3}]}, "run.* keys"),
])
def test_a_bad_spec_is_an_error_naming_the_file_and_the_key(data, named, tmp_path):
    path = _spec(tmp_path, data)
    with pytest.raises(ConfigError) as err:
        load_spec(path, EvalConfig())
    assert named in str(err.value) and str(path) in str(err.value)


def test_a_bad_spec_exits_2_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "out"
    bad = _spec(tmp_path, {"grid": {"planner.no_such_key": [1, 2]}})
    assert cli.main(["sweep", str(bad), "--out", str(out), *TINY]) == 2
    err = capsys.readouterr().err
    assert "planner.no_such_key" in err and str(bad) in err and not out.exists()
    assert cli.main(["sweep", str(tmp_path / "missing.yaml"), "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err
    assert cli.main(["sweep", str(_spec(tmp_path, "grid: [1,", "syntax.yaml"))]) == 2
    assert "YAML syntax error" in capsys.readouterr().err


def test_points_share_an_agent_unless_they_change_what_it_compiles_or_is():
    base = EvalConfig()
    spec = parse_spec({"points": [{}, {"planner.sigma_theta_deg": 5},
                                  {"planner.window_radius": 2.0},
                                  {"planner.window_radius": 2.0, "planner.k_unknown": 1.0},
                                  {"protocol.max_steps": 40}, {"agent.llm_rating": False}]}, base)
    groups = group_points(spec.points, base)
    assert [[p.name for p in g.points] for g in groups] == [
        ["base", "sigma_theta_deg=5"], ["window_radius=2.0", "window_radius=2.0,k_unknown=1.0"],
        ["max_steps=40"], ["llm_rating=false"]]
    assert [g.differs for g in groups] == [{}, {"planner.window_radius": 2.0},
                                           {"protocol.max_steps": 40}, {"agent.llm_rating": False}]


class _Feed:
    """An EpisodeFeed stand-in: jobs and error records in a fixed order."""

    def __init__(self, jobs, errors):
        from eval.agent import EpisodeJob

        self.jobs = [EpisodeJob(k, None, None, n) for n, k in enumerate(jobs)]
        self.keys = list(jobs)
        self.errors = list(errors)
        self.done, self.recorded, self.plans = set(), set(), []

    @property
    def exhausted(self):
        return not self.jobs

    def next(self):
        return self.jobs.pop(0) if self.jobs else None

    def take_errors(self):
        out, self.errors = self.errors, []
        return out

    def close(self):
        pass


def test_the_point_feed_hands_each_episode_out_once_per_point_in_a_row():
    scene_error = {"scene_id": "h2", "episode_id": "-", "error": "malformed"}
    feed = PointFeed(_Feed(["h0/1", "h0/0", "h1/0"], [scene_error]), [("p", "P"), ("q", "Q")])
    feed.done |= {"q/h0/0"}  # finished before a resume
    feed.recorded.add("p/h2")
    jobs = []
    while (job := feed.next()) is not None:
        jobs.append((job.point, job.key, job.seed, job.params))
    assert jobs == [("p", "h0/1", 0, "P"), ("q", "h0/1", 0, "Q"), ("p", "h0/0", 1, "P"),
                    ("p", "h1/0", 2, "P"), ("q", "h1/0", 2, "Q")]
    assert feed.exhausted
    assert feed.take_errors() == [{"point": "q", **scene_error}]
    assert feed.keys == ["p/h0/1", "q/h0/1", "p/h0/0", "q/h0/0", "p/h1/0", "q/h1/0"]


def test_a_two_key_grid_gets_its_table_plots_heat_map_and_best_config(tmp_path):
    base = load_config(None, [f"run.out={tmp_path}"])
    spec = parse_spec({"grid": {"planner.sigma_theta_deg": [15, 30],
                                "agent.llm_rating": [True, False]}}, base, "grid.yaml")
    groups = group_points(spec.points, base)
    assert [len(g.points) for g in groups] == [2, 2]  # llm_rating sets up the reasoner
    spl = {"sigma_theta_deg=15,llm_rating=true": 0.2, "sigma_theta_deg=15,llm_rating=false": 0.1,
           "sigma_theta_deg=30,llm_rating=true": 0.4, "sigma_theta_deg=30,llm_rating=false": 0.3}
    records = [{"point": name, "episode_id": str(e), "scene_id": "h", "object_category": "bed",
                "success": float(e % 2), "spl": v + 0.01 * e, "soft_spl": v,
                "distance_to_goal": 1.0, "num_steps": 10, "stop_reason": "stop", "error": None, "fallbacks": []}
               for name, v in spl.items() for e in range(6)]
    run = {"wall_s": 36.0, "episodes_run": 24, "episodes_kept": 0, "episodes_per_hour": 2400.0,
           "houses": 1, "groups": [{"wall_s": 18.0, "episodes_run": 12}] * 2,
           "points": {name: {"episodes_run": 6, "episodes_kept": 0} for name in spl}}
    result = write_outputs(tmp_path, spec, groups, records, {}, run, ["run.episodes=6"])
    assert result["best"] == "sigma_theta_deg=30,llm_rating=true" == result["points"][2]["name"]
    rows = {r["name"]: r for r in result["points"]}
    for name, v in spl.items():
        row = rows[name]
        assert row["spl"] == pytest.approx(v + 0.025) and row["episodes"] == 6
        if name != result["first"]:  # the same per-episode offsets: a difference without spread
            d = row["vs_first"]["spl"]
            assert d["diff"] == pytest.approx(v - 0.2)
            assert d["ci95"] == pytest.approx([v - 0.2] * 2)
    assert json.loads((tmp_path / "sweep.json").read_text()) == result
    table = (tmp_path / "sweep.md").read_text()
    row = "| **sigma_theta_deg=30,llm_rating=true** | 50.0 [16.7, 83.3] | 42.5 [41.2, 43.8] |"
    assert row in table
    assert "+20.0 [20.0, 20.0]" in table and "_24 episodes in 36 s (2400 episodes per hour" in table
    for png in ("planner.sigma_theta_deg.png", "agent.llm_rating.png", "spl_heatmap.png"):
        assert (tmp_path / "plots" / png).stat().st_size > 0 and f"(plots/{png})" in table
    best = load_config(tmp_path / "best.yaml")
    assert best == load_config(None, [f"run.out={tmp_path / 'best'}", "planner.sigma_theta_deg=30",
                                      "agent.llm_rating=true"])
    summary = json.loads((tmp_path / "points" / result["best"] / "summary.json").read_text())
    assert summary["spl"] == pytest.approx(0.425) and summary["run"]["group"] == 1
    assert summary["config"]["planner"]["sigma_theta_deg"] == 30.0


def test_a_sweep_output_that_cannot_be_written_is_named_with_the_way_on(tmp_path, monkeypatch):
    import errno
    import os

    from eval.run import sweep
    from eval.run.output_folder import WriteFailed

    base = load_config(None, [f"run.out={tmp_path}"])
    spec = parse_spec({"grid": {"planner.sigma_theta_deg": [15, 30]}}, base, "grid.yaml")
    records = [{"point": p.name, "episode_id": "0", "scene_id": "h", "object_category": "bed",
                "success": 1.0, "spl": 0.5, "soft_spl": 0.5, "distance_to_goal": 0.0,
                "num_steps": 10, "stop_reason": "stop", "error": None, "fallbacks": []}
               for p in spec.points]
    run = {"wall_s": 1.0, "episodes_run": 2, "episodes_kept": 0, "episodes_per_hour": 7200.0,
           "houses": 1, "groups": [{"wall_s": 1.0, "episodes_run": 2}],
           "points": {p.name: {"episodes_run": 1, "episodes_kept": 0} for p in spec.points}}

    def full(*args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(sweep.os, "replace", full)
    with pytest.raises(WriteFailed, match=r"points/sigma_theta_deg=15/episodes\.jsonl: No space left on "
                                          r"device.*--resume"):
        write_outputs(tmp_path, spec, group_points(spec.points, base), records, {}, run, [])


# ------------------------------------------------------------------------------- a run


def _sweep_command(spec: Path, out: Path):
    return [sys.executable, "-m", "eval.run.cli", "sweep", str(spec), "--out", str(out),
            "--batch-size", "1", *TINY]


def test_a_sweep_killed_and_resumed_runs_every_point_once_and_its_base_point_equals_eval(
        plain_eval, tmp_path, capsys):
    spec = _spec(tmp_path, SPEC)
    out = tmp_path / "sweep"
    command = _sweep_command(spec, out)
    records = out / "sweep_episodes.jsonl"
    done, again = killed_and_resumed(command, records, 6)
    # which groups run and why, then the rate over the whole sweep
    assert "group 2: 1 point on its own agent (differs from the base config in " \
           "planner.window_radius=2.0)" in again.stdout
    assert f"{6 - done} episodes in " in again.stdout and "episodes per hour over the whole " \
           f"sweep), {done} kept from before" in again.stdout

    swept = [json.loads(line) for line in records.read_text().splitlines()]
    keys = [(r["point"], r["scene_id"], r["episode_id"]) for r in swept]
    assert len(keys) == len(set(keys)) == 6  # nothing lost, nothing run twice
    by_point = {name: _by_key(_records(out / "points" / name)) for name in NAMES}
    assert by_point["base"] == _by_key(_records(plain_eval))  # bit for bit
    assert by_point[NAMES[1]].keys() == by_point["base"].keys()
    assert by_point[NAMES[1]] != by_point["base"]  # a strong change shows somewhere
    # each point folder is an eval's: its records less the "point" field, its own config
    for name in NAMES:
        assert all("point" not in r for r in _records(out / "points" / name))
        summary = json.loads((out / "points" / name / "summary.json").read_text())
        assert summary["num_episodes"] == 2 and summary["run"]["point"] == name
        assert summary["config"]["run"]["out"] == str(out / "points" / name)
    summary = json.loads((out / "points" / NAMES[1] / "summary.json").read_text())
    assert summary["config"]["planner"]["sigma_theta_deg"] == 5.0
    reference = json.loads((plain_eval / "summary.json").read_text())
    base = json.loads((out / "points" / "base" / "summary.json").read_text())
    assert {k: v for k, v in base.items() if k not in ("run", "config")} == \
        {k: v for k, v in reference.items() if k not in ("run", "config")}

    result = json.loads((out / "sweep.json").read_text())
    assert [g["points"] for g in result["groups"]] == [NAMES[:2], NAMES[2:]]
    assert result["groups"][1]["differs"] == {"planner.window_radius": 2.0}
    rows = {r["name"]: r for r in result["points"]}
    assert list(rows) == NAMES and rows["base"]["vs_first"] == {}
    assert rows["base"]["spl"] == pytest.approx(reference["spl"])
    for name, row in rows.items():
        assert row["episodes"] == 2 and set(row["ci95"]) == {
            "success", "spl", "soft_spl", "distance_to_goal"}
        lo, hi = row["ci95"]["soft_spl"]
        assert lo <= row["soft_spl"] <= hi
    d = rows[NAMES[1]]["vs_first"]["soft_spl"]
    assert d["diff"] == pytest.approx(rows[NAMES[1]]["soft_spl"] - rows["base"]["soft_spl"])
    table = (out / "sweep.md").read_text()
    assert all(f"| {name} |" in table or f"| **{name}** |" in table for name in NAMES)
    assert f"**{result['best']}**" in table
    for key in ("planner.explore_weight", "planner.sigma_theta_deg", "planner.window_radius"):
        assert (out / "plots" / f"{key}.png").stat().st_size > 0
        assert f"(plots/{key}.png)" in table
    best = next(p for p in load_spec(spec, load_config(None, TINY)).points
                if p.name == result["best"])
    loaded = load_config(out / "best.yaml")
    assert loaded.planner == best.config.planner and loaded.run.out == str(out / "best")
    assert loaded == load_config(None, TINY + list(best.overrides) + [f"run.out={out / 'best'}",
                                                                      "run.batch_size=1"])

    # a finished sweep resumed writes its tables again and runs nothing
    (out / "sweep.md").unlink()
    assert cli.main(["sweep", str(spec), "--out", str(out), "--batch-size", "1", *TINY,
                     "--resume"]) == 0
    assert (out / "sweep.md").exists() and records.read_text().count("\n") == 6
    # another SPEC, or another config, in the same folder is refused
    other = _spec(tmp_path, {"points": [{}, {"planner.sigma_theta_deg": 5}]}, "other.yaml")
    capsys.readouterr()
    for args in (_sweep_command(other, out), command + ["protocol.max_steps=41"]):
        assert cli.main(args[args.index("sweep"):] + ["--resume"]) == 2
        assert "another run" in capsys.readouterr().err
    assert records.read_text().count("\n") == 6
    assert cli.main(["sweep", str(spec), "--out", str(out), *TINY]) == 2  # not without --resume

