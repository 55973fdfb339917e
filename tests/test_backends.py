"""Tests for perception.backends: the simulated foundation model on a rendered stage (oracle
exactness, the hidden similarity, noise, flying pixels, range, misses, confusions, erosion,
determinism), the real-model adapters' conversions with fakes of the real output formats, their
errors without packages or weights, and the registry."""

import dataclasses
import importlib.util
import math
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.world.scenes.procedural import generate_house
from eval.world.scenes.vocabulary import CATEGORIES, FLOOR, category_id
from eval.world.sim import CameraConfig, render_batch, stack_scenes
from perception.backends import (SIMILAR_CATEGORIES, BackendUnavailable, DepthAnything3Geometry,
                                 GeometryBackend, GroundedSAMSegmentation, LightGlueMatcher,
                                 RenderedStage, SegmentationBackend, SimulatedGeometry,
                                 SimulatedPerceptionConfig, SimulatedSegmentation, VGGTGeometry,
                                 make_backends)
from perception.backends.adapters import DEFAULT_OBJECT_PROMPTS, model_input_size
from perception.backends.simulated import depth_edges
from perception.types import FLOOR_GROUP, OBJECT, TARGET, StageFrames

T = 12
CAMERA = CameraConfig(width=96, height=72)  # small: the statistics need frames, not pixels
ORACLE = SimulatedPerceptionConfig.oracle()


def oracle_with(**changes) -> SimulatedPerceptionConfig:
    return dataclasses.replace(ORACLE, **changes)


@pytest.fixture(scope="module")
def rendered():
    """T frames from random navigable poses in a procedural house: an ``Observation`` of [T, ...]."""
    scene = generate_house(3, num_rooms=4)
    rng = np.random.default_rng(0)
    ii, jj = np.nonzero(scene.navigable)
    picks = rng.choice(len(ii), T, replace=False)
    xy = np.asarray(scene.grid.cell_to_world(np.stack([ii[picks], jj[picks]], -1)))
    poses = np.concatenate([xy, rng.uniform(-math.pi, math.pi, (T, 1))], 1).astype(np.float32)
    return render_batch(stack_scenes([scene]), np.zeros(T, np.int32), poses, CAMERA)


@pytest.fixture(scope="module")
def base(rendered) -> RenderedStage:
    """One episode's stage, from the renderer's frames one by one (each a batch of 1)."""
    frames = [type(rendered)(*(a[t:t + 1] for a in rendered)) for t in range(T)]
    return RenderedStage.from_observations(frames, [11], [0])


def test_rendered_stage_from_a_stacked_observation(rendered, base):
    stacked = RenderedStage.from_observations(type(rendered)(*(a[None] for a in rendered)), 11, 0)
    for field in dataclasses.fields(RenderedStage):
        assert torch.equal(getattr(stacked, field.name), getattr(base, field.name))
    assert base.depth.shape == (1, T, CAMERA.height, CAMERA.width)
    assert base.instance.dtype == torch.int64
    frames = base.stage_frames(0.88)
    assert frames.valid.all() and torch.equal(frames.cam_to_world, base.camera_pose)


def episodes(stage: RenderedStage, specs) -> RenderedStage:
    """A stage of episodes ``specs`` = [(frame indices, seed, stage index)] cut from ``stage``'s
    first episode."""
    fields = ("depth", "category", "instance", "rgb", "K", "camera_pose")
    return RenderedStage(**{f: torch.stack([getattr(stage, f)[0, idx] for idx, _, _ in specs])
                            for f in fields},
                         episode_seed=torch.tensor([s for _, s, _ in specs]),
                         stage_index=torch.tensor([k for _, _, k in specs]))


def repeated(base: RenderedStage, n: int) -> RenderedStage:
    """``n`` episodes seeing the same frames with different seeds: many independent draws."""
    return episodes(base, [(list(range(T)), 100 + i, 0) for i in range(n)])


def frames_of(stage: RenderedStage) -> StageFrames:
    return stage.stage_frames(CAMERA.camera_height)


# ------------------------------------------------------------------------------ geometry


