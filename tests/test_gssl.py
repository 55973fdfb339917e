"""The GSSL: association, confirmation, voting, fusion, capacity, setters, export and its JSON."""
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import jax.dlpack
import numpy as np
import pytest
import torch

from eval.world.scenes.vocabulary import CATEGORIES, category_id
from perception import gssl as G
from perception.gssl_json import SECTORS, gssl_json, parse_id, position_phrase
from perception.instances import DetectionBoxes, detection_boxes
from perception.obb import iou_3d, pack_boxes
from perception.types import OBJECT, TARGET, Detections

CHAIR, SOFA, TABLE, DESK, CABINET = (category_id(n) for n in
                                     ("chair", "sofa", "table", "desk", "cabinet"))
C = len(CATEGORIES)
KINDS = G.goal_kinds([[CHAIR]], [[SOFA]], C)  # one episode looking for a chair, sofa a sub-target


def det(center, size=(0.6, 0.5, 0.9), yaw=0.0, category=TABLE, group=OBJECT, score=1.0,
        pixels=100):
    """One detection's fields."""
    return dict(center=center, size=size, yaw=yaw, category=category, group=group, score=score,
                pixels=pixels)


def make_boxes(frames, slots=4):
    """DetectionBoxes [B, T, slots + 1] from ``frames[b][t]``, a list of ``det`` dicts."""
    b, t = len(frames), len(frames[0])
    out = dict(center=torch.zeros(b, t, slots + 1, 3), size=torch.zeros(b, t, slots + 1, 3),
               yaw=torch.zeros(b, t, slots + 1),
               category=torch.zeros(b, t, slots + 1, dtype=torch.long),
               group=torch.zeros(b, t, slots + 1, dtype=torch.long),
               score=torch.zeros(b, t, slots + 1),
               pixels=torch.zeros(b, t, slots + 1, dtype=torch.long),
               valid=torch.zeros(b, t, slots + 1, dtype=torch.bool))
    for i, episode in enumerate(frames):
        for j, frame in enumerate(episode):
            for k, d in enumerate(frame, start=1):
                for name, value in d.items():
                    out[name][i, j, k] = torch.as_tensor(value)
                out["valid"][i, j, k] = True
    return DetectionBoxes(**out)


def run(frames, capacity=8, kinds=KINDS, gssl=None, first_frame=0, **kw):
    """The GSSL after the detections of ``frames`` (frame ids from ``first_frame``)."""
    boxes = make_boxes(frames)
    b, t = boxes.valid.shape[:2]
    ids = torch.arange(first_frame, first_frame + t).expand(b, t)
    return G.update(G.empty(b, capacity, C) if gssl is None else gssl, boxes, ids, kinds, **kw)


def jitter(rng, center, scale=0.03):
    return tuple(np.asarray(center) + rng.normal(0, scale, 3))


def test_seen_in_three_frames_is_one_confirmed_entity():
    rng = np.random.default_rng(0)
    g = run([[[det(jitter(rng, (2.0, 1.0, 0.45)), category=CHAIR, group=TARGET)]
              for _ in range(3)]])
    assert int(g.count[0]) == 1 and int(g.frames_seen[0, 0]) == 3
    assert bool(G.confirmed(g)[0, 0]) and int(g.label[0, 0]) == CHAIR
    assert int(g.kind[0, 0]) == G.MAIN and int(g.group[0, 0]) == TARGET
    ents = G.to_entities(g, 4)
    assert ents.valid.tolist() == [[True, False, False, False]]
    np.testing.assert_allclose(np.asarray(ents.center[0, 0]), [2.0, 1.0], atol=0.1)
    np.testing.assert_allclose(np.asarray(ents.extent[0, 0]), [0.6, 0.5], atol=1e-5)


