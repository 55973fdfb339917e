"""Decision records and ``mvpnav tune``: every record of a run has its decisions, each plans again
to the g_mid it recorded; the tuning objective equals a numpy reference on them and its gradient
finite differences; the command writes a loadable tuned config and its closed-loop check."""
import json
import math
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvpnav_jax as mj
from eval.agent.decision_records import decisions_path, load_decisions
from eval.bench import reference_planner as ref
from eval.run.config import load_config, planner_params
from eval.run.evaluate import run_eval
from eval.tune.decision_data import (prepare_episode, run_decisions, stack_rows,
                                     stacked_order)
from eval.world.scene_catalog import open_catalog

from .conftest import QUICK

# three houses, six episodes of up to 90 steps: a few decisions each
DECIDE = [q for q in QUICK if not q.startswith(("run.num_scenes", "run.episodes",
                                                 "protocol.max_steps"))] + [
    "run.num_scenes=3", "run.episodes=6", "protocol.max_steps=90", "run.record_decisions=true"]


@pytest.fixture(scope="module")
def decided(tmp_path_factory):
    out = tmp_path_factory.mktemp("decided")
    cfg = load_config(None, DECIDE + [f"run.out={out}"])
    run_eval(cfg, progress=False)
    return out, cfg


@pytest.fixture(scope="module")
def rows(decided):
    out, cfg = decided
    catalog = open_catalog(cfg.run.scenes, num_scenes=cfg.run.num_scenes, seed=cfg.run.seed)
    found, missing = run_decisions(out)
    assert found and not missing
    rows, skipped = [], Counter()
    for record, path in found:
        scene = catalog.load(catalog.index(record["scene_id"]))
        rows += prepare_episode(load_decisions(path), scene, record["scene_id"], 1.0, skipped)
    assert len(rows) >= 6
    return rows, cfg, catalog, found


def test_every_record_has_its_decisions_and_each_plans_again_to_its_g_mid(decided):
    out, _ = decided
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert records and all(r["error"] is None for r in records)
    plan = jax.jit(mj.plan_stage, static_argnums=6)
    planned = 0
    for r in records:
        key = f"{r['scene_id']}/{r['episode_id']}"
        dec = load_decisions(decisions_path(out / "decisions", key))
        assert dec.key == key and dec.object_category == r["object_category"]
        a = dec.arrays
        assert len(dec) == len(r["stage_starts"]) and list(a["step"]) == r["stage_starts"]
        assert np.all(np.diff(a["stage"]) >= 0)
        for k in range(len(dec)):
            s = dec.stage(k)
            again = plan(s.obstacle, s.unknown, s.entities, s.pose, s.heading, s.params, s.grid,
                         s.explore, s.goal, s.use_goal)
            np.testing.assert_allclose(np.asarray(again.goal), a["g_mid"][k], atol=1e-5)
            assert bool(again.has_goal) == bool(a["has_goal"][k])
            planned += 1
    assert planned >= 10


def test_the_objective_equals_numpy_and_the_argmax_is_the_recorded_g_mid(rows):
    rows_, cfg, catalog, found = rows
    base = planner_params(cfg)
    groups = stack_rows(rows_)
    soft, hard = [], []
    for cells in groups:
        s, h = mj.decision_costs(base, cells, 0.05)
        soft += list(np.asarray(s))
        hard += list(np.asarray(h))
    order = stacked_order(rows_)
    # the live cells' values pick the cell the planner picked on the whole map
    np.testing.assert_allclose(hard, [r.chosen_cost for r in order], rtol=1e-6)
    for r, s in zip(order, soft):  # numpy, float64, entity by entity
        assert s == pytest.approx(ref.soft_goal_cost(r, base, 0.05), rel=1e-3, abs=1e-6)
    assert min(soft) >= -0.05 and max(soft) > 0.0  # costs, a cell's rounding aside
    assert {len(g.entities.valid[0]) for g in groups} <= {4, 8, 16, 32}