def test_oracle_geometry_is_the_renderer(base):
    geometry, _ = make_backends({"geometry": "oracle", "segmentation": "oracle"})
    pred = geometry.predict(frames_of(base), base)
    assert torch.equal(pred.depth, base.depth)
    assert torch.equal(pred.K, base.K)
    assert torch.allclose(pred.cam_to_model, base.camera_pose, atol=1e-6)
    assert "not a model" in geometry.description


@pytest.mark.parametrize("frame", ["random", "first_camera"])
def test_the_hidden_similarity_recovers_the_world(base, frame):
    config = oracle_with(model_frame=frame, scale_range=(0.5, 2.0), translation_std=2.0)
    stage = repeated(base, 3)
    pred = SimulatedGeometry(config).predict(frames_of(stage), stage)
    s = pred.scale.double()
    assert ((s >= 0.5) & (s <= 2.0)).all() and len(set(s.tolist())) == 3
    assert torch.allclose(pred.depth.double() / s[:, None, None, None], stage.depth.double(), rtol=1e-6)
    M = pred.model_from_world.double()
    R = M[:, :3, :3] / s[:, None, None]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3),
                          atol=1e-5)
    # the same pixels back-projected in the model frame land at M x_world
    v, u = 60, 48
    ray = torch.linalg.inv(stage.K[0, 0].double()) @ torch.tensor([u, v, 1.0], dtype=torch.float64)
    point = lambda z: torch.cat([z * ray, torch.ones(1, dtype=torch.float64)])  # noqa: E731
    for b in range(3):
        for t in range(T):
            world = stage.camera_pose[b, t].double() @ point(float(stage.depth[b, t, v, u]))
            model = pred.cam_to_model[b, t].double() @ point(float(pred.depth[b, t, v, u]))
            assert torch.allclose(model, M[b] @ world, atol=1e-3)
        if frame == "first_camera":
            assert torch.allclose(pred.cam_to_model[b, 0], torch.eye(4), atol=1e-5)
        rigid = pred.cam_to_model[b, :, :3, :3].double()
        eye = torch.eye(3, dtype=torch.float64).expand(T, 3, 3)
        assert torch.allclose(rigid @ rigid.transpose(1, 2), eye, atol=1e-5)


def test_noise_grows_with_distance_as_configured(base):
    a, b = 0.02, 0.015
    stage = repeated(base, 4)
    noisy = SimulatedGeometry(oracle_with(noise_base=a, noise_quadratic=b))
    pred = noisy.predict(frames_of(stage), stage)
    z = stage.depth
    valid = z > 0
    residual = (pred.depth - z)[valid]
    z = z[valid]
    stds = []
    for lo, hi in ((0.5, 1.5), (1.5, 3.0), (3.0, 6.0)):
        sel = (z >= lo) & (z < hi)
        assert sel.sum() > 2000
        normalised = residual[sel] / (a + b * z[sel] ** 2)
        assert abs(float(normalised.std()) - 1.0) < 0.05
        assert abs(float(normalised.mean())) < 0.05
        stds.append(float(residual[sel].std()))
    assert stds[0] < stds[1] < stds[2]


def test_flying_pixels_only_at_depth_edges(base):
    stage = repeated(base, 4)
    z = stage.depth
    pred = SimulatedGeometry(oracle_with(flying_pixel_rate=1.0)).predict(frames_of(stage), stage)
    changed = pred.depth != z
    assert changed.any()
    window = torch.nn.functional.unfold(z.reshape(-1, 1, *z.shape[-2:]), 3, padding=1)
    window = window.reshape(*z.shape[:2], 9, *z.shape[-2:])
    hi = window.amax(2)
    lo = torch.where(window > 0, window, math.inf).amin(2)
    # every changed pixel lies between the nearest and farthest depth around it, next to a jump
    moved = pred.depth[changed]
    assert ((moved >= lo[changed] - 1e-6) & (moved <= hi[changed] + 1e-6)).all()
    assert ((hi[changed] - lo[changed]) / lo[changed] > 0.02).all()
    # inside the floor (a plane, however grazing) nothing flies
    floor = (stage.category == FLOOR).float().reshape(-1, 1, *z.shape[-2:])
    inner = torch.nn.functional.avg_pool2d(floor, 3, stride=1, padding=1).reshape(z.shape) > 0.999
    assert not (changed & inner).any()

    rate = 0.3
    pred = SimulatedGeometry(oracle_with(flying_pixel_rate=rate)).predict(frames_of(stage), stage)
    edge, lo_e, hi_e = depth_edges(z, ORACLE.edge_threshold)
    can_fly = edge & (hi_e > lo_e)
    n = int(can_fly.sum())
    flown = float((pred.depth != z)[can_fly].float().mean())
    assert n > 1000 and abs(flown - rate) < 4 * math.sqrt(rate * (1 - rate) / n)
    assert not ((pred.depth != z) & ~edge).any()