def test_seen_in_two_frames_is_not_exported():
    g = run([[[det((2.0, 1.0, 0.45))], [det((2.0, 1.0, 0.45))]]])
    assert int(g.count[0]) == 1 and not G.confirmed(g).any()
    assert not np.asarray(G.to_entities(g, 4).valid).any()
    assert gssl_json(g, 0, (0.0, 0.0, 0.0), CATEGORIES) == []


def test_a_frame_reprocessed_in_the_next_stage_counts_once():
    d = det((2.0, 1.0, 0.45))
    g = run([[[d], [d]]], first_frame=0)  # frames 0, 1
    g = run([[[d], [d]]], gssl=g, first_frame=1)  # frames 1 (again), 2
    assert int(g.frames_seen[0, 0]) == 3 and int(g.votes[0, 0].sum()) == 4


def test_nearby_entities_of_other_groups_or_kinds_never_merge():
    same = (2.0, 1.0, 0.45)
    frame = [det(same, category=CHAIR, group=TARGET), det(same, category=CHAIR, group=OBJECT),
             det(same, category=SOFA, group=TARGET), det(same, category=TABLE, group=OBJECT)]
    g = run([[frame] * 3])
    assert int(g.count[0]) == 4 and G.confirmed(g)[0, :4].all()
    assert g.kind[0, :4].tolist() == [G.MAIN, G.MAIN, G.SUB, G.NODE]
    assert g.group[0, :4].tolist() == [TARGET, OBJECT, TARGET, OBJECT]
    assert g.label[0, :4].tolist() == [CHAIR, CHAIR, SOFA, TABLE]


def test_label_is_the_majority_vote_over_noisy_labels():
    labels = [TABLE, DESK, TABLE, DESK, TABLE, CABINET]
    g = run([[[det((1.0, 1.0, 0.4), category=c)] for c in labels]])
    assert int(g.count[0]) == 1 and int(g.label[0, 0]) == TABLE
    assert int(g.votes[0, 0, TABLE]) == 3 and int(g.votes[0, 0, DESK]) == 2


def test_separate_objects_of_one_kind_stay_apart():
    g = run([[[det((1.0, 1.0, 0.4)), det((1.7, 1.0, 0.4))]] * 3])  # 0.1 m gap
    assert int(g.count[0]) == 2 and G.confirmed(g)[0, :2].all()


def test_fusion_is_the_weighted_mean():
    dets = [det((1.0, 2.0, 0.40), (1.0, 0.5, 0.8), 0.10, score=0.9, pixels=100),
            # the same box turned a quarter: sides swapped, must fuse as yaw 0.20
            det((1.1, 2.1, 0.50), (0.7, 1.2, 1.0), 0.20 - math.pi / 2, score=0.5, pixels=300),
            det((0.9, 1.9, 0.45), (0.9, 0.6, 0.9), 0.05, score=1.0, pixels=50)]
    g = run([[[d] for d in dets]])
    assert int(g.count[0]) == 1
    w = np.array([90.0, 150.0, 50.0])
    mean = lambda rows: (w[:, None] * np.array(rows)).sum(0) / w.sum()  # noqa: E731
    np.testing.assert_allclose(g.center[0, 0].numpy(),
                               mean([d["center"] for d in dets]), atol=1e-6)
    np.testing.assert_allclose(g.size[0, 0].numpy(),
                               mean([(1.0, 0.5, 0.8), (1.2, 0.7, 1.0), (0.9, 0.6, 0.9)]),
                               atol=1e-6)
    assert float(g.yaw[0, 0]) == pytest.approx(float(mean([[0.10], [0.20], [0.05]])[0]),
                                               abs=1e-6)
    assert float(g.weight[0, 0]) == pytest.approx(w.sum())


