"""One perception stage end to end on rendered houses, with oracle perception (the upper bound).

The issue's acceptance checks: the occupancy agrees with the scene's navigable map over the seen
cells (IoU >= 0.9), and the GSSL holds, with the right labels, the objects seen in at least three
frames. The scene is read only to score the result, never by the pipeline.
"""

import dataclasses

import numpy as np
import pytest
import torch

from eval.world.gssl_scoring import entity_matches, seen_objects
from eval.bench.rendered_stages import render_stage, roomy_start, scan_and_walk
from eval.world.scenes.procedural import generate_house
from eval.world.scenes.vocabulary import CATEGORIES
from eval.world.sim import stack_scenes
from perception import gssl as G
from perception.backends.simulated import (SimulatedGeometry, SimulatedPerceptionConfig,
                                           SimulatedSegmentation)
from perception.alignment import align_stage, to_world
from perception.backproject import backproject
from perception.instances import detection_boxes
from perception.occupancy import planner_inputs, update
from perception.pipeline import OCCUPANCY_STRIDE, init, stage_update

from .conftest import PROCTHOR, procthor_available

MIN_PIXELS = 60  # an instance "seen" in a frame covers at least this many pixels


def _scenes():
    scenes = [generate_house(1), generate_house(4)]
    if procthor_available():
        from eval.world.scenes.procthor import load_procthor

        scenes += load_procthor(PROCTHOR / "dev" / "house_0.json", PROCTHOR / "asset-database.json")[0]
    return scenes


@pytest.fixture(scope="module")
def oracle_inputs():
    scenes = _scenes()
    arrays = stack_scenes(scenes)
    rng = np.random.default_rng(0)
    index = np.arange(len(scenes))
    starts = np.array([roomy_start(s, rng) for s in scenes], np.float32)
    poses = scan_and_walk(arrays, index, starts, rng.uniform(-np.pi, np.pi, len(scenes)))
    stage, frames = render_stage(arrays, index, poses)
    oracle = SimulatedPerceptionConfig.oracle()
    prompts = [["chair"]] * len(scenes)
    pred = SimulatedGeometry(oracle, name="oracle").predict(frames, stage)
    det = SimulatedSegmentation(oracle, name="oracle").detect(frames, prompts, stage)
    kinds = G.goal_kinds([[CATEGORIES.index("chair")]] * len(scenes), [[]] * len(scenes))
    return scenes, arrays, stage, frames, pred, det, kinds


@pytest.fixture(scope="module")
def oracle_run(oracle_inputs):
    scenes, arrays, stage, frames, pred, det, kinds = oracle_inputs
    state = init(len(scenes), arrays.shape, np.asarray(arrays.origin), arrays.cell_size)
    state, alignment = stage_update(state, frames, pred, det, kinds)
    return scenes, arrays, stage, state, alignment


def test_occupancy_matches_the_navigable_map_over_seen_cells(oracle_run):
    scenes, arrays, _, state, alignment = oracle_run
    obstacle, unknown, _ = planner_inputs(state.occupancy)
    assert all(m == "umeyama" for m in alignment.method)  # the walk gives a baseline
    for b, scene in enumerate(scenes):
        H, W = scene.grid.shape
        seen = ~unknown[b, :H, :W].numpy()
        predicted = ~obstacle[b, :H, :W].numpy() & seen
        truth = scene.navigable & seen
        iou = (predicted & truth).sum() / (predicted | truth).sum()
        assert seen.sum() > 2000 and iou >= 0.9, (scene.name, iou)


def test_gssl_holds_the_objects_seen_in_three_frames(oracle_run):
    scenes, _, stage, state, _ = oracle_run
    ok = G.confirmed(state.gssl)
    for b, scene in enumerate(scenes):
        seen = [k for k in seen_objects(scene, stage.instance[b].numpy(), MIN_PIXELS)
                if scene.objects[k - 1].size[2] > 0.05]  # rugs are floor to a camera
        centres, labels = state.gssl.center[b, ok[b]].numpy(), state.gssl.label[b, ok[b]].numpy()
        matches = entity_matches(scene, centres, labels)
        found = {k for m in matches for k in m} & set(seen)
        assert len(seen) >= 5 and len(found) >= 0.9 * len(seen), (scene.name, len(found), len(seen))
        # oracle perception makes no false entity: each is an object of its label
        assert all(matches), (scene.name, [CATEGORIES[l] for l, m in zip(labels, matches) if not m])