def test_max_range_and_dropped_pixels(base):
    stage = repeated(base, 2)
    z = stage.depth
    pred = SimulatedGeometry(oracle_with(max_range=3.0)).predict(frames_of(stage), stage)
    assert torch.equal(pred.depth > 0, (z > 0) & (z <= 3.0))
    rate = 0.2
    pred = SimulatedGeometry(oracle_with(drop_rate=rate)).predict(frames_of(stage), stage)
    n = int((z > 0).sum())
    dropped = float((pred.depth[z > 0] == 0).float().mean())
    assert abs(dropped - rate) < 4 * math.sqrt(rate * (1 - rate) / n)


# ------------------------------------------------------------------------------ masks


def detection_instances(det, stage, b, t):
    """{detection index: (instance ids under its mask, category, group, score)} of one frame."""
    out = {}
    for d in det.segment[b, t].unique().tolist():
        if d:
            ids = stage.instance[b, t][det.segment[b, t] == d].unique().tolist()
            out[d] = (ids, int(det.category[b, t, d]), int(det.group[b, t, d]),
                      float(det.score[b, t, d]))
    return out


def test_oracle_masks_are_the_instance_masks(base):
    _, segmentation = make_backends({"segmentation": "oracle"})
    prompts = [["chair", "table"]]
    det = segmentation.detect(frames_of(base), prompts, base)
    targets = {category_id(n) for n in prompts[0]}
    for t in range(T):
        inst, cat, seg = base.instance[0, t], base.category[0, t], det.segment[0, t]
        assert torch.equal(det.floor[0, t], cat == FLOOR)
        visible = set(inst.unique().tolist()) - {0}
        found = set()
        for d, (ids, c, g, s) in detection_instances(det, base, 0, t).items():
            if g == FLOOR_GROUP:
                assert c == FLOOR and torch.equal(seg == d, cat == FLOOR)
                continue
            assert len(ids) == 1 and torch.equal(seg == d, inst == ids[0])
            assert c == int(cat[inst == ids[0]][0])
            assert g == (TARGET if c in targets else OBJECT) and s == 1.0
            found.add(ids[0])
        assert found == visible
    assert (det.group == TARGET).any()


def instance_table(det, stage):
    """Per frame and instance id [B * T, M]: visible, area (pixels), mean depth, true category,
    and the detection under its pixels (its index, category and group; index 0 for none)."""
    B, T_, h, w = stage.instance.shape
    N, M = B * T_, int(stage.instance.max()) + 1
    key = stage.instance.reshape(N, -1)
    per = lambda values, how: torch.zeros(N, M, dtype=values.dtype).scatter_reduce(  # noqa: E731
        1, key, values.reshape(N, -1), how, include_self=False)
    area = per(torch.ones(N, h * w), "sum")
    index = per(det.segment, "amax")
    table = dict(visible=(area > 0) & (torch.arange(M) > 0), area=area,
                 depth=per(stage.depth, "mean"), true=per(stage.category, "amax"), index=index)
    for field in ("category", "group"):
        table[field] = getattr(det, field).reshape(N, -1).gather(1, index)
    return {k: v[table["visible"]] for k, v in table.items()}