def test_a_cells_cost_is_one_minus_its_progress_rate_on_scikit_fmm_geodesics(rows):
    """progress_j = 1 - (D(agent, goal) - D(j, goal)) / D(agent, j), with D scikit-fmm's on the
    house's true navigable map, in [0, 2] by the triangle inequality; the detour is
    (D(agent, j) + D(j, goal)) / D(agent, goal) - 1."""
    from .test_episodes import skfmm_field

    rows_, _, catalog, found = rows
    record, path = found[0]
    scene = catalog.load(catalog.index(record["scene_id"]))
    c = scene.grid.cell_size
    to_goal = skfmm_field(scene, record["object_category"])
    mine = [r for r in rows_ if r.key == f"{record['scene_id']}/{record['episode_id']}"]
    detours = prepare_episode(load_decisions(path), scene, record["scene_id"], 1.0, Counter(),
                              objective="detour")
    assert mine and len(detours) == len(mine)
    for r, detour in zip(mine, detours):
        start = np.zeros(scene.grid.shape, bool)
        start[int(r.pose[1] / c), int(r.pose[0] / c)] = True
        from_agent = ref.travel_time(scene.navigable, start, c, order=1)
        i, j = (r.xy[:, ::-1] / c).astype(int).T
        inside = (i < scene.grid.shape[0]) & (j < scene.grid.shape[1])  # the map is padded
        d0 = to_goal[start][0]
        want = np.full(len(i), np.inf)
        with np.errstate(invalid="ignore"):  # unreachable: inf / inf = nan, not finite either
            want[inside] = 1 - (d0 - to_goal[i[inside], j[inside]]) / from_agent[i[inside],
                                                                                 j[inside]]
        reach = np.isfinite(want)
        assert reach.any()
        np.testing.assert_allclose(r.cost[reach], want[reach], rtol=1e-3, atol=1e-3)
        d = np.full(len(i), np.inf)
        d[inside] = (from_agent[i[inside], j[inside]] + to_goal[i[inside], j[inside]]) / d0 - 1
        np.testing.assert_allclose(detour.cost[reach], d[reach], rtol=1e-3, atol=1e-3)
        # a cell the truth says is unreachable costs the decision's worst reachable live cell
        # (of the whole map: the row holds every second row and column)
        assert np.all(r.cost[~reach] == r.cost[~reach].max())
        assert np.all(r.cost[~reach] >= r.cost[reach].max())
        assert r.cost.min() >= -0.02 and r.cost.max() <= 2.02


def test_the_sight_objective_is_the_progress_rate_to_where_the_goal_is_seen(rows):
    """The same rate on scikit-fmm geodesics, to ``sight_cells`` instead of the view points; a
    decision taken where the goal can be seen already is left out."""
    from eval.world.episodes import sight_cells

    rows_, _, catalog, found = rows
    checked = 0
    for record, path in found:
        scene = catalog.load(catalog.index(record["scene_id"]))
        c = scene.grid.cell_size
        seen = sight_cells(scene, record["object_category"], 3.0)
        to_seen = ref.travel_time(scene.navigable, seen, c, order=1)
        skipped = Counter()
        dec = load_decisions(path)
        sight = prepare_episode(dec, scene, record["scene_id"], 1.0, skipped,
                                objective="sight", sight_range=3.0)
        for r in sight:
            start = np.zeros(scene.grid.shape, bool)
            start[int(r.pose[1] / c), int(r.pose[0] / c)] = True
            assert not seen[start][0]
            from_agent = ref.travel_time(scene.navigable, start, c, order=1)
            i, j = (r.xy[:, ::-1] / c).astype(int).T
            inside = (i < scene.grid.shape[0]) & (j < scene.grid.shape[1])
            want = np.full(len(i), np.inf)
            with np.errstate(invalid="ignore"):
                want[inside] = 1 - (to_seen[start][0] - to_seen[i[inside], j[inside]]) / \
                    from_agent[i[inside], j[inside]]
            reach = np.isfinite(want)
            np.testing.assert_allclose(r.cost[reach], want[reach], rtol=1e-3, atol=1e-3)
            checked += 1
        at_target = sum(n for why, n in skipped.items() if "(sight) already" in why)
        poses = dec.arrays["pose"][~dec.arrays["use_goal"] & dec.arrays["has_goal"]]
        assert at_target == sum(seen[int(p[1] / c), int(p[0] / c)] for p in poses)
    assert checked >= 3


