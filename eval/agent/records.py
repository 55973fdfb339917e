"""An episode's record: the one line of ``episodes.jsonl`` it leaves, built in one place.

Every record has the same keys up to ``fallbacks``: what the episode was (``episode_id``,
``scene_id``, ``object_category``, ``geodesic_distance``), its metrics (None for an episode an
error ended), how far it went (``num_steps``, ``path_length``, ``collisions``; None for one that
never started), why it ended (``stop_reason``: "stop", "max_steps" or "error", with ``error``) and
what the agent did (``stages``, ``judge_attempts``, ``fallbacks``). An episode the agent ran also
carries its action log (``ActionLog``), enough to replay it exactly
(``eval.world.action_replay``).
"""
from __future__ import annotations

import dataclasses

from eval.world.action_replay import encode_actions
from eval.world.episodes import Episode
from eval.world.metrics import EpisodeMetrics

__all__ = ["ActionLog", "episode_record"]


@dataclasses.dataclass
class ActionLog:
    """What replays an episode from its start pose: every action, and the step at which each
    stage was planned.

    Attributes:
      actions: one per step, habitat-lab's ids.
      stage_starts: for each stage plan, the number of actions taken before it.
    """

    actions: list[int] = dataclasses.field(default_factory=list)
    stage_starts: list[int] = dataclasses.field(default_factory=list)

    def fields(self, episode: Episode, position, yaw) -> dict:
        """The record's keys for this log of ``episode``, ending at pose (``position`` (x, y),
        ``yaw``; to check a replay against)."""
        return {"start_position": [float(v) for v in episode.start_position],
                "start_yaw": float(episode.start_yaw), "actions": encode_actions(self.actions),
                "stage_starts": list(self.stage_starts),
                "final_position": [float(v) for v in position], "final_yaw": float(yaw)}


def episode_record(episode_id: str, scene_id: str, category: str | None,
                   geodesic: float | None, *, stop_reason: str = "error",
                   metrics: EpisodeMetrics | None = None, num_steps=None, path_length=None,
                   collisions=None, error: str | None = None, stages: int = 0,
                   judge_attempts: int = 0, fallbacks=(), log: dict | None = None) -> dict:
    """One episode's record; ``log``: ``ActionLog.fields``' keys, appended (for an episode the
    agent ran)."""
    m = (lambda name: None) if metrics is None else (lambda name: float(getattr(metrics, name)))
    plain = lambda v, kind: None if v is None else kind(v)  # noqa: E731
    return {
        "episode_id": episode_id, "scene_id": scene_id, "object_category": category,
        "success": m("success"), "spl": m("spl"), "soft_spl": m("soft_spl"),
        "distance_to_goal": m("distance_to_goal"), "num_steps": plain(num_steps, int),
        "path_length": plain(path_length, float), "geodesic_distance": geodesic,
        "collisions": plain(collisions, int), "stop_reason": stop_reason, "stages": stages,
        "judge_attempts": judge_attempts, "error": error, "fallbacks": list(fallbacks),
        **(log or {}),
    }