def test_miss_and_confusion_rates_match_the_config(base):
    miss, confusion, n = 0.3, 0.25, 24
    stage = repeated(base, n)
    det = SimulatedSegmentation(oracle_with(miss_rate=miss, confusion_rate=confusion)).detect(
        frames_of(stage), [["bed"]] * n, stage)
    table = instance_table(det, stage)
    found = table["index"] > 0
    assert (table["group"][found] != FLOOR_GROUP).all()
    group_of = torch.zeros(len(CATEGORIES), len(CATEGORIES), dtype=torch.bool)
    for group in SIMILAR_CATEGORIES:
        ids = torch.tensor([category_id(name) for name in group])
        group_of[ids[:, None], ids] = True
    confusable = found & group_of[table["true"]].any(1)
    changed = table["category"] != table["true"]
    assert not (changed & found & ~confusable).any()
    assert group_of[table["true"][confusable], table["category"][confusable]].all()
    assert len(found) > 1000 and int(confusable.sum()) > 300
    for rate, hits in ((1 - miss, found), (confusion, changed[confusable])):
        assert abs(float(hits.float().mean()) - rate) < 4 * math.sqrt(rate * (1 - rate) / len(hits))


def test_small_and_far_instances_are_missed_more(base):
    stage = repeated(base, 8)
    frames = frames_of(stage)
    small = (oracle_with(small_miss_rate=0.9, small_area=100.0), "area", (0, 50), (400, math.inf),
             lambda area, depth: 0.9 * torch.exp(-area / 100.0))
    far = (oracle_with(far_miss_rate=0.9, far_distance=5.0), "depth", (4.0, math.inf), (0, 1.5),
           lambda area, depth: 0.9 * (depth / 5.0).clamp(max=1.0))
    for config, measure, hard, easy, p_miss in (small, far):
        table = instance_table(SimulatedSegmentation(config).detect(frames, [[]] * 8, stage), stage)
        p = 1 - p_miss(table["area"], table["depth"])
        rates = []
        for lo, hi in (hard, easy):
            sel = (table[measure] >= lo) & (table[measure] < hi)
            hits, q = (table["index"][sel] > 0).float(), p[sel]
            assert len(hits) > 30
            sigma = float((q * (1 - q)).sum().sqrt()) / len(q)
            assert abs(float(hits.mean() - q.mean())) < 4 * sigma + 1e-9
            rates.append(float(hits.mean()))
        assert rates[0] + 0.3 < rates[1]


def test_erosion_shrinks_masks_and_min_area_drops_the_smallest(base):
    eroded = SimulatedSegmentation(oracle_with(erode_px=1, min_area=15))
    det = eroded.detect(frames_of(base), [[]], base)
    full = SimulatedSegmentation(ORACLE).detect(frames_of(base), [[]], base)
    h, w = base.depth.shape[-2:]
    shrunk = 0
    for t in range(T):
        inst, seg = base.instance[0, t], det.segment[0, t]
        labels = torch.where(inst > 0, inst, torch.where(base.category[0, t] == FLOOR, -1, 0))
        for d, (ids, c, g, _) in detection_instances(det, base, 0, t).items():
            mask = seg == d
            region = labels == (-1 if g == FLOOR_GROUP else ids[0])
            assert (region | ~mask).all() and int(mask.sum()) >= 15
            shrunk += int(mask.sum()) < int(region.sum())
            # every kept pixel's 3x3 window (inside the image) lies in its region
            v, u = mask.nonzero(as_tuple=True)
            for dv in (-1, 0, 1):
                for du in (-1, 0, 1):
                    vv, uu = (v + dv).clamp(0, h - 1), (u + du).clamp(0, w - 1)
                    assert region[vv, uu].all()
        # an instance whose eroded mask is under 15 pixels is not detected
        kept = set(base.instance[0, t][seg > 0].unique().tolist()) - {0}
        for d, (ids, _, g, _) in detection_instances(full, base, 0, t).items():
            if g != FLOOR_GROUP and ids[0] not in kept:
                interior = torch.nn.functional.max_pool2d(
                    (labels != ids[0]).float()[None, None], 3, stride=1, padding=1)[0, 0] == 0
                assert int(interior.sum()) < 15
    assert shrunk > 10


