"""The MVP-Nav agent: its map reads, and its mode transitions on a real (procedural) house."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from eval.agent import AgentSettings, BatchAgent, EpisodeJob
from eval.agent.batch_agent import JUDGE, NAVIGATE, SCAN
from eval.agent.mapping import approach_point, box_distance, frontier_sectors, target_gap
from eval.world.episodes import sample_episodes
from eval.world.scenes.procedural import generate_house
from eval.run.scheduler import episode_seed
from perception import gssl as G
from perception.backends import make_backends
from perception.occupancy import inflate
from perception.reasoning import DIRECTION_OFFSETS, SimulatedJudge, make_reasoner


def test_frontier_sectors_count_frontier_by_direction():
    obstacle = np.zeros((40, 40), bool)
    unknown = np.ones((40, 40), bool)
    unknown[15:25, 15:25] = False  # a known square around the agent
    unknown[15:25, 25:35] = False  # and a known strip to its +x side, ending at x = 1.75 m
    pose = np.array([1.0, 1.0, 0.0])  # facing +x
    mass = frontier_sectors(obstacle, unknown, pose, np.asarray(DIRECTION_OFFSETS), 0.05)
    assert mass.shape == (3,)
    # the far end of the strip lies ahead: "front" sees the most frontier
    assert mass[1] > mass[0] and mass[1] > mass[2]
    # nothing known: no frontier anywhere
    assert frontier_sectors(obstacle, np.ones_like(unknown), pose,
                            np.asarray(DIRECTION_OFFSETS), 0.05).sum() == 0


def test_box_distance_and_approach_point():
    center, size = np.array([2.0, 2.0]), np.array([1.0, 0.5])
    assert box_distance(np.array([2.2, 2.1]), center, size, 0.0) == 0.0
    assert box_distance(np.array([3.0, 2.0]), center, size, 0.0) == pytest.approx(0.5)
    # turned by 90 degrees the long side runs along y
    assert box_distance(np.array([2.0, 3.0]), center, size, math.pi / 2) == pytest.approx(0.5)
    obstacle = np.zeros((80, 80), bool)
    obstacle[30:50, 20:60] = True  # the box itself, and more
    agent = np.array([0.5, 2.0])
    nothing_seen = np.zeros_like(obstacle)
    point = approach_point(obstacle, nothing_seen, agent, center, size, 0.0, 0.5, 0.05)
    assert point is not None and not obstacle[int(point[1] / 0.05), int(point[0] / 0.05)]
    assert box_distance(point, center, size, 0.0) <= 0.5 + 1e-6
    assert point[0] < center[0]  # on the agent's side
    assert approach_point(np.ones((80, 80), bool), nothing_seen, agent, center, size, 0.0, 0.5,
                          0.05) is None
    # a box that overhangs what was seen: only its seen surface (cells x in [2.0, 2.5)) counts
    seen = np.zeros_like(obstacle)
    seen[36:44, 40:50] = True
    assert target_gap(seen, agent, center, size, 0.0, 0.05) == pytest.approx(1.525, abs=0.03)
    assert target_gap(nothing_seen, agent, center, size, 0.0, 0.05) == pytest.approx(1.0)
    inflated = np.zeros_like(obstacle)
    inflated[32:48, 36:54] = True  # the seen surface grown by the agent's radius
    point = approach_point(inflated, seen, agent, center, size, 0.0, 0.5, 0.05)
    assert point is not None and 1.45 <= point[0] < 1.8


@pytest.fixture(scope="module")
def house():
    scene = generate_house(0)
    return scene, None


def _sofa_episode(scene):
    episodes = sample_episodes(scene, 4, seed=0)
    return next(e for e in episodes if e.object_category == "sofa")


def _agent(house, settings=AgentSettings(), batch_size=1, perception="oracle", reasoner=None):
    """A ``BatchAgent`` on ``house`` with ``perception`` backends and the co-occurrence prior."""
    geometry, segmentation = make_backends({"geometry": perception, "segmentation": perception})
    return BatchAgent(settings, geometry, segmentation, reasoner or make_reasoner("cooccurrence"),
                      batch_size)


def _run(house, judge_accuracy, max_steps):
    """One oracle-perception episode; returns the agent, the phases and modes it went through."""
    scene, _ = house
    agent = _agent(house, reasoner=make_reasoner(
        "cooccurrence", judge=SimulatedJudge(accuracy=judge_accuracy)))
    ep = _sofa_episode(scene)
    key = f"{ep.scene_id}/{ep.episode_id}"
    agent.start(0, EpisodeJob(key, ep, scene, episode_seed(0, key)))
    seen, outcomes = [], []
    for _ in range(max_steps):
        s = agent.slots[0]
        seen.append((s.phase, s.mode))
        outcomes = agent.step()
        if outcomes or (judge_accuracy == 0.0 and s.judge_attempts):
            break
    return agent, seen, outcomes


def test_agent_scans_explores_finds_judges_and_stops(house):
    agent, seen, outcomes = _run(house, judge_accuracy=1.0, max_steps=500)
    phases = [p for p, _ in seen]
    turns = AgentSettings().turns_per_scan
    assert phases[:turns] == [SCAN] * turns and phases[turns] == NAVIGATE
    assert (NAVIGATE, "find") in seen and JUDGE in phases
    assert phases.index(JUDGE) > phases.index(NAVIGATE)
    (outcome,) = outcomes
    r = outcome.record
    assert r["stop_reason"] == "stop" and r["success"] == 1.0 and r["judge_attempts"] >= 1
    assert 0 < r["spl"] <= 1 and r["num_steps"] == len(seen)
    assert outcome.trajectory.shape == (r["num_steps"] + 1, 2)
    assert agent.slots[0] is None  # the slot is free for the next episode


def test_rejected_target_is_suppressed_and_exploration_resumes(house):
    # a judge that always errs rejects the true sofa: the entity is flagged, the mode is explore
    agent, seen, outcomes = _run(house, judge_accuracy=0.0, max_steps=500)
    assert not outcomes
    s = agent.slots[0]
    assert s.judge_attempts == 1 and s.mode == "explore" and s.target == -1
    gssl = agent.perception.gssl
    assert bool(gssl.suppressed[0].any())
    suppressed = gssl.suppressed[0].nonzero().flatten()
    assert (gssl.label[0, suppressed] == torch.tensor(s.main[0])).all()


def test_an_unfinished_explore_stage_keeps_its_goal_while_it_is_worth_it(house):
    agent = _agent(house)
    ep = _sofa_episode(house[0])
    agent.start(0, EpisodeJob("k", ep, house[0], 1))
    s = agent.slots[0]
    agent.goal[0] = (2.0, 3.0)  # map frame: cell (60, 40)
    agent.unknown[0] = False
    agent.unknown[0, 70, 40] = True  # unknown 0.5 m from g_mid
    s.unfinished = True
    assert agent._keeps_goal(0, s)
    s.kept = AgentSettings().keep_goal_stages  # kept often enough
    assert not agent._keeps_goal(0, s)
    s.kept = 0
    agent.obstacle[0, 60, 40] = True  # g_mid turned out to be an obstacle
    assert not agent._keeps_goal(0, s)
    agent.obstacle[0, 60, 40] = False
    agent.unknown[0, 70, 40], agent.unknown[0, 90, 40] = False, True  # 1.5 m: nothing to see
    assert not agent._keeps_goal(0, s)
    agent.unknown[0, 70, 40] = True
    s.unfinished = False  # the stage ended at g_mid, or near it
    assert not agent._keeps_goal(0, s)


def test_the_judge_looks_at_the_latest_frames(house):
    # a wall-mounted goal leaves the view as the agent closes in: the judge sees the approach too
    agent = _agent(house, AgentSettings(judge_frames=4))
    agent.start(0, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    s = agent.slots[0]
    assert agent._judge_frames(0) == (None, None) and agent._evidence(s, None) == 0.0
    h, w = agent.camera.height, agent.camera.width
    goal_px = [0.5, 0.0, 0.03, 0.0, 0.0, 0.0]  # fraction of goal pixels per frame, oldest first
    for k, share in enumerate(goal_px):
        category = torch.zeros(1, h, w, dtype=torch.int32)
        category.view(-1)[:int(share * h * w)] = s.main[0]
        agent.buffer.add(torch.full((1, h, w, 3), k, dtype=torch.uint8), torch.eye(4)[None],
                         depth=torch.ones(1, h, w), category=category,
                         instance=torch.zeros(1, h, w, dtype=torch.int32), K=torch.eye(3)[None])
    rgb, category = agent._judge_frames(0)
    assert rgb.shape == (4, h, w, 3) and rgb[:, 0, 0, 0].tolist() == [2, 3, 4, 5]
    # the best of the last four frames; the 50 % frame is too old
    assert agent._evidence(s, category) == pytest.approx(0.03, abs=1.0 / (h * w))


def test_a_slots_perception_does_not_depend_on_the_slots_beside_it(house):
    # stages of different lengths processed together were padded to the longest, and the scale
    # fit's sums over padded frames rounded differently from the stage alone
    episodes = sample_episodes(house[0], 4, seed=0)

    def job(k):
        ep = episodes[k]
        return EpisodeJob(f"{ep.scene_id}/{ep.episode_id}", ep, house[0], 100 + k)

    pair = _agent(house, batch_size=2, perception="simulated")
    alone = _agent(house, perception="simulated")
    pair.start(1, job(1))
    for _ in range(7):
        pair.step()
    pair.start(0, job(0))
    alone.start(0, job(0))
    for _ in range(5):
        pair.step()
        alone.step()
    assert pair.buffer.count.tolist() == [5, 12]
    pair._perceive([0, 1])
    alone._perceive([0])
    for a, b in [(pair.perception.occupancy.floor[0], alone.perception.occupancy.floor[0]),
                 (pair.perception.occupancy.obstacle[0], alone.perception.occupancy.obstacle[0]),
                 (pair.perception.gssl.center[0], alone.perception.gssl.center[0])]:
        assert torch.equal(a, b)


@pytest.mark.parametrize("memory", [True, False])
def test_entities_from_an_earlier_stage_are_the_explored_ones(house, memory):
    # the paper's eta: 1 for an entity new in this stage, 0.5 once detected in an earlier one
    agent = _agent(house, AgentSettings(exploration_memory=memory))
    agent.start(0, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    for _ in range(AgentSettings().turns_per_scan):
        agent.step()
    agent._perceive([0])  # the opening scan: everything is new
    gssl = agent.perception.gssl
    first = int(gssl.valid[0].sum())
    assert first > 0 and not bool(gssl.explored[0].any())
    for _ in range(4):
        agent.step()
    agent._perceive([0])
    gssl = agent.perception.gssl
    explored = int((gssl.explored[0] & gssl.valid[0]).sum())
    if memory:
        assert 0 < explored <= first
    else:
        assert explored == 0


@pytest.mark.parametrize("door,collided", [(0.3, False), (0.3, True), (0.0, False)])
def test_a_stage_cut_off_by_the_inflation_plans_on_the_uninflated_map(house, door, collided):
    # a wall across the map at x = 3 m with a 0.3 m door: the agent's radius inflation closes the
    # door, so the field to a g_mid beyond it misses the agent; without the inflation it passes,
    # and a collision marked in the door is dropped too. A wall without a door stays cut off
    # either way, and the inflated map is kept.
    agent = _agent(house)
    agent.start(0, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    H, W = agent.shape
    c = agent.cell
    occupied = np.zeros((H, W), bool)
    occupied[:, int(3.0 / c)] = True
    occupied[40:40 + int(round(door / c)), int(3.0 / c)] = False
    inflated = inflate(torch.from_numpy(occupied)[None], 0.18, c)[0].numpy()
    agent.occupied[0], agent.obstacle[0], agent.unknown[0] = occupied, inflated, False
    agent.collision[0, 38:50, int(3.0 / c) - 2:int(3.0 / c) + 3] = collided
    y = (40 + 3) * c
    pose = np.array([[2.0, y, 0.0]], np.float32)
    goal = np.array([[4.0, y]], np.float32)
    args = (G.to_entities(agent.perception.gssl, 8), pose, np.zeros(1, np.float32),
            np.zeros(1, np.float32), goal, np.ones(1, bool))
    goals, has_goal, fields = agent.planner.stage(agent.obstacle[[0]], agent.unknown[[0]], *args,
                                                  agent._rows_params([0]))
    assert not agent._reaches(fields[0], pose[0])
    agent._uninflated_where_cut_off([0], *args, goals, has_goal, fields)
    assert agent._reaches(fields[0], pose[0]) == (door > 0)
    np.testing.assert_array_equal(agent.obstacle[0], occupied if door > 0 else inflated)
    np.testing.assert_allclose(goals[0], goal[0], atol=c)


@pytest.mark.parametrize("blocked_steps", [2, 0])
def test_a_blocked_local_plan_ends_the_stage(house, blocked_steps):
    # steps whose local solve cannot reach the projected target end the stage after
    # blocked_steps of them (the global field predates what blocked it); 0 never does
    agent = _agent(house, AgentSettings(blocked_steps=blocked_steps))
    agent.start(0, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    plan = agent.planner.step
    agent.planner.step = lambda *a: plan(*a)._replace(local_reachable=np.zeros(1, bool))
    s = agent.slots[0]
    while s.phase != NAVIGATE or s.needs_stage:
        agent.step()
    lengths = []
    for _ in range(6):
        agent.step()
        lengths.append(s.stage_steps)
    assert max(lengths) <= 2 if blocked_steps else max(lengths) >= 4, lengths


def test_a_collision_that_closes_g_mid_ends_the_stage(house):
    agent = _agent(house)
    agent.start(0, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    s = agent.slots[0]
    while s.phase != NAVIGATE or s.needs_stage:
        agent.step()
    pose = agent._local(np.asarray(agent.sim.pose, np.float32))[0]
    ahead = pose[:2] + 0.3 * np.array([math.cos(pose[2]), math.sin(pose[2])])
    for goal, ends in ((ahead, True), (pose[:2] - 2.0 * (ahead - pose[:2]), False)):
        agent.goal[0], s.needs_stage, s.stage_steps = goal, False, 0
        agent.collision[0] = agent.obstacle[0] = False
        agent.sim.collided[0] = True  # the last forward step was refused
        agent._after_step(np.array([1]))
        assert s.needs_stage == ends


def test_a_free_slot_is_not_rendered(house):
    # under lax.map the renderer skips the slots whose episode is over (their frame is blank);
    # a busy slot's frame is the renderer's
    from eval.world.sim import render, stack_scenes
    from mvpnav_jax import resolve_strategy

    agent = _agent(house, batch_size=2)
    agent.start(1, EpisodeJob("k", _sofa_episode(house[0]), house[0], 1))
    agent.step()
    if resolve_strategy() != "vmap":  # under vmap a cond would render anyway
        assert not agent.obs.depth[0].any() and not agent.obs.rgb[0].any()
    frame = render(stack_scenes([house[0]]), 0, np.asarray(agent.sim.pose[1]), agent.camera)
    np.testing.assert_array_equal(agent.obs.depth[1], np.asarray(frame.depth))
    np.testing.assert_array_equal(agent.obs.rgb[1], np.asarray(frame.rgb))


def test_slots_with_their_own_params_give_the_records_of_agents_with_those_params(house):
    # a sweep point's params travel with its job; an eval's are the agent's: both run the same
    # traced kernels, so the records are equal bit for bit, whoever the slot's neighbours are
    from eval.world.protocol import Protocol

    episodes = sample_episodes(house[0], 4, seed=0)[:2]
    base = AgentSettings(protocol=Protocol(max_steps=80))
    other = base.params.replace(sigma_theta=math.radians(5.0), explore_weight=0.0, k_unknown=2.0)

    def job(k, params=None):
        ep = episodes[k]
        return EpisodeJob(f"{ep.scene_id}/{ep.episode_id}", ep, house[0], 7 + k, params)

    pair = _records(_agent(house, base, batch_size=2), [job(0, other), job(1)])
    alone_other = _records(_agent(house, dataclasses.replace(base, params=other)), [job(0)])
    alone_base = _records(_agent(house, base), [job(0)])
    key = job(0).key
    assert pair[key][0] == alone_other[key][0]
    np.testing.assert_array_equal(pair[key][1], alone_other[key][1])
    assert not np.array_equal(alone_base[key][1], alone_other[key][1])  # the params took effect
    # a job may not change a compiled shape
    with pytest.raises(ValueError, match="window_radius"):
        _agent(house, base)._start(0, job(0, base.params.replace(window_radius=2.0)), False)


class _LateAnswers:
    """The co-occurrence prior behind ``submit``, as a server answers: each decision after a
    random delay, and those of the episodes in ``held`` only once ``release`` is set."""

    name, description = "late-prior", "the co-occurrence prior, answered late"

    def __init__(self, held=()):
        import concurrent.futures
        import random
        import threading

        self.prior = make_reasoner("cooccurrence")
        self.pool = concurrent.futures.ThreadPoolExecutor(4)
        self.held, self.release = set(held), threading.Event()
        self.rng = random.Random(0)

    def parse_goal(self, goal):
        return self.prior.parse_goal(goal)

    def verify(self, request):
        return self.prior.verify(request)

    def decide(self, queries):
        return self.prior.decide(queries)

    def submit(self, queries):
        import time

        def answer(query, delay):
            if query.episode_key in self.held:
                self.release.wait()
            time.sleep(delay)
            return self.prior.decide([query])[0]

        return [self.pool.submit(answer, q, self.rng.uniform(0.0, 0.03)) for q in queries]


def _records(agent, jobs):
    """Every job's record (timings left out) and path, ``jobs`` started in slots 0, 1, ..."""
    for slot, j in enumerate(jobs):
        agent.start(slot, j)
    done = {}
    while len(done) < len(jobs):
        done |= {o.job.key: o for o in agent.step()}
    return {k: ({f: v for f, v in o.record.items() if not f.endswith("_s")}, o.trajectory)
            for k, o in done.items()}


