"""``mvpnav bench perception``: the time of one perception stage per episode, and the GSSL's
per-category precision and recall under the default simulated noise.

Each episode renders one stage (the opening 12-frame scan, then a walk: 30 frames of 160x120) in
a procedural or ProcTHOR house; the simulated foundation model (which stands in for VGGT and
GroundingDINO + SAM, from the renderer's ground truth with configured noise) returns geometry and
masks; ``perception.pipeline.stage_update`` is timed on them (median of ``repeats``), with and
without the free-space rays, the backends apart. Precision and recall come from
``eval.world.gssl_scoring`` (the scene is read only to score), for the default noise and for oracle
perception, on the largest batch's stages.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np
import torch

from eval.world.gssl_scoring import precision_recall, seen_objects
from eval.bench.rendered_stages import render_stage, roomy_start, scan_and_walk
from eval.bench.report import perception_table
from eval.bench.stamp import write_result
from eval.world.scene_sources import load_scenes
from eval.world.scenes.vocabulary import CATEGORIES, HM3D_GOALS
from eval.world.sim import stack_scenes
from perception import gssl as G
from perception.backends.simulated import (SimulatedGeometry, SimulatedPerceptionConfig,
                                           SimulatedSegmentation)
from perception.pipeline import init, stage_update

__all__ = ["run"]


def _stage(scenes, arrays, batch: int, seed: int):
    """Render one stage for ``batch`` episodes spread over the scenes."""
    rng = np.random.default_rng(seed)
    index = np.arange(batch) % len(scenes)
    starts = np.array([roomy_start(scenes[i], rng) for i in index], np.float32)
    poses = scan_and_walk(arrays, index, starts, rng.uniform(-np.pi, np.pi, batch))
    stage, frames = render_stage(arrays, index, poses, episode_seed=seed * 1000 + np.arange(batch))
    return index, stage, frames


def _goals(index, rng):
    """Per episode a goal category (HM3D) as the target prompt and its GSSL kinds."""
    goals = [str(rng.choice(HM3D_GOALS)) for _ in index]
    kinds = G.goal_kinds([[CATEGORIES.index(g)] for g in goals], [[] for _ in goals])
    return [[g] for g in goals], kinds


def _timed(fn, repeats: int):
    """(median seconds of ``repeats`` calls after one untimed warm-up call, the last result)."""
    out = fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out


def run(spec: str, asset_db, num_scenes: int, batch_sizes, repeats: int, out: Path) -> dict:
    """Time the stage update at each batch size and score the GSSL; print and write JSON."""
    scenes, problems = load_scenes(spec, asset_db=asset_db, num_scenes=num_scenes, skip_bad=True)
    arrays = stack_scenes(scenes)
    origins = np.asarray(arrays.origin)
    rows, scores = [], {}
    for name, config in (("default", SimulatedPerceptionConfig()),
                         ("oracle", SimulatedPerceptionConfig.oracle())):
        geometry = SimulatedGeometry(config, name="simulated" if name == "default" else "oracle")
        segmentation = SimulatedSegmentation(config, name=geometry.name)
        records = []
        for B in batch_sizes if name == "default" else (max(batch_sizes),):
            index, stage, frames = _stage(scenes, arrays, B, seed=B)
            prompts, kinds = _goals(index, np.random.default_rng(B))
            backend_s, (pred, det) = _timed(lambda: (geometry.predict(frames, stage),
                                                     segmentation.detect(frames, prompts, stage)), 1)

            def update(free_space=True):
                return stage_update(init(B, arrays.shape, origins[index], arrays.cell_size),
                                    frames, pred, det, kinds, free_space=free_space)[0]

            update_s, state = _timed(update, repeats)
            if name == "default":
                points_only_s, _ = _timed(lambda: update(free_space=False), repeats)
                rows.append({"batch": B, "stage_update_s": update_s,
                             "per_episode_ms": 1e3 * update_s / B,
                             "without_free_space_per_episode_ms": 1e3 * points_only_s / B,
                             "backend_per_episode_ms": 1e3 * backend_s / B})
            if B != max(batch_sizes):
                continue  # both noise settings are scored on the same, largest batch
            ok = G.confirmed(state.gssl)
            records += [(scenes[index[b]], seen_objects(scenes[index[b]], stage.instance[b].numpy()),
                         state.gssl.center[b, ok[b]].numpy(), state.gssl.label[b, ok[b]].numpy())
                        for b in range(B)]
        scores[name] = precision_recall(records)

    result = {"scenes": [s.name for s in scenes], "skipped": [p.name for p in problems],
              "frames_per_stage": 30, "image": [160, 120], "torch_threads": torch.get_num_threads(),
              "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "repeats": repeats, "rows": rows, "precision_recall": scores,
              "backend": SimulatedGeometry().description}
    print(f"scenes: {len(scenes)} ({spec}); one stage = 30 frames of 160x120; median of {repeats}; "
          f"{torch.get_num_threads()} torch threads")
    print(perception_table(result))
    write_result(out, result)
    return result
