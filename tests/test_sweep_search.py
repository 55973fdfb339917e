"""``mvpnav sweep`` of a ``search:`` SPEC: its errors, its space, the rounds an optuna study
asks (the same after a resume), and a search killed and resumed."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from eval.run.config import ConfigError, EvalConfig, load_config
from eval.run.sweep_search import (ask_round, base_params, distributions, open_study,
                                   trial_name)
from eval.run.sweep_spec import load_spec, parse_spec

from .conftest import TINY, killed_and_resumed
from .test_eval_run import _by_key, _records

REPO = Path(__file__).resolve().parents[1]
SPACE = {"planner.sigma_theta_deg": {"low": 5, "high": 90},
         "planner.explore_weight": {"low": 0.05, "high": 2.0, "log": True},
         "agent.stage_max_steps": {"low": 10, "high": 60, "step": 10},
         "agent.llm_rating": [True, False]}


def _search(**given):
    return {"search": {"space": SPACE, "trials": 6, **given}}


def test_a_search_spec_reads_its_ranges_by_the_config_keys_types():
    spec = parse_spec(_search(batch=3, seed=4, objective="distance_to_goal"), EvalConfig())
    assert spec.kind == "search" and spec.points == () and spec.keys == tuple(SPACE)
    s = spec.search
    assert (s.trials, s.batch, s.seed, s.direction) == (6, 3, 4, "minimize")
    sigma, weight, steps, rating = (s.space[k] for k in SPACE)
    assert not sigma.is_int and steps.is_int and weight.log and rating.choices == (True, False)
    d = distributions(s.space)
    # a float key with int bounds is a float range; an int key an int range on its step
    assert type(d["planner.sigma_theta_deg"]).__name__ == "FloatDistribution"
    assert d["agent.stage_max_steps"].step == 10 and d["agent.stage_max_steps"].high == 60
    # the base config (30 degrees, 0.5, 30 steps, llm_rating on) lies in the space
    assert base_params(s.space, EvalConfig()) == {
        "planner.sigma_theta_deg": 30.0, "planner.explore_weight": 0.5,
        "agent.stage_max_steps": 30, "agent.llm_rating": True}
    narrow = parse_spec({"search": {"space": {"planner.sigma_theta_deg": {"low": 40, "high": 90}},
                                    "trials": 2}}, EvalConfig())
    assert base_params(narrow.search.space, EvalConfig()) is None
    nested = parse_spec({"search": {"space": {"planner": {"sigma_theta_deg": [15, 30]}},
                                    "trials": 2}}, EvalConfig())
    assert nested.keys == ("planner.sigma_theta_deg",)


@pytest.mark.parametrize("search, named", [
    ({"space": SPACE, "trials": 4, "budget": 3}, "search: unknown key 'budget'"),
    ({"space": {}, "trials": 4}, "search.space must be a non-empty mapping"),
    ({"space": SPACE}, "search.trials must be a positive int, got None"),
    ({"space": SPACE, "trials": 0}, "search.trials must be a positive int, got 0"),
    ({"space": SPACE, "trials": 4, "batch": 2.5}, "search.batch must be a positive int"),
    ({"space": SPACE, "trials": 4, "objective": "sr"}, "search.objective 'sr'"),
    ({"space": {"planner.sigma_theta_deg": {"low": 60, "high": 5}}, "trials": 4},
     "'planner.sigma_theta_deg': low 60 is above high 5"),
    ({"space": {"planner.explore_weight": {"low": 0, "high": 1, "log": True}}, "trials": 4},
     "'planner.explore_weight': a log range needs low > 0"),
    ({"space": {"planner.explore_weight": {"low": 0.1, "high": 1, "log": True, "step": 0.1}},
      "trials": 4}, "cannot go with log"),
    ({"space": {"planner.explore_weight": {"low": "a", "high": 1}}, "trials": 4},
     "low and high must both be numbers"),
    ({"space": {"planner.explore_weight": {"low": 0.1, "hi": 1}}, "trials": 4},
     "unknown key 'hi'"),
    ({"space": {"agent.stage_max_steps": {"low": 10, "high": 60, "step": 2.5}}, "trials": 4},
     "agent.stage_max_steps is an int"),
    ({"space": {"planner.explore_weight": {"low": -1, "high": 1}}, "trials": 4},
     "planner.explore_weight"),  # the config refuses a negative weight
    ({"space": {"planner.sigma_thetta_deg": {"low": 5, "high": 60}}, "trials": 4},
     "planner.sigma_thetta_deg"),
    ({"space": {"agent.llm_rating": []}, "trials": 4}, "the list of choices is empty"),
    ({"space": {"agent.llm_rating": [True, True]}, "trials": 4}, "repeat a value"),
    ({"space": {"planner.sigma_theta_deg": 15}, "trials": 4}, "expected a range"),
    ({"space": {"run.seed": [1, 2]}, "trials": 4}, "run.* keys"),
])
def test_a_bad_search_is_an_error_naming_the_file_and_the_key(search, named, tmp_path):
    path = tmp_path / "search.yaml"
    path.write_text(yaml.safe_dump({"search": search}))
    with pytest.raises(ConfigError) as err:
        load_spec(path, EvalConfig())
    assert named in str(err.value) and str(path) in str(err.value)


def test_rounds_ask_the_base_config_first_and_the_same_trials_after_a_reopen(tmp_path):
    """The study's rounds depend on its stored history only: a study closed mid-round and
    opened again (a killed search resumed) asks what one left open asks."""
    search = parse_spec(_search(batch=4, seed=1), EvalConfig()).search
    space = distributions(search.space)
    value = lambda n: 0.1 * ((7 * n) % 5)  # noqa: E731  (any told values)

    def rounds(reopen_after: int | None, path: Path):
        study = open_study(path, search, EvalConfig(), resume=False)
        asked = []
        while (got := ask_round(study, search, space, search.batch)) is not None:
            round_no, numbers = got
            asked.append((round_no, [dict(study.trials[n].params) for n in numbers]))
            if reopen_after == round_no:  # killed before the round was told
                study = open_study(path, search, EvalConfig(), resume=True)
                reopen_after = None
                continue
            for n in numbers:
                study.tell(n, value(n))
        return asked, study

    straight, study = rounds(None, tmp_path / "a.db")
    resumed, _ = rounds(1, tmp_path / "b.db")
    assert [r for r, _ in straight] == [1, 2] and len(straight[1][1]) == 2  # 6 trials, 4 a round
    assert straight[0][1][0] == base_params(search.space, EvalConfig())  # trial-0000
    assert len({json.dumps(p, sort_keys=True) for _, ps in straight for p in ps}) == 6
    # the killed round is asked again as it was (its trials, then the next round the same)
    assert resumed[0] == resumed[1] == straight[0] and resumed[2] == straight[1]
    assert [t.user_attrs["round"] for t in study.trials] == [1, 1, 1, 1, 2, 2]


def test_a_search_killed_and_resumed_runs_every_trial_once_and_its_base_trial_equals_eval(
        plain_eval, tmp_path):
    spec = tmp_path / "search.yaml"
    spec.write_text(yaml.safe_dump({"search": {
        "space": {"planner.sigma_theta_deg": {"low": 5, "high": 90},
                  "planner.explore_weight": [0.0, 0.5]},
        "trials": 3, "batch": 2, "seed": 3}}))
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "eval.run.cli", "sweep", str(spec), "--out", str(out),
               "--batch-size", "2", *TINY]
    records = out / "sweep_episodes.jsonl"
    done, again = killed_and_resumed(command, records, 6)
    assert "round 1, group 1: 2 points on one agent in one batch" in again.stdout
    assert "round 2, group 2: 1 point on its own agent" in again.stdout
    assert f"{done} kept from before" in again.stdout

    swept = [json.loads(line) for line in records.read_text().splitlines()]
    keys = [(r["point"], r["scene_id"], r["episode_id"]) for r in swept]
    assert len(keys) == len(set(keys)) == 6  # 3 trials x 2 episodes: none lost, none twice
    names = [trial_name(n) for n in range(3)]
    assert _by_key(_records(out / "points" / names[0])) == _by_key(_records(plain_eval))
    result = json.loads((out / "sweep.json").read_text())
    assert [r["name"] for r in result["points"]] == names
    history = result["search"]["history"]
    assert result["search"]["base_config_trial"] == names[0] == history[0]["trial"]
    assert history[0]["params"] == {"planner.sigma_theta_deg": 30.0,
                                    "planner.explore_weight": 0.5}
    rows = {r["name"]: r for r in result["points"]}
    for t in history:  # the study was told each trial's mean SPL, the table's
        assert t["state"] == "COMPLETE" and t["value"] == pytest.approx(rows[t["trial"]]["spl"])
        summary = json.loads((out / "points" / t["trial"] / "summary.json").read_text())
        assert summary["config"]["planner"]["sigma_theta_deg"] == pytest.approx(
            t["params"]["planner.sigma_theta_deg"])
    best = max(history, key=lambda t: t["value"])["trial"]  # the first of a tie
    assert result["best"] == best and result["best_by"] == "spl"
    assert load_config(out / "best.yaml").planner.sigma_theta_deg == pytest.approx(
        next(t for t in history if t["trial"] == best)["params"]["planner.sigma_theta_deg"])
    table = (out / "sweep.md").read_text()
    assert "An optuna study" in table and "trial-0000 is the base config's values" in table
    for png in ("planner.sigma_theta_deg.png", "planner.explore_weight.png", "history.png"):
        assert (out / "plots" / png).stat().st_size > 0 and f"(plots/{png})" in table
    # the study file holds the trials; a finished search resumed runs nothing more
    again = subprocess.run(command + ["--resume"], cwd=REPO, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0 and records.read_text().count("\n") == 6
    assert json.loads((out / "sweep.json").read_text())["search"]["history"] == history