def _jobs(house, n):
    return [EpisodeJob(f"{e.scene_id}/{e.episode_id}", e, house[0], 11 + k)
            for k, e in enumerate(sample_episodes(house[0], n, seed=3))]


def test_late_decisions_give_the_records_of_decisions_at_once(house):
    from eval.world.protocol import Protocol

    settings = AgentSettings(protocol=Protocol(max_steps=90))
    jobs = _jobs(house, 3)
    at_once = _records(_agent(house, settings, batch_size=3), jobs)
    late = _records(_agent(house, settings, batch_size=3, reasoner=_LateAnswers()), jobs)
    assert at_once.keys() == late.keys()
    for key in at_once:
        assert late[key][0] == at_once[key][0]
        np.testing.assert_array_equal(late[key][1], at_once[key][1])


def test_a_slot_waiting_for_its_decision_holds_still_while_the_others_step(house):
    from eval.world.protocol import Protocol

    settings = AgentSettings(protocol=Protocol(max_steps=90))
    jobs = _jobs(house, 2)
    reasoner = _LateAnswers(held={jobs[0].key})
    agent = _agent(house, settings, batch_size=2, reasoner=reasoner)
    for slot, j in enumerate(jobs):
        agent.start(slot, j)
    while agent.slots[0].pending is None:
        assert not agent.step()
    waiting_at, other_at = int(agent.sim.num_steps[0]), int(agent.sim.num_steps[1])
    actions = len(agent.slots[0].log.actions)
    for _ in range(6):
        agent.step()
    assert int(agent.sim.num_steps[0]) == waiting_at and agent.slots[0].pending is not None
    assert len(agent.slots[0].log.actions) == actions
    assert agent.slots[1] is None or int(agent.sim.num_steps[1]) == other_at + 6
    reasoner.release.set()
    done = {}
    while len(done) < 2:
        done |= {o.job.key: o for o in agent.step()}
    alone = _records(_agent(house, settings, batch_size=2), jobs)
    for key, outcome in done.items():
        assert {f: v for f, v in outcome.record.items() if not f.endswith("_s")} == alone[key][0]
