"""Decision records: every stage decision of an episode, what the planner saw and what it chose.

``mvpnav eval ... run.record_decisions=true`` keeps, for every stage plan of every episode, the
planner's inputs (the agent's obstacle and unknown maps on the episode's map, the GSSL entities
handed to the planner, the pose, the heading, the exploration gate, the goal override and the
slot's ``PlannerParams``) and what came of them (the mode, ``g_mid``, whether the value map had a
goal), with the episode key and the stage index. The agent collects an episode's decisions while
it runs (``DecisionLog``, the maps bit-packed); the run's one writer saves them as
``DIR/decisions/<key>.npz`` before the episode's record, so every record of such a run has its
file (a file without a record is an episode a kill cut short, run again on resume).

A file's arrays, S the episode's decisions, H x W its map, N the planner's entity slots:

=====================  ===========  ================================================
``key``                str          the job key ("scene/episode", "point/scene/episode")
``object_category``    str          the episode's goal
``corner``             f32[2]       the map's corner in the world (x, y); ``cell_size`` f64[]
``map_shape``          i64[2]       H, W
``obstacle_bits``      u8[S, P]     ``np.packbits`` of bool[H, W] obstacle maps (``unknown_bits``)
``stage``              i32[S]       the stage index; ``step``: actions taken before it
``mode``               str[S]       "explore" or "find"
``pose``               f32[S, 3]    (x, y, yaw) in the map frame; ``heading`` f32[S]
``explore``            f32[S]       the exploration gate; ``goal`` f32[S, 2], ``use_goal`` bool[S]
``entity_*``           [S, N, ...]  ``center``, ``extent``, ``score``, ``explored``, ``valid``
``param_*``            f32[S]       every ``PlannerParams`` field
``g_mid``              f32[S, 2]    the chosen midterm goal (map frame); ``has_goal`` bool[S]
=====================  ===========  ================================================

``load_decisions`` reads a file back; ``Decisions.stage(k)`` is decision k as a
``RecordedStage`` (``plan_stage``'s arguments), so it can be planned again under other
parameters, drawn (``mvpnav decisions show``) or tuned on (``mvpnav tune``).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mvpnav_jax import Entities, GridSpec, PlannerParams

from .recorded_stage import RecordedStage

__all__ = ["DecisionLog", "Decisions", "load_decisions", "save_decisions", "decisions_path",
           "goal_sources"]

_ENTITY = ("center", "extent", "score", "explored", "valid")
_PARAMS = tuple(f.name for f in dataclasses.fields(PlannerParams))


class DecisionLog:
    """One episode's decisions as the agent plans them (host copies; the maps bit-packed, so a
    500-step episode on a 320 x 384 map holds well under a megabyte)."""

    def __init__(self):
        self.rows: list[dict] = []

    def add(self, *, stage: int, step: int, obstacle, unknown, entities: Entities, pose, heading,
            explore, goal, use_goal, mode: str, g_mid, has_goal, params: PlannerParams) -> None:
        """One decision: the maps bool[H, W], one episode's ``entities`` ([N, ...] leaves),
        ``pose`` f32[3], ``params`` with scalar leaves, the chosen ``g_mid`` f32[2]."""
        obstacle, unknown = np.asarray(obstacle, bool), np.asarray(unknown, bool)
        row = {"stage": stage, "step": step, "mode": mode, "shape": obstacle.shape,
               "obstacle_bits": np.packbits(obstacle, axis=None),
               "unknown_bits": np.packbits(unknown, axis=None),
               "pose": np.asarray(pose, np.float32), "heading": np.float32(heading),
               "explore": np.float32(explore), "goal": np.asarray(goal, np.float32),
               "use_goal": bool(use_goal), "g_mid": np.asarray(g_mid, np.float32),
               "has_goal": bool(has_goal)}
        row.update({f"entity_{k}": np.array(getattr(entities, k)) for k in _ENTITY})
        row.update({f"param_{k}": np.float32(getattr(params, k)) for k in _PARAMS})
        self.rows.append(row)

    def arrays(self, key: str, object_category: str, corner, cell_size: float) -> dict:
        """The episode's file (the module docstring's arrays), or {} when it made no decision."""
        if not self.rows:
            return {}
        shape = self.rows[0]["shape"]
        out = {"key": np.str_(key), "object_category": np.str_(object_category),
               "corner": np.asarray(corner, np.float32), "cell_size": np.float64(cell_size),
               "map_shape": np.asarray(shape, np.int64),
               "mode": np.array([r["mode"] for r in self.rows])}
        for name in self.rows[0]:
            if name not in ("shape", "mode"):
                out[name] = np.stack([np.asarray(r[name]) for r in self.rows])
        out["stage"] = out["stage"].astype(np.int32)
        out["step"] = out["step"].astype(np.int32)
        return out


def decisions_path(folder: str | Path, key: str) -> Path:
    """Where the decisions of job ``key`` go in ``folder`` (``DIR/decisions``)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
    return Path(folder) / f"{safe}.npz"


