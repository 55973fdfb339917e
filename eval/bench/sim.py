"""``mvpnav bench sim``: rendered frames per second and simulator steps per second, batched.

Episodes start at random navigable poses spread over the scenes; each timing is the median of
``repeats`` runs of the compiled function (compile time reported apart). The renderer is timed on
one frame per episode (160x120, the default camera); the simulator on one ``step`` of the batch
with random actions (STOP excluded, so no episode ends early).
"""

from __future__ import annotations

import functools
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.bench.report import sim_table
from eval.bench.stamp import write_result
from eval.world.scene_sources import load_scenes
from eval.world.sim import SimConfig, reset, stack_scenes, step
from eval.world.sim.render import CameraConfig, render_batch

__all__ = ["run"]


def _random_poses(scenes, rng, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """(scene index i32[B], pose f32[B, 3]) on navigable cells."""
    index = rng.integers(0, len(scenes), batch)
    poses = np.zeros((batch, 3), np.float32)
    for b, s in enumerate(index):
        cells = np.argwhere(scenes[s].navigable)
        i, j = cells[rng.integers(len(cells))]
        poses[b, :2] = np.asarray(scenes[s].grid.cell_to_world(np.array([i, j])))
        poses[b, 2] = rng.uniform(-np.pi, np.pi)
    return index.astype(np.int32), poses


def _median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` (which blocks on its result), seconds."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def run(spec: str, asset_db, num_scenes: int, batch_sizes, repeats: int, out: Path) -> dict:
    """Time rendering and stepping at each batch size; print a table and write JSON to ``out``."""
    scenes, problems = load_scenes(spec, asset_db=asset_db, num_scenes=num_scenes, skip_bad=True)
    arrays = stack_scenes(scenes)
    camera, config = CameraConfig(), SimConfig()
    rng = np.random.default_rng(0)
    render_fn = jax.jit(render_batch, static_argnames="camera")
    step_fn = jax.jit(jax.vmap(functools.partial(step, config=config), in_axes=(None, 0, 0)))
    rows = []
    for B in batch_sizes:
        index, poses = _random_poses(scenes, rng, B)
        index, poses = jnp.asarray(index), jnp.asarray(poses)
        t = time.perf_counter()
        jax.block_until_ready(render_fn(arrays, index, poses, camera=camera))
        render_compile = time.perf_counter() - t
        render_s = _median_time(
            lambda: jax.block_until_ready(render_fn(arrays, index, poses, camera=camera)), repeats)

        state = jax.vmap(reset)(index, poses[:, :2], poses[:, 2])
        actions = jnp.asarray(rng.integers(1, 4, B), jnp.int32)
        t = time.perf_counter()
        jax.block_until_ready(step_fn(arrays, state, actions))
        step_compile = time.perf_counter() - t
        step_s = _median_time(
            lambda: jax.block_until_ready(step_fn(arrays, state, actions)), repeats)
        rows.append({"batch": B, "render_s": render_s, "frames_per_s": B / render_s,
                     "render_compile_s": render_compile, "step_s": step_s,
                     "steps_per_s": B / step_s, "step_compile_s": step_compile})

    result = {"scenes": [s.name for s in scenes], "skipped": [p.name for p in problems],
              "grid": list(arrays.shape), "camera": {"width": camera.width, "height": camera.height,
                                                      "hfov_deg": camera.hfov_deg},
              "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "jax_devices": [str(d) for d in jax.devices()], "repeats": repeats, "rows": rows}
    print(f"scenes: {len(scenes)} ({spec}), grid {arrays.shape[0]}x{arrays.shape[1]}, "
          f"{camera.width}x{camera.height} frames, median of {repeats}, {jax.devices()[0].platform}")
    print(sim_table(result))
    write_result(out, result)
    return result
