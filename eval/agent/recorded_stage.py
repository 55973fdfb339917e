"""A planning stage as an episode recorded it: the planner's inputs at one stage, to plan again.

``mvpnav eval`` keeps, for the episodes it samples for the report (``agent.trajectory_samples``),
the first stage's value layers (``DIR/samples/*.npz``, keys ``snapshot_*``). With them it keeps
what the planner was given at that stage: the agent's maps, the GSSL entities it scored, its
pose and heading, the exploration weight, the goal override and the slot's ``PlannerParams``.
``load_stage`` reads them back as the arguments of ``mvpnav_jax.plan_stage``, so a stage met in a
real episode can be planned again under other settings (a ``vmap`` over stacked params: see
docs/planner.md, "Sweeping a recorded stage"). ``save_stage`` writes a stage alone (the inputs
and the recorded total), as ``docs/data/recorded_stage.npz`` holds one.

Everything is in the episode's map frame: the map's corner is the origin, x along columns.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mvpnav_jax import Entities, GridSpec, PlannerParams

__all__ = ["RecordedStage", "stage_arrays", "load_stage", "save_stage"]

_ENTITY = ("center", "extent", "score", "explored", "valid")
_PARAMS = tuple(f.name for f in dataclasses.fields(PlannerParams))


class RecordedStage(NamedTuple):
    """One stage's planner inputs (``plan_stage``'s arguments) and what was planned from them.

    Attributes:
      obstacle, unknown: bool[H, W] the agent's maps at the stage.
      entities: ``Entities`` of capacity N (the planner's entity slots).
      pose: f32[3] (x, y, yaw) in the map frame; heading: f32[] the stage's direction (a yaw);
      explore: f32[] the exploration weight; goal: f32[2], use_goal: bool[] the goal override.
      params: the slot's ``PlannerParams`` (scalar leaves).
      grid: the map's ``GridSpec`` (origin at the corner, the run's cell size).
      total: f32[H, W] the fused value map the episode computed, or None.
    """

    obstacle: jnp.ndarray
    unknown: jnp.ndarray
    entities: Entities
    pose: jnp.ndarray
    heading: jnp.ndarray
    explore: jnp.ndarray
    goal: jnp.ndarray
    use_goal: jnp.ndarray
    params: PlannerParams
    grid: GridSpec
    total: jnp.ndarray | None = None


def stage_arrays(obstacle, unknown, entities: Entities, pose, heading, explore, goal, use_goal,
                 params: PlannerParams) -> dict:
    """The ``stage_*`` arrays of a snapshot (what ``load_stage`` reads back): copies, as the
    agent's maps change in place after the stage."""
    out = {"stage_obstacle": np.array(obstacle, bool), "stage_unknown": np.array(unknown, bool),
           "stage_pose": np.array(pose, np.float32),
           "stage_heading": np.float32(heading), "stage_explore": np.float32(explore),
           "stage_goal": np.array(goal, np.float32), "stage_use_goal": np.bool_(use_goal)}
    out.update({f"stage_{k}": np.array(getattr(entities, k)) for k in _ENTITY})
    out.update({f"stage_param_{k}": np.float32(getattr(params, k)) for k in _PARAMS})
    return out


def load_stage(path: str | Path) -> RecordedStage:
    """The stage recorded in ``path`` (a sample of ``DIR/samples`` or a ``save_stage`` file).

    Raises:
      ValueError: the file holds no recorded stage (a sample of a run before stages were kept,
        or another file), naming it and the missing key.
    """
    with np.load(path) as data:
        prefix = "snapshot_" if "snapshot_stage_obstacle" in data.files else ""
        get = lambda k: data[prefix + k]  # noqa: E731
        try:
            entities = Entities(**{k: jnp.asarray(get(f"stage_{k}")) for k in _ENTITY})
            params = PlannerParams(**{k: jnp.float32(get(f"stage_param_{k}")) for k in _PARAMS})
            obstacle = jnp.asarray(get("stage_obstacle"))
            stage = RecordedStage(
                obstacle, jnp.asarray(get("stage_unknown")), entities,
                jnp.asarray(get("stage_pose")), jnp.float32(get("stage_heading")),
                jnp.float32(get("stage_explore")), jnp.asarray(get("stage_goal")),
                jnp.bool_(get("stage_use_goal")), params,
                GridSpec(tuple(obstacle.shape), float(get("cell_size")), (0.0, 0.0)),
                jnp.asarray(get("total")) if prefix + "total" in data.files else None)
        except KeyError as err:
            raise ValueError(f"{path}: no recorded stage in this file (missing "
                             f"{err.args[0]!r}); samples keep one from this version on") from None
    return stage


def save_stage(path: str | Path, stage: RecordedStage) -> Path:
    """Write ``stage`` alone (its inputs, cell size and recorded total) to ``path`` (.npz)."""
    arrays = stage_arrays(stage.obstacle, stage.unknown, stage.entities, stage.pose,
                          stage.heading, stage.explore, stage.goal, stage.use_goal, stage.params)
    arrays["cell_size"] = np.float64(stage.grid.cell_size)
    if stage.total is not None:
        arrays["total"] = np.asarray(stage.total, np.float32)
    np.savez_compressed(path, **arrays)
    return Path(path)