def test_stage_update_counts_frames_and_keeps_episodes_apart(oracle_run):
    scenes, arrays, stage, state, _ = oracle_run
    assert state.frames_seen.tolist() == [30] * len(scenes)
    # the last episode alone gives the same GSSL as in the batch
    last = len(scenes) - 1
    one = lambda t: t[last:last + 1]  # noqa: E731
    oracle = SimulatedPerceptionConfig.oracle()
    from perception.backends.simulated import RenderedStage

    sub = RenderedStage(*(one(getattr(stage, f)) for f in
                          ("depth", "category", "instance", "rgb", "K", "camera_pose",
                           "episode_seed", "stage_index")))
    frames = sub.stage_frames(0.88)
    pred = SimulatedGeometry(oracle, name="oracle").predict(frames, sub)
    det = SimulatedSegmentation(oracle, name="oracle").detect(frames, [["chair"]], sub)
    kinds = G.goal_kinds([[CATEGORIES.index("chair")]], [[]])
    alone = init(1, arrays.shape, np.asarray(arrays.origin)[last:], arrays.cell_size)
    alone, _ = stage_update(alone, frames, pred, det, kinds)
    torch.testing.assert_close(alone.gssl.center, one(state.gssl.center), atol=1e-4, rtol=0)
    assert torch.equal(alone.occupancy.obstacle, one(state.occupancy.obstacle))


@pytest.mark.parametrize("stride", [1, OCCUPANCY_STRIDE])
def test_stage_update_is_the_modules_composed(oracle_inputs, stride):
    """``stage_update`` never forms every pixel's point; the same state as the modules' plain
    functions composed on the points: ``backproject``, ``occupancy.update``,
    ``detection_boxes``, ``gssl.update`` (the map up to a nudged point on a cell edge)."""
    scenes, arrays, _, frames, pred, det, kinds = oracle_inputs
    state = init(len(scenes), arrays.shape, np.asarray(arrays.origin), arrays.cell_size)
    got, _ = stage_update(state, frames, pred, det, kinds, occupancy_stride=stride)
    alignment = align_stage(pred, frames, floor_mask=det.floor)
    depth, cam_to_world = to_world(pred, alignment)
    points, valid = backproject(depth, pred.K, cam_to_world, stride=stride)
    valid &= frames.valid[:, :, None, None]
    occ = update(state.occupancy, points, valid, det.floor[..., ::stride, ::stride],
                 eye=cam_to_world[:, :, None, None, :3, 3])
    assert torch.equal(got.occupancy.floor, occ.floor)
    assert torch.equal(got.occupancy.explored, occ.explored)
    assert (got.occupancy.obstacle - occ.obstacle).abs().sum() <= 1e-4 * occ.obstacle.sum()
    points, valid = backproject(depth, pred.K, cam_to_world)
    valid &= frames.valid[:, :, None, None]
    boxes = detection_boxes(points, valid, det)
    ids = torch.arange(frames.valid.shape[1]).expand(frames.valid.shape)
    gssl = G.update(state.gssl, boxes, ids, kinds, frame_valid=frames.valid)
    for field in dataclasses.fields(G.GSSL):
        a, b = getattr(got.gssl, field.name), getattr(gssl, field.name)
        assert torch.equal(a.nan_to_num(-1), b.nan_to_num(-1)), field.name


def test_rows_select_write_and_reset_round_trip():
    from perception.pipeline import init, reset_rows, select_rows, write_rows

    state = init(3, (4, 5), torch.zeros(3, 2), 0.05, capacity=6)
    state.occupancy.obstacle[:] = torch.arange(3)[:, None, None]
    state.gssl.valid[1, 2] = True
    state.frames_seen[:] = torch.tensor([7, 8, 9])
    part = select_rows(state, torch.tensor([2, 1]))
    assert part.occupancy.obstacle[:, 0, 0].tolist() == [2, 1]
    assert part.gssl.valid[1, 2] and part.frames_seen.tolist() == [9, 8]
    part.frames_seen += 100
    assert state.frames_seen.tolist() == [7, 8, 9]  # a copy
    write_rows(state, torch.tensor([2, 1]), part)
    assert state.frames_seen.tolist() == [7, 108, 109]
    reset_rows(state, torch.tensor([1]), torch.tensor([[1.0, 2.0]]))
    assert state.frames_seen.tolist() == [7, 0, 109]
    assert not state.gssl.valid[1].any() and state.occupancy.obstacle[1].sum() == 0
    assert state.occupancy.origin[1].tolist() == [1.0, 2.0]
    assert state.occupancy.obstacle[2, 0, 0] == 2