def save_decisions(folder: str | Path, arrays: dict) -> Path | None:
    """Write an episode's ``DecisionLog.arrays`` into ``folder``; None when there are none."""
    if not arrays:
        return None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = decisions_path(folder, str(arrays["key"]))
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)  # a kill mid-write leaves no torn file under the episode's name
    return path


def goal_sources(arrays: dict) -> list[str]:
    """Where each decision's g_mid came from, str[S] of a file's ``arrays``: ``"given"`` (an
    approach point or a kept goal, ``use_goal``), ``"argmax"`` (the value map's) or ``"none"``
    (the value map had no goal)."""
    return ["given" if given else ("argmax" if has else "none")
            for given, has in zip(arrays["use_goal"], arrays["has_goal"])]


class Decisions(NamedTuple):
    """One episode's decisions (``load_decisions``): the file's arrays, the maps unpacked."""

    key: str
    object_category: str
    corner: np.ndarray  # f32[2]
    cell_size: float
    obstacle: np.ndarray  # bool[S, H, W]
    unknown: np.ndarray  # bool[S, H, W]
    arrays: dict  # every other array of the file, by name

    def __len__(self) -> int:
        return len(self.obstacle)

    @property
    def grid(self) -> GridSpec:
        """The map's grid in the map frame (origin at its corner)."""
        return GridSpec(tuple(self.obstacle.shape[1:]), self.cell_size, (0.0, 0.0))

    def entities(self, k: int) -> Entities:
        return Entities(**{n: jnp.asarray(self.arrays[f"entity_{n}"][k]) for n in _ENTITY})

    def params(self, k: int) -> PlannerParams:
        return PlannerParams(**{n: jnp.float32(self.arrays[f"param_{n}"][k]) for n in _PARAMS})

    def stage(self, k: int) -> RecordedStage:
        """Decision ``k`` as ``plan_stage``'s arguments."""
        a = self.arrays
        return RecordedStage(jnp.asarray(self.obstacle[k]), jnp.asarray(self.unknown[k]),
                             self.entities(k), jnp.asarray(a["pose"][k]),
                             jnp.float32(a["heading"][k]), jnp.float32(a["explore"][k]),
                             jnp.asarray(a["goal"][k]), jnp.bool_(a["use_goal"][k]),
                             self.params(k), self.grid)


def load_decisions(path: str | Path) -> Decisions:
    """The decisions in ``path`` (a ``DIR/decisions/*.npz``).

    Raises:
      ValueError: not a decisions file, naming it and the missing key.
    """
    with np.load(path) as data:
        try:
            a = {k: data[k] for k in data.files}
            H, W = (int(x) for x in a.pop("map_shape"))
            unpack = lambda bits: np.unpackbits(bits, axis=1, count=H * W).reshape(  # noqa: E731
                -1, H, W).astype(bool)
            return Decisions(str(a.pop("key")), str(a.pop("object_category")), a.pop("corner"),
                             float(a.pop("cell_size")), unpack(a.pop("obstacle_bits")),
                             unpack(a.pop("unknown_bits")), a)
        except KeyError as err:
            raise ValueError(f"{path}: not a decisions file (missing {err.args[0]!r})") from None
