"""An episode's actions again through the simulator: where they lead, and its metrics.

A record's action log (``eval.agent.records``) holds the start pose and every action; the
simulator is deterministic, so replaying them ends where the episode ended, with its path length,
collisions and metrics. Nothing here runs the agent: this is the cheap check that a log is whole
and the base of a replay that re-runs the agent (``mvpnav replay``).
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from eval.world.episodes import goal_distance_field
from eval.world.metrics import EpisodeMetrics, distance_to_goal_host, metrics_from_distance
from eval.world.protocol import Protocol
from eval.world.scenes import Scene
from eval.world.sim import SimConfig, SimState, reset, stack_scenes, step

__all__ = ["ActionReplay", "encode_actions", "decode_actions", "replay_actions", "replay_record"]


def encode_actions(actions) -> str:
    """Actions (habitat-lab's ids: 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT) as a string
    of digits, one a step: about 230 bytes an episode."""
    return "".join(str(int(a)) for a in actions)


def decode_actions(text: str) -> np.ndarray:
    """i32[T], the actions of ``encode_actions``'s string.

    Raises:
      ValueError: a character other than 0 to 3.
    """
    bad = sorted(set(text) - set("0123"))
    if bad:
        raise ValueError(f"an action log holds only the digits 0 to 3, not {''.join(bad)!r}")
    return np.frombuffer(text.encode(), np.uint8).astype(np.int32) - ord("0")


@dataclasses.dataclass(frozen=True)
class ActionReplay:
    """Where a replay went.

    Attributes:
      final: the simulator's state after the last action (numpy leaves).
      positions: f32[T + 1, 2], world (x, y) at the start and after each action.
      yaws: f32[T + 1], radians.
      metrics: the episode's metrics at its end, as the agent's record computes them.
    """

    final: SimState
    positions: np.ndarray
    yaws: np.ndarray
    metrics: EpisodeMetrics


@partial(jax.jit, static_argnames="config")
def _walk(arrays, start: SimState, actions: jax.Array, config: SimConfig):
    def one(state, action):
        state = step(arrays, state, action, config)
        return state, (state.position, state.yaw)

    return jax.lax.scan(one, start, actions)


def replay_actions(scene: Scene, category: str, start_position, start_yaw, actions,
                   geodesic: float, config: SimConfig, success_distance: float,
                   view_point_radius: float) -> ActionReplay:
    """Replay ``actions`` (i32[T], habitat-lab's ids) from the start pose in ``scene``; the
    metrics are against ``category``'s goals (view points within ``view_point_radius``), with
    ``geodesic`` the start's distance to them."""
    actions = np.asarray(actions, np.int32)
    start = reset(jnp.int32(0), jnp.asarray(start_position, jnp.float32),
                  jnp.float32(start_yaw))
    final, (xy, yaw) = _walk(stack_scenes([scene]), start, jnp.asarray(actions), config)
    final = jax.tree_util.tree_map(np.asarray, final)
    positions = np.concatenate([np.asarray(start.position)[None], np.asarray(xy)])
    yaws = np.concatenate([np.asarray(start.yaw)[None], np.asarray(yaw)])
    field = goal_distance_field(scene, category, view_point_radius)
    d = distance_to_goal_host(field, final.position, scene.grid)
    metrics = metrics_from_distance(np.float32(d), final.called_stop, geodesic,
                                    final.path_length, success_distance)
    return ActionReplay(final, positions.astype(np.float32), yaws.astype(np.float32), metrics)


def replay_record(scene: Scene, record: dict, protocol: Protocol) -> ActionReplay:
    """Replay a record's action log (``eval.agent.records``) in its house ``scene``, under the
    run's ``protocol``.

    Raises:
      ValueError: the record has no action log (an episode that never started, or a run from
        before the logs).
    """
    if "actions" not in record:
        raise ValueError(f"episode {record.get('scene_id')}/{record.get('episode_id')}: the "
                         "record has no action log (the episode never started, or its run "
                         "predates the logs)")
    return replay_actions(scene, record["object_category"], record["start_position"],
                          record["start_yaw"], decode_actions(record["actions"]),
                          record["geodesic_distance"], protocol.sim_config(),
                          protocol.success_distance, protocol.view_point_radius)