def test_yaw_fuses_across_the_quarter_turn_wrap():
    # physically yaw 0.75 and 0.85 (sides 1.0 along, 0.6 across); 0.85 is stored as 0.85 - pi/2
    a = det((0.0, 0.0, 0.5), (1.0, 0.6, 1.0), 0.75)
    b = det((0.0, 0.0, 0.5), (0.6, 1.0, 1.0), 0.85 - math.pi / 2)
    g = run([[[a], [b]]])
    assert int(g.count[0]) == 1
    fused = pack_boxes(g.center[0, 0], g.size[0, 0], g.yaw[0, 0])
    want = torch.tensor([0.0, 0.0, 0.5, 1.0, 0.6, 1.0, 0.80])
    assert float(iou_3d(fused, want)) == pytest.approx(1.0, abs=1e-5)
    assert -math.pi / 4 <= float(g.yaw[0, 0]) < math.pi / 4


def test_capacity_overflow_is_counted():
    frame = [det((2.0 * i, 0.0, 0.4)) for i in range(4)]
    g = run([[frame, frame]], capacity=3)
    assert int(g.count[0]) == 3 and int(g.dropped[0]) == 2
    assert g.frames_seen[0].tolist() == [2, 2, 2]


def test_suppressed_entities_absorb_detections_and_export_low():
    d = det((2.0, 1.0, 0.45), category=CHAIR, group=TARGET)
    g = run([[[d]] * 3])
    g = G.set_scores(G.suppress(g, torch.tensor([[True] + [False] * 7])),
                     torch.full((1, 8), 0.9), torch.ones(1, 8, dtype=torch.bool))
    g = run([[[d]] * 2], gssl=g, first_frame=3)
    assert int(g.count[0]) == 1 and int(g.frames_seen[0, 0]) == 5 and bool(g.suppressed[0, 0])
    ents = G.to_entities(g, 2, suppressed_score=0.05)
    assert np.asarray(ents.valid).tolist() == [[True, False]]
    assert float(ents.score[0, 0]) == pytest.approx(0.05)
    (record,) = gssl_json(g, 0, (0.0, 0.0, 0.0), CATEGORIES)
    assert record["cls_type"] == "rejected" and record["exploration_score"] == 0.0


def test_explored_and_score_setters():
    g = run([[[det((1.0, 0.0, 0.4)), det((3.0, 0.0, 0.4))]] * 3])
    mask = torch.tensor([[True, False, True] + [False] * 5])  # slot 2 is empty: ignored
    g = G.mark_explored(g, mask)
    g = G.set_scores(g, torch.full((1, 8), 0.7), mask)
    assert g.explored[0, :3].tolist() == [True, False, False]
    assert float(g.score[0, 0]) == pytest.approx(0.7) and g.score[0, 1:].isnan().all()
    ents = G.to_entities(g, 3, unscored=0.25)
    np.testing.assert_allclose(np.asarray(ents.score[0]), [0.7, 0.25, 0.0])
    assert np.asarray(ents.explored[0]).tolist() == [True, False, False]


def _random_stream(rng, frames=5):
    """An episode's detections: three objects, each missed at random, jittered, labels noisy."""
    objects = [(rng.uniform(-4, 4, 2), rng.choice([CHAIR, SOFA, TABLE, DESK])) for _ in range(3)]
    stream = []
    for _ in range(frames):
        frame = []
        for xy, category in objects:
            if rng.random() < 0.8:
                noisy = category if rng.random() < 0.8 else CABINET
                group = TARGET if noisy in (CHAIR, SOFA) else OBJECT
                frame.append(det(jitter(rng, (*xy, 0.4), 0.05), category=noisy, group=group,
                                 yaw=rng.uniform(-0.3, 0.3), score=rng.uniform(0.3, 1),
                                 pixels=int(rng.integers(20, 400))))
        stream.append(frame)
    return stream


def test_batch_equals_a_loop_over_episodes():
    rng = np.random.default_rng(5)
    streams = [_random_stream(rng) for _ in range(3)]
    kinds = G.goal_kinds([[CHAIR], [SOFA], [TABLE]], [[SOFA], [], [DESK, CHAIR]], C)
    together = run(streams, kinds=kinds)
    for i, stream in enumerate(streams):
        alone = run([stream], kinds=kinds[i:i + 1])
        for field in dataclasses.fields(G.GSSL):
            a, b = getattr(together, field.name)[i], getattr(alone, field.name)[0]
            torch.testing.assert_close(a, b, equal_nan=True, msg=field.name)