def test_draws_depend_on_the_seed_and_stage_only(base):
    a, b = (list(range(6)), 5, 2), (list(range(6, 12)), 9, 4)
    pair, alone = episodes(base, [a, b]), episodes(base, [b])
    config = SimulatedPerceptionConfig()
    geometry, segmentation = SimulatedGeometry(config), SimulatedSegmentation(config)

    def run(stage, valid=None):
        frames = stage.stage_frames(CAMERA.camera_height, valid)
        prompts = [["chair"]] * stage.depth.shape[0]
        return geometry.predict(frames, stage), segmentation.detect(frames, prompts, stage)

    (g2, d2), (g1, d1) = run(pair), run(alone)
    assert torch.equal(g2.depth[1], g1.depth[0]) and torch.equal(g2.cam_to_model[1], g1.cam_to_model[0])
    D = d1.category.shape[-1]
    assert torch.equal(d2.segment[1], d1.segment[0]) and torch.equal(d2.floor[1], d1.floor[0])
    for field in ("category", "group", "score"):
        assert torch.equal(getattr(d2, field)[1, :, :D], getattr(d1, field)[0])
    assert (d2.category[1, :, D:] == 0).all()

    again = run(pair)
    assert torch.equal(again[0].depth, g2.depth) and torch.equal(again[1].segment, d2.segment)

    # a later stage of the same episode draws anew
    later = episodes(base, [(b[0], b[1], b[2] + 1)])
    assert not torch.equal(run(later)[0].depth, g1.depth)

    # padding frames after the stage's end change nothing before it
    padded = episodes(base, [(b[0] + [0, 1, 2], b[1], b[2])])
    valid = torch.tensor([[True] * 6 + [False] * 3])
    gp, dp = run(padded, valid)
    assert torch.equal(gp.depth[0, :6], g1.depth[0]) and (gp.depth[0, 6:] == 0).all()
    assert torch.equal(dp.segment[0, :6], d1.segment[0]) and (dp.segment[0, 6:] == 0).all()


def test_simulated_backends_need_the_renderer_and_known_prompts(base):
    geometry, segmentation = make_backends()
    assert geometry.description.startswith("simulated from the renderer's ground truth")
    frames = frames_of(base)
    with pytest.raises(ValueError, match="RenderedStage"):
        geometry.predict(frames)
    with pytest.raises(KeyError, match="unknown category 'chiar'"):
        segmentation.detect(frames, [["chiar"]], base)
    with pytest.raises(ValueError, match="rates must lie in"):
        SimulatedPerceptionConfig(miss_rate=1.5)


# ------------------------------------------------------------------------------ adapters


def random_rigid(n: int, gen: torch.Generator) -> torch.Tensor:
    """f32[n, 3, 4] camera-from-world extrinsics."""
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen))
    q = q * torch.linalg.det(q)[:, None, None]
    return torch.cat([q, torch.randn(n, 3, 1, generator=gen)], dim=2)