def test_the_gradient_matches_finite_differences(rows):
    rows_, cfg, _, _ = rows
    base = planner_params(cfg)
    groups = stack_rows(rows_)
    u = mj.unconstrain_params(base)
    loss = jax.jit(lambda v: mj.tuning_loss(v, base, groups, 0.05))
    grad = jax.jit(jax.grad(lambda v: mj.tuning_loss(v, base, groups, 0.05)))(u)
    assert mj.constrain_params(u, base).k_obstacle == pytest.approx(float(base.k_obstacle),
                                                                    rel=1e-5)
    checked = 0
    for name in mj.TUNED:
        eps = 1e-3  # the traversability layer's min() has kinks: small steps
        up, down = dict(u), dict(u)
        up[name] = u[name] + eps
        down[name] = u[name] - eps
        fd = (float(loss(up)) - float(loss(down))) / (2 * eps)
        g = float(grad[name])
        if abs(fd) < 1e-5 and abs(g) < 1e-5:
            continue  # a parameter these decisions do not feel
        assert g == pytest.approx(fd, rel=0.1, abs=1e-4), name
        checked += 1
    assert checked >= 6


def test_fixed_parameters_keep_their_values_while_the_others_move(rows):
    from eval.tune.optimise import fit

    rows_, cfg, _, _ = rows
    base = planner_params(cfg)
    groups = stack_rows(rows_)
    result = fit(groups, groups, base, steps=3, learning_rate=0.05, temperature=0.05,
                 fixed=("k_obstacle", "sigma_min"))
    start, end = result["params"][0], result["params"][-1]
    for name in ("k_obstacle", "sigma_min"):
        assert end[name] == start[name] == pytest.approx(float(getattr(base, name)), rel=1e-5)
    assert sum(end[n] != start[n] for n in mj.TUNED) >= 4


def test_an_unknown_objective_or_name_to_fix_is_an_error_before_anything_runs(tmp_path):
    from eval.tune.command import run_tune

    with pytest.raises(ValueError, match="cannot fix min_speed: not a tuned parameter"):
        run_tune(load_config(None, DECIDE), out=tmp_path / "tune", fixed=("min_speed",))
    with pytest.raises(ValueError,
                       match="unknown objective 'nope'; known: progress, sight, detour"):
        run_tune(load_config(None, DECIDE), out=tmp_path / "tune", objective="nope")
    assert not (tmp_path / "tune").exists()


def test_parameters_outside_the_bounds_are_an_error_naming_them():
    with pytest.raises(ValueError, match="eta_explored = 2"):
        mj.unconstrain_params(mj.PlannerParams(eta_explored=2.0))
    u = {n: jnp.float32(v) for n, v in zip(mj.TUNED, (-50.0, 50.0, 0, 0, 0, 0, 0, 0))}
    p = mj.constrain_params(u, mj.PlannerParams())
    assert float(p.sigma_theta) == pytest.approx(mj.TUNING_BOUNDS["sigma_theta"][0], rel=1e-4)
    assert float(p.k_obstacle) == pytest.approx(mj.TUNING_BOUNDS["k_obstacle"][1], rel=1e-4)
    lo, hi = mj.TUNING_BOUNDS["sigma_min"]
    assert float(p.sigma_min) == pytest.approx(math.sqrt(lo * hi), rel=1e-4)  # the middle


def test_mvpnav_tune_writes_a_loadable_config_and_checks_it_on_held_out_houses(decided, rows,
                                                                               tmp_path, capsys):
    from eval.run import cli

    run_dir, _ = decided
    out = tmp_path / "tune"
    # the run given twice: its decisions pooled twice over
    rc = cli.main(["tune", "--from-run", str(run_dir), "--from-run", str(run_dir), "--scenes",
                   "procedural:5", "--steps", "3", "--check-episodes", "2", "--fixed",
                   "k_obstacle,eta_explored", "--out", str(out), *[
                       q for q in DECIDE if not q.startswith(("run.", "agent.trajectory"))]])
    assert rc == 0, capsys.readouterr().err[-2000:]
    result = json.loads((out / "tune.json").read_text())
    assert len(result["loss"]) == 3 and len(result["validation_loss"]) == 4
    assert result["houses"]["held_out"] == ["procedural_3", "procedural_4"]
    assert set(result["houses"]["train"] + result["houses"]["validation"]) == {
        "procedural_0", "procedural_1", "procedural_2"}
    assert "privileged" in result["objective"]["note"]
    # the default objective, sight, leaves out the decisions taken where the goal was in view
    assert result["objective"]["name"] == "sight"
    _, cfg, catalog, found = rows
    sight = sum(len(prepare_episode(load_decisions(path), catalog.load(catalog.index(
        record["scene_id"])), record["scene_id"], 1.0, Counter(), objective="sight",
        sight_range=cfg.perception.map_range)) for record, path in found)
    assert result["decisions"]["train"] + result["decisions"]["validation"] == 2 * sight
    assert result["optimiser"]["fixed"] == ["k_obstacle", "eta_explored"]
    assert result["params_after"]["eta_explored"] == pytest.approx(0.5, rel=1e-5)
    tuned = load_config(out / "tuned.yaml")
    after = result["params_after"]
    assert tuned.planner.sigma_theta_deg == pytest.approx(math.degrees(after["sigma_theta"]),
                                                          rel=1e-5)
    assert tuned.planner.k_unknown == pytest.approx(after["k_unknown"], rel=1e-5)
    check = result["check"]
    assert set(check["runs"]) == {"paper defaults", "tuned"} and check["episodes"] == 2
    assert check["tuned_minus_given"]["spl"]["n"] == 2
    for folder in ("default", "tuned"):
        records = (out / "check" / folder / "episodes.jsonl").read_text().splitlines()
        assert {json.loads(r)["scene_id"] for r in records} <= {"procedural_3", "procedural_4"}
    assert (out / "tune.png").stat().st_size > 0 and "ΔSPL" in (out / "check.md").read_text()
    assert "validation loss" in capsys.readouterr().out