def test_to_entities_shares_buffers_with_torch(monkeypatch):
    handed = []
    original = jax.dlpack.from_dlpack

    def spy(tensor):
        array = original(tensor)
        handed.append((tensor, array))
        return array

    monkeypatch.setattr(jax.dlpack, "from_dlpack", spy)
    g = run([[[det((1.0, 2.0, 0.4)), det((4.0, -1.0, 0.4), (1.0, 2.0, 0.5))]] * 3])
    ents = G.to_entities(g, 5)
    assert len(handed) == 5
    for tensor, array in handed:
        assert tensor.is_contiguous() and array.unsafe_buffer_pointer() == tensor.data_ptr()
    np.testing.assert_array_equal(np.asarray(ents.center[0, :2]), g.center[0, :2, :2].numpy())
    np.testing.assert_array_equal(np.asarray(ents.extent[0, :2]), g.size[0, :2, :2].numpy())
    assert ents.center.shape == (1, 5, 2) and ents.center.dtype == np.float32
    assert np.asarray(G.to_entities(g, 12).valid).tolist() == [[True, True] + [False] * 10]
    t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    assert original(t).unsafe_buffer_pointer() == t.data_ptr()


def test_greedy_match_takes_the_best_pair_first():
    iou = torch.tensor([[[0.5, 0.4], [0.6, 0.0], [0.05, 0.3]]])
    # row 1 takes column 0 (0.6), then row 0 column 1 (0.4 beats row 2's 0.3)
    assert G.greedy_match(iou, 0.1).tolist() == [[1, 0, -1]]
    assert G.greedy_match(iou, 0.55).tolist() == [[-1, 0, -1]]


def _greedy_reference(iou, threshold):
    """The highest-first scan, one pair at a time (ties: the first in the flattened matrix)."""
    b, d, n = iou.shape
    free = torch.where(iou > threshold, iou, -1.0)
    match = torch.full((b, d), -1, dtype=torch.long)
    for _ in range(min(d, n)):
        best, flat = free.reshape(b, -1).max(1)
        for r in torch.nonzero(best > threshold)[:, 0].tolist():
            i, j = divmod(int(flat[r]), n)
            match[r, i] = j
            free[r, i, :] = -1.0
            free[r, :, j] = -1.0
    return match


def test_greedy_match_equals_the_highest_first_scan():
    """By rounds of mutual best pairs, the scan's matching, ties included; the frame loop's
    scan over the listed pairs of a sparse matrix too."""
    gen = torch.Generator().manual_seed(7)
    for trial in range(300):
        d, n = (int(x) for x in torch.randint(1, 9, (2,), generator=gen))
        iou = torch.randint(0, 6, (3, d, n), generator=gen).float() / 5  # many ties
        iou = iou * (torch.rand(3, d, n, generator=gen) < 0.7)
        if trial % 2:
            iou = iou + 0.01 * torch.rand(3, d, n, generator=gen)
        for threshold in (0.1, 0.45):
            want = _greedy_reference(iou, threshold)
            assert torch.equal(G.greedy_match(iou, threshold), want), (trial, threshold)
            pairs = np.nonzero(iou.numpy())
            got = G._greedy_match_pairs(*pairs, iou.numpy()[pairs], threshold, iou.shape)
            assert np.array_equal(got, want.numpy()), (trial, threshold)


