"""Rendered perception stages for tests and benchmarks: the paper's opening scan, then a walk.

``scan_and_walk`` drives the simulator (not the planner): ``scan`` left turns in place (the
initial 360 degree scan at 30 degree turns), then forward steps, turning left whenever a step
collides. ``render_stage`` renders those poses and hands them to the simulated perception backend
as a ``RenderedStage``.

Legend: ``B`` episodes, ``T`` frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eval.world.sim import CameraConfig, SceneArrays, SimConfig, render_batch, reset, step
from mvpnav_jax import MOVE_FORWARD, TURN_LEFT

__all__ = ["scan_and_walk", "render_stage", "roomy_start"]


def roomy_start(scene, rng: np.random.Generator, top: float = 0.1) -> tuple[float, float]:
    """A navigable cell centre among the ``top`` fraction farthest from obstacles: (x, y)."""
    from scipy import ndimage

    clearance = ndimage.distance_transform_edt(scene.navigable)
    cells = np.argwhere(clearance >= np.quantile(clearance[scene.navigable], 1 - top))
    i, j = cells[rng.integers(len(cells))]
    return tuple(float(v) for v in np.asarray(scene.grid.cell_to_world(np.array([i, j]))))


def scan_and_walk(arrays: SceneArrays, scene_index, start, yaw, frames: int = 30,
                  scan: int = 12, config: SimConfig = SimConfig()) -> np.ndarray:
    """Poses f32[B, T, 3] of ``frames`` frames per episode: ``scan`` turns, then the walk.

    Args:
      scene_index: i32[B]; start: f32[B, 2]; yaw: f32[B], the episodes' first poses.
    """
    state = jax.vmap(reset)(jnp.asarray(scene_index, jnp.int32), jnp.asarray(start, jnp.float32),
                            jnp.asarray(yaw, jnp.float32))
    step_b = jax.jit(jax.vmap(lambda s, a: step(arrays, s, a, config)))
    poses = []
    for t in range(frames):
        poses.append(np.asarray(state.pose))
        turning = t < scan - 1
        action = jnp.where(turning | state.collided, TURN_LEFT, MOVE_FORWARD).astype(jnp.int32)
        state = step_b(state, action)
    return np.stack(poses, axis=1)


def render_stage(arrays: SceneArrays, scene_index, poses: np.ndarray, *,
                 camera: CameraConfig = CameraConfig(), episode_seed=None, stage_index=0):
    """Render poses f32[B, T, 3] and wrap them for the simulated backend.

    Returns:
      (``perception.backends.simulated.RenderedStage``, its ``StageFrames``).
    """
    from perception.backends.simulated import RenderedStage

    B, T = poses.shape[:2]
    index = jnp.asarray(scene_index, jnp.int32)
    frames = [render_batch(arrays, index, jnp.asarray(poses[:, t], jnp.float32), camera)
              for t in range(T)]
    seeds = np.arange(B) if episode_seed is None else episode_seed
    stage = RenderedStage.from_observations(frames, seeds, np.full(B, stage_index))
    return stage, stage.stage_frames(camera.camera_height)