def model_intrinsics(K: torch.Tensor, hw, model_hw) -> torch.Tensor:
    """The intrinsics of frames with ``K`` resized from ``hw`` to ``model_hw`` (what a model
    would estimate), written out by hand."""
    sy, sx = model_hw[0] / hw[0], model_hw[1] / hw[1]
    return torch.tensor([[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
                         [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]])


def toy_frames(valid, h=60, w=80, seed=0) -> StageFrames:
    valid = torch.tensor(valid)
    gen = torch.Generator().manual_seed(seed)
    B, T_ = valid.shape
    rgb = torch.randint(0, 256, (B, T_, h, w, 3), generator=gen, dtype=torch.uint8)
    return StageFrames(rgb=rgb, cam_to_world=torch.eye(4).repeat(B, T_, 1, 1), valid=valid,
                       camera_height=torch.full((B,), 0.88))


class FakeVGGT:
    """VGGT's forward + pose decoding, as ``VGGTGeometry`` expects it: left half of each depth map
    at 1 + frame, right half twice that."""

    def __init__(self, extrinsics, K, hw):
        self.extrinsics, self.K, self.hw, self.calls = list(extrinsics), K, hw, []

    def __call__(self, images):
        S, C, H, W = images.shape
        self.calls.append(images)
        depth = (1.0 + torch.arange(S, dtype=torch.float32))[:, None, None].expand(S, H, W).clone()
        depth[:, :, W // 2:] *= 2
        K = model_intrinsics(self.K, self.hw, (H, W)).expand(S, 3, 3)
        return {"depth": depth[None, ..., None], "depth_conf": torch.rand(1, S, H, W),
                "extrinsic": self.extrinsics.pop(0)[None], "intrinsic": K[None]}


def test_vggt_adapter_converts_the_model_outputs():
    frames = toy_frames([[True, True, True, False], [True, True, False, False]])
    gen = torch.Generator().manual_seed(1)
    E = [random_rigid(3, gen), random_rigid(2, gen)]
    K = torch.as_tensor(CameraConfig(width=80, height=60).intrinsics())
    fake = FakeVGGT(E, K, (60, 80))
    pred = VGGTGeometry(fake).predict(frames)
    assert [tuple(c.shape) for c in fake.calls] == [(3, 3, 392, 518), (2, 3, 392, 518)]
    assert model_input_size(60, 80, 518) == (392, 518)
    assert all(0 <= float(c.min()) and float(c.max()) <= 1 for c in fake.calls)
    assert abs(float(fake.calls[0][0].mean()) - float(frames.rgb[0, 0].float().mean()) / 255) < 0.01
    for b, n in ((0, 3), (1, 2)):
        E4 = torch.eye(4).repeat(n, 1, 1)
        E4[:, :3] = E[b]
        assert torch.allclose(pred.cam_to_model[b, :n], torch.linalg.inv(E4), atol=1e-5)
        assert torch.equal(pred.cam_to_model[b, n:], torch.eye(4).expand(4 - n, 4, 4))
        assert torch.allclose(pred.K[b], K.expand(4, 3, 3), atol=1e-4)
        for t in range(n):
            assert (pred.depth[b, t, :, :39] == 1 + t).all()
            assert (pred.depth[b, t, :, 41:] == 2 + 2 * t).all()
        assert (pred.depth[b, n:] == 0).all()
    assert pred.depth.shape == (2, 4, 60, 80)

    half = VGGTGeometry(FakeVGGT([random_rigid(3, gen), random_rigid(2, gen)], K, (60, 80)),
                        confidence_quantile=0.5).predict(frames)
    kept = float((half.depth[frames.valid] > 0).float().mean())
    assert 0.4 < kept < 0.6


def test_depth_anything_3_adapter_converts_the_prediction():
    frames = toy_frames([[True, False, True]])
    gen = torch.Generator().manual_seed(2)
    E = random_rigid(2, gen)
    K = torch.as_tensor(CameraConfig(width=80, height=60).intrinsics())
    seen = []

    def fake(images):
        seen.append(images)
        H, W = 378, 504
        return types.SimpleNamespace(
            depth=np.full((2, H, W), 3.0, np.float32), conf=np.ones((2, H, W), np.float32),
            extrinsics=E.numpy(),
            intrinsics=model_intrinsics(K, (60, 80), (H, W)).expand(2, 3, 3).numpy(),
            processed_images=np.zeros((2, H, W, 3), np.uint8))

    pred = DepthAnything3Geometry(fake).predict(frames)
    assert len(seen[0]) == 2 and seen[0][0].dtype == np.uint8 and seen[0][1].shape == (60, 80, 3)
    assert np.array_equal(seen[0][1], frames.rgb[0, 2].numpy())
    assert (pred.depth[0, [0, 2]] == 3.0).all() and (pred.depth[0, 1] == 0).all()
    E4 = torch.eye(4).repeat(2, 1, 1)
    E4[:, :3] = E
    assert torch.allclose(pred.cam_to_model[0, [0, 2]], torch.linalg.inv(E4), atol=1e-5)
    assert torch.allclose(pred.K[0, [0, 2]], K.expand(2, 3, 3), atol=1e-4)
    with pytest.raises(ValueError, match="multi-view"):
        DepthAnything3Geometry(lambda images: {"depth": np.ones((2, 9, 9)), "extrinsics": None,
                                               "intrinsics": None}).predict(frames)


BOXES = {  # label: (x0, y0, x1, y1), score
    "sofa": ((10, 10, 30, 40), 0.9),
    "chair": ((25, 20, 50, 50), 0.8),
    "chair ": ((26, 21, 50, 50), 0.6),  # a duplicate box: suppressed
    "table": ((55, 5, 75, 25), 0.2),  # under the box threshold
    "tv": ((60, 30, 79, 59), 0.7),
    "lamp": ((0, 0, 3, 3), 0.9),  # 9 pixels: under min_area
    "floor": ((0, 40, 80, 60), 0.95),
}


class FakeGroundingDINO:
    """Returns the scripted boxes whose phrase was prompted, plus a label no prompt names."""

    def __init__(self):
        self.calls = []

    def __call__(self, image, phrases):
        self.calls.append(list(phrases))
        hits = [(label.strip(), box, s) for label, (box, s) in BOXES.items()
                if label.strip() in phrases]
        hits.append(("banana", (1, 1, 60, 50), 0.99))
        return {"boxes": torch.tensor([box for _, box, _ in hits], dtype=torch.float32),
                "scores": torch.tensor([s for _, _, s in hits]),
                "labels": [label for label, _, _ in hits]}


def box_masks(image, boxes):
    """SAM stand-in: each box filled, as [n, 1, h, w]."""
    h, w = image.shape[:2]
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    masks = [(u >= x0) & (u < x1) & (v >= y0) & (v < y1) for x0, y0, x1, y1 in boxes.tolist()]
    return {"masks": torch.stack(masks)[:, None]}


def test_grounded_sam_adapter_prompts_boxes_and_paints_masks():
    frames = toy_frames([[True, False, True]])
    detector = FakeGroundingDINO()
    det = GroundedSAMSegmentation(detector, box_masks).detect(frames, [["sofa"]])
    assert detector.calls[0] == ["sofa"] and detector.calls[-1] == ["floor"]
    object_calls = [c for c in detector.calls if c not in (["sofa"], ["floor"])]
    chunks = math.ceil((len(DEFAULT_OBJECT_PROMPTS) - 1) / 16)
    assert len(detector.calls) == 2 * (2 + chunks) and len(object_calls) == 2 * chunks
    assert all(len(c) <= 16 for c in object_calls) and "tv" in sum(object_calls, [])
    assert "sofa" not in sum(object_calls, [])

    def box(name):
        return box_masks(frames.rgb[0, 0], torch.tensor([BOXES[name][0]]))["masks"][0, 0]

    # painted: the floor, then objects by score (tv, chair; the lamp dropped), then the target
    expected = [("floor", FLOOR, FLOOR_GROUP), ("tv", category_id("tv_monitor"), OBJECT),
                ("chair", category_id("chair"), OBJECT), ("sofa", category_id("sofa"), TARGET)]
    segment = torch.zeros(60, 80, dtype=torch.int64)
    for d, (name, _, _) in enumerate(expected, start=1):
        segment[box(name)] = d
    for t in (0, 2):
        assert torch.equal(det.segment[0, t], segment)
        assert det.category[0, t].tolist() == [0] + [c for _, c, _ in expected]
        assert det.group[0, t, 1:].tolist() == [g for _, _, g in expected]
        assert torch.allclose(det.score[0, t, 1:], torch.tensor([0.95, 0.7, 0.8, 0.9]))
        assert torch.equal(det.floor[0, t], segment == 1)
    assert (det.segment[0, 1] == 0).all() and (det.category[0, 1] == 0).all()


class FakeSuperPoint:
    """16 keypoints on a 4x4 grid; each descriptor the mean colour of its block."""

    def __init__(self):
        self.inputs = []

    def __call__(self, image):
        self.inputs.append(image)
        C, h, w = image.shape
        blocks = image.reshape(C, 4, h // 4, 4, w // 4).mean((2, 4))
        v, u = torch.meshgrid(torch.arange(4), torch.arange(4), indexing="ij")
        keypoints = torch.stack([(u + 0.5) * w / 4, (v + 0.5) * h / 4], -1).reshape(1, 16, 2)
        return {"keypoints": keypoints, "descriptors": blocks.reshape(C, 16).T[None]}


def fake_lightglue(pair):
    """Matches keypoints with equal descriptors, LightGlue's output format for one pair."""
    d0, d1 = pair["image0"]["descriptors"][0], pair["image1"]["descriptors"][0]
    i, j = (torch.cdist(d0, d1) < 1e-6).nonzero(as_tuple=True)
    return {"matches": [torch.stack([i, j], -1)], "scores": [torch.ones(len(i))]}


def test_lightglue_matcher_ranks_views_by_matches():
    gen = torch.Generator().manual_seed(3)
    query = torch.randint(0, 256, (32, 32, 3), generator=gen, dtype=torch.uint8)
    half = query.clone()
    half[:16] = 0
    views = torch.stack([torch.zeros_like(query), half, query])
    extractor = FakeSuperPoint()
    matcher = LightGlueMatcher(extractor, fake_lightglue)
    assert matcher.match_counts(query, views).tolist() == [0, 8, 16]
    index, count = matcher.rank_views(query, views, k=2)
    assert index.tolist() == [2, 1] and count.tolist() == [16, 8]
    image = extractor.inputs[0]
    assert image.shape == (3, 32, 32) and image.dtype == torch.float32 and float(image.max()) <= 1


# ------------------------------------------------------------------------------ loading, registry


@pytest.mark.parametrize("make, package, option", [
    (lambda **kw: VGGTGeometry(**kw), "vggt", "weights"),
    (lambda **kw: DepthAnything3Geometry(**kw), "depth_anything_3", "weights"),
    (lambda **kw: GroundedSAMSegmentation(**{f"detector_{k}": v for k, v in kw.items()},
                                          segmenter=box_masks), "transformers", "detector_weights"),
    (lambda **kw: LightGlueMatcher(**{f"{k}_dir": v for k, v in kw.items()}), "lightglue",
     "weights_dir"),
])
def test_real_backends_name_what_is_missing(make, package, option, tmp_path):
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed")
    with pytest.raises(BackendUnavailable, match=f"'{package}' package is not installed.*pip install.*"
                                                 f"pass {option}=<path>"):
        make()
    missing = tmp_path / "nowhere"
    with pytest.raises(BackendUnavailable, match=re.escape(f"{option}='{missing}' does not exist")):
        make(weights=missing)


def test_make_backends_by_name():
    geometry, segmentation = make_backends()
    assert isinstance(geometry, GeometryBackend) and isinstance(segmentation, SegmentationBackend)
    assert (geometry.name, segmentation.name) == ("simulated", "simulated")
    geometry, segmentation = make_backends({"geometry": {"name": "simulated", "miss_rate": 0.5},
                                            "segmentation": {"name": "simulated", "miss_rate": 0.5}})
    assert segmentation.config.miss_rate == 0.5
    oracle, _ = make_backends({"geometry": "oracle"})
    assert oracle.config == ORACLE and oracle.name == "oracle"
    fake = FakeVGGT([], torch.eye(3), (1, 1))
    grounded_sam = {"name": "grounded_sam", "detector": FakeGroundingDINO(), "segmenter": box_masks}
    vggt, grounded = make_backends({"geometry": {"name": "vggt", "model": fake},
                                    "segmentation": grounded_sam})
    assert isinstance(vggt, VGGTGeometry) and vggt.model is fake
    assert isinstance(grounded, GroundedSAMSegmentation)

    with pytest.raises(ValueError, match="unknown geometry backend 'vgg'.*known: simulated, oracle, "
                                         "vggt, depth_anything_3"):
        make_backends({"geometry": "vgg"})
    with pytest.raises(ValueError, match="'grounded_sam' is a segmentation backend"):
        make_backends({"geometry": "grounded_sam"})
    with pytest.raises(ValueError, match="unknown segmentation backend 'sam2'"):
        make_backends({"segmentation": {"name": "sam2"}})
    with pytest.raises(ValueError, match="unknown options \\['miss'\\] for the simulated backend"):
        make_backends({"segmentation": {"name": "simulated", "miss": 0.1}})
    with pytest.raises(ValueError, match="bad options for the geometry backend 'vggt'"):
        make_backends({"geometry": {"name": "vggt", "weigths": "x"}})
    with pytest.raises(ValueError, match="unknown perception config keys"):
        make_backends({"geometri": "vggt"})


def test_the_backends_do_not_import_jax():
    code = "import sys, perception.backends; assert 'jax' not in sys.modules, 'jax imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])