def _rendered_stage():
    """Three rendered views of a room with a cabinet and a chair, back-projected to world points,
    with the renderer's instances as the detections (chair: the target; cabinet: an object)."""
    import jax.numpy as jnp

    from eval.world.scenes import Room, Scene, SceneObject, Wall
    from eval.world.scenes.vocabulary import FLOOR
    from eval.world.sim.render import CameraConfig, render_batch
    from eval.world.sim.scene_arrays import stack_scenes

    room = Room(0, "office", np.array([[0, 0], [4, 0], [4, 3], [0, 3.0]]))
    walls = [Wall((0, 0), (4, 0)), Wall((4, 0), (4, 3)), Wall((4, 3), (0, 3)), Wall((0, 3), (0, 0))]
    objects = [SceneObject("cabinet", (3.0, 1.5, 0.25), (0.4, 0.6, 0.5)),
               SceneObject("chair", (3.0, 0.7, 0.3), (0.4, 0.4, 0.6))]
    arrays = stack_scenes([Scene.build("room", [room], walls, [], objects)])
    poses = np.array([[1.0, 1.5, 0.0], [1.2, 1.3, 0.1], [1.0, 1.8, -0.15]], np.float32)
    # 3 m of depth reach the objects and keep the ray walks (and the compile) short
    camera = CameraConfig(max_depth=3.0)
    obs = render_batch(arrays, jnp.zeros(3, jnp.int32), jnp.asarray(poses), camera)
    depth, K, pose = (torch.tensor(np.asarray(a), dtype=torch.float64)
                      for a in (obs.depth, obs.K, obs.camera_pose))
    h, w = depth.shape[1:]
    f64 = dict(dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(h, **f64), torch.arange(w, **f64), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], -1)  # [h, w, 3]
    rays = torch.einsum("tij,hwj->thwi", torch.linalg.inv(K), pixels) * depth[..., None]
    world = torch.einsum("tij,thwj->thwi", pose[:, :3, :3], rays) + pose[:, None, None, :3, 3]
    instance = torch.tensor(np.asarray(obs.instance), dtype=torch.long)
    category = torch.tensor(np.asarray(obs.category), dtype=torch.long)
    ids = [int(category[instance == i][0]) for i in (1, 2)]
    assert ids == [CABINET, CHAIR]
    dets = Detections(segment=instance[None], category=torch.tensor([0, *ids]).expand(1, 3, 3),
                      group=torch.tensor([0, OBJECT, TARGET]).expand(1, 3, 3),
                      score=torch.tensor([0.0, 0.8, 0.9]).expand(1, 3, 3),
                      floor=(category == FLOOR)[None])
    return world[None].float(), (depth > 0)[None], dets, objects


def test_rendered_views_to_confirmed_entities():
    """Pixels to entities: each object of a rendered room, seen in three frames, is one confirmed
    entity whose box is the object's."""
    points, valid, dets, objects = _rendered_stage()
    boxes = detection_boxes(points, valid, dets)
    assert boxes.valid[0, :, 1:].all()
    g = G.update(G.empty(1, 4, C), boxes, torch.arange(3)[None], KINDS)
    assert int(g.count[0]) == 2 and G.confirmed(g)[0, :2].all()
    assert g.label[0, :2].tolist() == [CABINET, CHAIR]
    assert g.kind[0, :2].tolist() == [G.NODE, G.MAIN]
    for n, obj in enumerate(objects):
        np.testing.assert_allclose(g.center[0, n].numpy(), obj.center, atol=0.03)
        # a view sees the far edge of a top face only up to its last pixel row: sides run short
        np.testing.assert_allclose(g.size[0, n].numpy(), obj.size, atol=0.05)
        assert abs(float(g.yaw[0, n])) < 0.05  # the chair's square footprint: a weak yaw


