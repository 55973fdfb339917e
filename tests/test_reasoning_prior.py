"""Reasoning backends over a category prior: goal parsing, scores, mode, direction, the uniform
ablation, the simulated judge, make_reasoner, the co-occurrence counts and the shipped prior."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from eval.run.build_prior import build, main as build_main
from eval.world.scenes.vocabulary import CATEGORIES, category_id
from perception.gssl import MAIN, NODE, SUB
from perception.reasoning import (DIRECTIONS, EntityView, GoalSpec, JudgeRequest, PriorReasoner,
                                  SimulatedJudge, StageQuery, cooccurrence_matrix, load_prior,
                                  make_reasoner, sector_of)
from perception.reasoning.cooccurrence import prior_json

C = len(CATEGORIES)
BED, PILLOW, NIGHTSTAND, TOILET, SINK, TV, SOFA, STOVE, CHAIR, TABLE, BATHTUB = (
    category_id(n) for n in ("bed", "pillow", "nightstand", "toilet", "sink", "tv_monitor", "sofa",
                             "stove", "chair", "table", "bathtub"))


def toy_matrix() -> np.ndarray:
    """A prior where a bed is indicated by pillows (0.9), nightstands (0.7) and a wall (1.0,
    structure that parse_goal must skip), and weakly by a table (0.1)."""
    m = np.zeros((C, C), np.float32)
    np.fill_diagonal(m, 1.0)
    m[BED, [PILLOW, NIGHTSTAND, TABLE, category_id("wall")]] = 0.9, 0.7, 0.1, 1.0
    return m


def view(rows) -> EntityView:
    """Entities from dicts with label, xy, and optional kind, explored, suppressed, score."""
    n = len(rows)
    return EntityView(
        slot=np.arange(10, 10 + n, dtype=np.int64),
        label=np.array([r["label"] for r in rows], np.int64),
        center=np.array([[*r["xy"], 0.5] for r in rows], np.float32).reshape(n, 3),
        size=np.full((n, 3), 0.5, np.float32),
        kind=np.array([r.get("kind", NODE) for r in rows], np.int64),
        explored=np.array([r.get("explored", False) for r in rows], bool),
        suppressed=np.array([r.get("suppressed", False) for r in rows], bool),
        score=np.array([r.get("score", np.nan) for r in rows], np.float32))


def query(entities, pose=(0.0, 0.0, 0.0), frontier=(0.0, 0.0, 0.0), goal=None, key="s/0"):
    goal = goal or GoalSpec("bed", (BED,), (PILLOW, NIGHTSTAND))
    return StageQuery(episode_key=key, stage=0, goal=goal, pose=np.array(pose, np.float32),
                      entities=entities, frontier=np.array(frontier, np.float32), gssl_json=[])


@pytest.fixture
def toy():
    return PriorReasoner(toy_matrix(), source="toy", name="toy")


def test_parse_goal_picks_main_and_top_subs_skipping_structure(toy):
    spec = toy.parse_goal("bed")
    assert spec == GoalSpec("bed", (BED,), (PILLOW, NIGHTSTAND))
    assert PriorReasoner(toy_matrix(), "toy", "toy", sub_targets=3).parse_goal("bed").sub == (
        PILLOW, NIGHTSTAND, TABLE)
    # only positive entries become sub-targets
    assert toy.parse_goal("sofa").sub == ()


@pytest.mark.parametrize("goal", ["unicorn", "wall"])
def test_parse_goal_rejects_non_object_names(toy, goal):
    with pytest.raises(ValueError, match=goal):
        toy.parse_goal(goal)


def test_scores_main_suppressed_kept_and_prior(toy):
    ents = view([
        dict(label=BED, xy=(3, 0), kind=MAIN),                      # unscored main -> 1
        dict(label=PILLOW, xy=(2, 0), kind=SUB, suppressed=True, score=0.8),  # suppressed -> 0
        dict(label=TABLE, xy=(1, 1), score=0.3),                    # scored -> kept
        dict(label=NIGHTSTAND, xy=(1, -1)),                         # unscored -> P[bed, ns]
        dict(label=TABLE, xy=(-1, 0)),                              # unscored -> P[bed, table]
    ])
    d = toy.decide([query(ents)])[0]
    np.testing.assert_allclose(d.scores, [1.0, 0.0, 0.3, 0.7, 0.1], atol=1e-6)
    assert d.scores.dtype == np.float32 and d.backend == "toy" and d.fallback is None


def test_find_targets_the_nearest_unsuppressed_main(toy):
    ents = view([
        dict(label=BED, xy=(4, 0), kind=MAIN),
        dict(label=BED, xy=(0.5, 0), kind=MAIN, suppressed=True),
        dict(label=BED, xy=(-2, 1), kind=MAIN),
        dict(label=PILLOW, xy=(1, 0), kind=SUB),
    ])
    d = toy.decide([query(ents, pose=(0.0, 0.5, 1.0))])[0]
    assert (d.mode, d.target) == ("find", 2)


def test_explore_when_only_sub_targets_are_known(toy):
    d = toy.decide([query(view([dict(label=PILLOW, xy=(1, 0), kind=SUB)]))])[0]
    assert (d.mode, d.target) == ("explore", -1)


@pytest.mark.parametrize("yaw", [0.0, 2.0, -2.5])
@pytest.mark.parametrize("sector", [0, 1, 2])
def test_direction_follows_the_high_score_entity(toy, yaw, sector):
    bearing = yaw + [math.pi / 3, 0.0, -math.pi / 3][sector]
    far = [3 * math.cos(bearing), 3 * math.sin(bearing)]
    other = yaw + [-math.pi / 3, math.pi / 3, 0.0][sector]  # a weak entity in another sector
    ents = view([dict(label=PILLOW, xy=far),
                 dict(label=TABLE, xy=[2 * math.cos(other), 2 * math.sin(other)])])
    d = toy.decide([query(ents, pose=(0.0, 0.0, yaw), frontier=(1.0, 1.0, 1.0))])[0]
    assert d.direction == DIRECTIONS[sector]


def test_direction_ignores_explored_suppressed_and_behind(toy):
    ents = view([dict(label=PILLOW, xy=(2, 2), explored=True),
                 dict(label=PILLOW, xy=(2, -2), suppressed=True),
                 dict(label=PILLOW, xy=(-3, 0))])
    d = toy.decide([query(ents, frontier=(0.0, 1.0, 0.0))])[0]
    assert d.direction == "front"


@pytest.mark.parametrize("frontier, expected", [
    ((0, 0, 5), "right-front"), ((3, 1, 0), "left-front"), ((0, 0, 0), "front"),
    ((2, 2, 2), "front"), ((2, 0, 2), "left-front")])
def test_empty_view_explores_by_frontier(toy, frontier, expected):
    d = toy.decide([query(EntityView.empty(), frontier=frontier)])[0]
    assert (d.mode, d.target, d.direction, d.scores.shape) == ("explore", -1, expected, (0,))


def test_sector_of_borders_and_behind():
    e = 1e-9
    b = np.array([0.0, math.pi / 6 + e, math.pi / 6 - e, -math.pi / 6 - e, math.pi / 2 - e,
                  math.pi / 2 + e, -math.pi / 2 + e, -math.pi / 2 - e, math.pi, 2 * math.pi + 1.0])
    assert [DIRECTIONS[s] if s >= 0 else None for s in sector_of(b)] == [
        "front", "left-front", "front", "right-front", "left-front", None, "right-front", None,
        None, "left-front"]


def test_batched_decide_equals_one_by_one(toy):
    rng = np.random.default_rng(0)
    queries = []
    for k in range(5):
        n = int(rng.integers(0, 7))
        rows = [dict(label=int(rng.choice([BED, PILLOW, TABLE, NIGHTSTAND])),
                     xy=rng.uniform(-4, 4, 2), explored=bool(rng.random() < 0.3),
                     score=float(rng.random()) if rng.random() < 0.3 else np.nan)
                for _ in range(n)]
        for r in rows:
            r["kind"] = MAIN if r["label"] == BED else NODE
        queries.append(query(view(rows), pose=(*rng.uniform(-1, 1, 2), rng.uniform(-3, 3)),
                             frontier=rng.uniform(0, 3, 3)))
    batched = toy.decide(queries)
    single = [toy.decide([q])[0] for q in queries]
    assert [(d.mode, d.direction, d.target) for d in batched] == [
        (d.mode, d.direction, d.target) for d in single]
    for a, b in zip(batched, single):
        np.testing.assert_array_equal(a.scores, b.scores)
    assert toy.decide([]) == []


def test_uniform_ablation():
    r = make_reasoner("uniform")
    assert r.name == "uniform" and r.parse_goal("bed").sub == ()
    ents = view([dict(label=BED, xy=(5, 0), kind=MAIN), dict(label=PILLOW, xy=(1, 1.7)),
                 dict(label=TABLE, xy=(1, -1), score=0.2)])
    d = r.decide([query(ents, frontier=(0.0, 0.0, 1.0))])[0]
    np.testing.assert_allclose(d.scores, [1.0, 0.5, 0.2])
    # entities in the left-front sector do not pull: the frontier alone picks the direction
    assert (d.mode, d.target, d.direction) == ("find", 0, "right-front")


def judge_request(key="s/1", attempt=0, evidence=0.5):
    return JudgeRequest(episode_key=key, attempt=attempt, goal=GoalSpec("bed", (BED,), ()),
                        label=BED, evidence=evidence, images=None)


def test_judge_is_deterministic_per_key_and_attempt():
    judge = SimulatedJudge(accuracy=0.5, seed=3)
    first = [judge.verify(judge_request(attempt=a)).confirmed for a in range(64)]
    again = [SimulatedJudge(accuracy=0.5, seed=3).verify(judge_request(attempt=a)).confirmed
             for a in reversed(range(64))][::-1]
    assert first == again
    assert 0 < sum(first) < 64  # attempts vary
    other_seed = [SimulatedJudge(accuracy=0.5, seed=4).verify(judge_request(attempt=a)).confirmed
                  for a in range(64)]
    assert other_seed != first


def test_oracle_judge_equals_the_truth():
    judge = SimulatedJudge(accuracy=1.0, evidence_threshold=0.05)
    for a, evidence in enumerate([0.0, 0.049, 0.05, 0.3]):
        v = judge.verify(judge_request(attempt=a, evidence=evidence))
        assert v.confirmed == (evidence >= 0.05) and v.backend == "simulated-judge"
    assert "SIMULATION STAND-IN" in judge.description


@pytest.mark.parametrize("accuracy", [0.9, 0.6])
def test_judge_empirical_accuracy(accuracy):
    judge = SimulatedJudge(accuracy=accuracy, seed=1)
    right = [judge.verify(judge_request(key=f"s/{k}", evidence=0.5 * (k % 2))).confirmed
             == (k % 2 == 1) for k in range(2000)]
    assert abs(np.mean(right) - accuracy) < 0.03


def test_judge_rejects_bad_accuracy():
    with pytest.raises(ValueError, match="accuracy"):
        SimulatedJudge(accuracy=1.5)


def test_prior_reasoner_verify_delegates_to_its_judge():
    oracle = PriorReasoner(toy_matrix(), "toy", "toy", judge=SimulatedJudge(accuracy=1.0))
    assert oracle.verify(judge_request(evidence=1.0)).confirmed
    assert not oracle.verify(judge_request(evidence=0.0)).confirmed


def test_make_reasoner_names_unknown_backends():
    with pytest.raises(ValueError, match="gpt5.*cooccurrence.*embedding.*uniform.*chat"):
        make_reasoner("gpt5")
    assert make_reasoner().name == "cooccurrence"


def test_prior_reasoner_rejects_bad_matrices():
    with pytest.raises(ValueError, match="50 x 50"):
        PriorReasoner(np.zeros((3, 3)), "x", "x")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        PriorReasoner(np.full((C, C), 2.0), "x", "x")


def test_cooccurrence_counts_by_hand():
    houses = [[("bed", 0), ("pillow", 0), ("door", 0), ("toilet", 1), ("sink", 1)],
              [("bed", 0), ("chair", -1)]]
    m = cooccurrence_matrix(houses, smoothing=0.0)
    assert m[BED, PILLOW] == 1.0 and m[PILLOW, BED] == 0.5 and m[TOILET, BED] == 0.0
    assert m[SINK, TOILET] == 1.0 and m[CHAIR].sum() == 1.0  # not in a room: only its diagonal
    assert np.all(m[:4] == 0) and np.all(m[:, :4] == 0) and np.all(np.diag(m)[4:] == 1)
    # smoothing pulls towards the base rate: bed is in 2 of 3 rooms
    s = cooccurrence_matrix(houses, smoothing=1.0)
    np.testing.assert_allclose(s[BED, PILLOW], (1 + 2 / 3) / (1 + 1), rtol=1e-6)
    np.testing.assert_allclose(s[BED, STOVE], 2 / 3, rtol=1e-6)  # never seen: the base rate
    with pytest.raises(ValueError, match="unicorn"):
        cooccurrence_matrix([[("unicorn", 0)]])


def test_shipped_prior_is_disjoint_and_large_enough():
    _, meta = load_prior()
    assert meta["num_houses"] >= 300 and meta["seeds"][0] >= 1_000_000_000
    assert meta["seeds"][1] - meta["seeds"][0] + 1 == meta["num_houses"]
    assert "disjoint" in meta["source"]


def test_shipped_prior_has_common_sense():
    m, _ = load_prior()
    assert min(m[BED, NIGHTSTAND], m[BED, PILLOW]) > max(m[BED, TOILET], m[BED, STOVE],
                                                         m[BED, SINK]) + 0.5
    assert min(m[TOILET, SINK], m[TOILET, BATHTUB]) > max(m[TOILET, BED], m[TOILET, SOFA],
                                                          m[TOILET, STOVE]) + 0.3
    assert m[TV, SOFA] > max(m[TV, BATHTUB], m[TV, BED], m[TV, TOILET]) + 0.5
    assert make_reasoner().parse_goal("bed").sub == tuple(sorted((NIGHTSTAND, PILLOW), key=lambda
                                                                 c: (-m[BED, c], c)))


def test_load_prior_maps_by_name_and_names_mismatches(tmp_path):
    m, _ = load_prior()
    order = np.random.default_rng(0).permutation(C)
    shuffled = prior_json(m[np.ix_(order, order)], {"source": "t"}, [CATEGORIES[i] for i in order])
    (tmp_path / "p.json").write_text(json.dumps(shuffled))
    back, meta = load_prior(tmp_path / "p.json")
    np.testing.assert_allclose(back, m, atol=1e-4)
    assert meta["source"] == "t"
    broken = dict(shuffled, categories=["griffin" if c == "sofa" else c
                                        for c in shuffled["categories"]])
    (tmp_path / "b.json").write_text(json.dumps(broken))
    with pytest.raises(ValueError, match="missing.*sofa.*extra.*griffin"):
        load_prior(tmp_path / "b.json")


def test_build_prior_refuses_evaluation_seeds_and_writes_a_loadable_file(tmp_path, capsys):
    with pytest.raises(ValueError, match="overlap"):
        build(houses=10, seed=999_995)
    out = tmp_path / "prior.json"
    assert build_main(["--houses", "2", "--seed", "2000000000", "--out", str(out)]) == 0
    matrix, meta = load_prior(out)
    assert meta["seeds"] == [2_000_000_000, 2_000_000_001] and meta["num_houses"] == 2
    assert matrix.shape == (C, C) and "wrote" in capsys.readouterr().out


def test_importing_reasoning_leaves_jax_out():
    code = "import sys, perception.reasoning; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_names_resolve():
    import perception.reasoning as R

    assert all(getattr(R, name) is not None for name in R.__all__)
    for name in ("cooccurrence", "uniform", "chat"):  # embedding: test_reasoning_embedding
        r = make_reasoner(name)
        assert isinstance(r, R.Reasoner) and r.name == name and r.description