def test_decisions_show_lists_an_episode_and_draws_a_decision_planned_again(decided, tmp_path,
                                                                           capsys):
    from eval.run import cli

    run_dir, _ = decided
    record = json.loads((run_dir / "episodes.jsonl").read_text().splitlines()[0])
    key = f"{record['scene_id']}/{record['episode_id']}"
    figure = tmp_path / "stage.png"
    assert cli.main(["decisions", "show", str(run_dir), key, "--out", str(figure)]) == 0
    out = capsys.readouterr().out
    count = len(record["stage_starts"])
    assert f"{key}: goal {record['object_category']}, {count} decisions" in out
    assert "g_mid equals the recorded one" in out and figure.stat().st_size > 10_000
    assert cli.main(["decisions", "show", str(run_dir), "nowhere/0"]) == 2
    assert "no decisions of episode 'nowhere/0'" in capsys.readouterr().err


def test_decisions_summary_counts_turn_backs_and_steps_before_the_goal_is_seen(monkeypatch,
                                                                               capsys):
    """Hand-worked: an episode that walks +x, turns back at its third stage, then sees the goal
    at step 40; another that never sees it."""
    import types

    from eval.run import cli
    from eval.tune import exploration

    def arrays(modes, steps, poses, goals, use_goal):
        return {"mode": np.array(modes), "step": np.array(steps),
                "pose": np.array([[x, y, 0.0] for x, y in poses], np.float32),
                "g_mid": np.array(goals, np.float32), "use_goal": np.array(use_goal),
                "has_goal": np.ones(len(modes), bool)}

    episodes = {
        "a": arrays(["explore", "explore", "explore", "find"], [12, 20, 30, 40],
                    [(0, 0), (1, 0), (2, 0), (1.5, 0)], [(1, 0), (2, 0), (1, 0.5), (3, 3)],
                    [False, False, False, True]),
        "b": arrays(["explore", "explore"], [12, 20], [(0, 0), (0.1, 0)], [(0.1, 0), (-1, 0)],
                    [False, False]),
    }
    found = [({"success": 1.0, "spl": 0.5}, "a"), ({"success": 0.0, "spl": 0.0}, "b")]
    monkeypatch.setattr(exploration, "run_decisions", lambda run_dir: (found, []))
    monkeypatch.setattr(exploration, "load_decisions",
                        lambda key: types.SimpleNamespace(arrays=episodes[key]))
    s = exploration.exploration_stats("run")
    assert s["decisions"] == {"argmax": 5, "given": 1} and s["modes"] == {"explore": 5, "find": 1}
    assert s["seen"] == 1 and s["steps_before_seen"] == {"mean": 40.0, "median": 40.0}
    # a's stages 1 (ahead) and 2 (behind) count; b moved 0.1 m only
    assert s["stage_pairs"] == 2 and s["turn_backs"] == 0.5
    assert s["success"] == 0.5 and s["spl"] == 0.25
    assert cli.main(["decisions", "summary", "run"]) == 0
    assert "| run | 2 | 50.0 | 25.0 | 5 / 1 / 0 | 1 | 40.0, 40 | 50.0% of 2 |" in \
        capsys.readouterr().out