@pytest.mark.parametrize("offset, heading, want", [
    ((-2.114, 2.114), 0.0, "to the back-left, 2.99m away"),
    ((-1.18, 0.0), 0.0, "directly behind, 1.18m away"),
    ((0.0, 3.04), math.pi, "to the right, 3.04m away"),  # facing -x, +y is on the right
    ((0.0, 2.0), math.pi / 2, "directly in front, 2.00m away"),
    ((1.0, -1.0), 0.0, "to the front-right, 1.41m away"),
    ((1.0, 0.0), math.pi / 2, "to the right, 1.00m away"),
    ((-1.0, -1.0), 0.0, "to the back-right, 1.41m away"),
    ((1.0, 1.0), 0.0, "to the front-left, 1.41m away"),
    ((0.0, 1.5), 0.0, "to the left, 1.50m away"),
    ((0.3, 0.05), 0.0, "directly in front, 0.30m away"),  # 9.5 degrees off the heading
])
def test_position_phrases(offset, heading, want):
    assert position_phrase(*offset, heading) == want


def test_every_sector_at_its_centre_for_any_heading():
    for heading in (-2.0, 0.0, 1.0, 3.0):
        for k, phrase in enumerate(SECTORS):
            bearing = heading + k * math.pi / 4
            got = position_phrase(2 * math.cos(bearing), 2 * math.sin(bearing), heading)
            assert got == f"{phrase}, 2.00m away"


def test_json_records_match_the_paper_figure():
    rng = np.random.default_rng(7)
    frames = [[det(jitter(rng, (-2.114, 2.114, 0.5), 0.001), category=CABINET),
               det((5.0, 0.0, 0.4), category=SOFA, group=TARGET)] for _ in range(3)]
    g = run([frames])
    g = G.set_scores(g, torch.tensor([[0.4] + [math.nan] * 7]), torch.ones(1, 8, dtype=torch.bool))
    g = G.mark_explored(g, torch.tensor([[False, True] + [False] * 6]))
    records = gssl_json(g, 0, (0.0, 0.0, 0.0), CATEGORIES)
    assert records == [
        {"id": "node_0", "caption": "cabinet", "position": "to the back-left, 2.99m away",
         "explore": False, "exploration_score": 0.4, "cls_type": "node"},
        {"id": "sub_1", "caption": "sofa", "position": "directly in front, 5.00m away",
         "explore": True, "exploration_score": None, "cls_type": "sub"},
    ]
    assert json.loads(json.dumps(records)) == records
    assert [parse_id(r["id"]) for r in records] == [0, 1]
    with pytest.raises(ValueError, match="not a GSSL id"):
        parse_id("shelf_8")


def test_perception_imports_no_jax_until_the_export():
    code = ("import sys, perception.obb, perception.instances, perception.gssl, "
            "perception.gssl_json; assert 'jax' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


def test_prune_frees_stale_candidates_and_keeps_the_rest_in_order():
    g = G.empty(2, 5)
    valid = torch.tensor([[True, True, True, False, False], [True, True, False, False, False]])
    seen = torch.tensor([[3, 1, 1, 0, 0], [1, 5, 0, 0, 0]], dtype=torch.int32)
    last = torch.tensor([[2, 3, 40, -1, -1], [45, 1, -1, -1, -1]])
    centre = torch.arange(30, dtype=torch.float32).reshape(2, 5, 3)
    g = dataclasses.replace(g, valid=valid, frames_seen=seen, last_frame=last, center=centre,
                            count=torch.tensor([3, 2]))
    pruned, new_slot = G.prune(g, torch.tensor([50, 50]), max_age=30)
    # episode 0: slot 0 confirmed (kept), slot 1 stale (freed), slot 2 recent (kept)
    assert new_slot[0].tolist() == [0, -1, 1, -1, -1]
    assert pruned.valid[0].tolist() == [True, True, False, False, False]
    assert torch.equal(pruned.center[0, :2], centre[0, [0, 2]])
    assert pruned.count.tolist() == [2, 2] and pruned.last_frame[0, 2].item() == -1
    assert (pruned.center[0, 2:] == 0).all()  # freed slots start clean
    # episode 1: both kept (a recent candidate and a confirmed entity)
    assert new_slot[1].tolist() == [0, 1, -1, -1, -1]
