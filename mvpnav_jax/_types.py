"""Pytrees that cross the planner's API: swept hyperparameters, GSSL entities, value layers."""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


def _pytree_dataclass(cls):
    """A frozen dataclass registered as a pytree whose fields are all leaves."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree_dataclass
class PlannerParams:
    """The planner's hyperparameters, each a scalar leaf, so a sweep is a ``vmap`` over params.

    Defaults follow the paper (Sec. Multi-layer Value Map Planning and Experiments) where it gives a
    value, and the authors' public release (``BorisXwy/MVP-Nav``) where the paper is silent.
    Distances are metres, angles radians.

    Attributes:
      sigma_theta: spread of the directional layer (release: 30 degrees).
      k_obstacle: traversability distance penalty for obstacles (paper: 1.0 per metre).
      k_unknown: traversability distance penalty for unknown cells (paper: 0.5 per metre).
      eta_explored: semantic weight of an already explored entity (paper: 0.5; new ones have 1).
      sigma_extent: an entity's Gaussian sigma is ``sigma_extent`` times half its footprint diagonal.
      sigma_min: lower bound on an entity's sigma.
      explore_weight: peak exploration reward near frontiers, added to the semantic layer in explore
        mode (the paper's "exploration rewards").
      explore_sigma: width of the exploration reward around frontier cells.
      replan_radius: epsilon, reasoning for the next stage starts within this distance of g_mid (3 m).
      window_radius: half side of the square sliding window of the local solve.
      turn_angle: one TURN_LEFT / TURN_RIGHT (paper's experiments: 30 degrees).
      forward_step: one MOVE_FORWARD (0.25 m).
      stop_radius: STOP when the agent is this close to g_mid (straight-line distance).
      stg_lookahead: the short-term goal is the best cell within this distance of the agent.
      min_speed: the local solve's front speed near obstacles is ``1 - exp(-k_obstacle d)``, at least this.
      min_goal_distance: g_mid is the best cell at least this far from the agent. A level camera at
        0.88 m sees the floor from about 1.5 m on, so the cells at the agent's feet stay unknown
        and form a frontier that would otherwise hold the argmax (not in the paper).
    """

    sigma_theta: jax.Array = math.radians(30.0)
    k_obstacle: jax.Array = 1.0
    k_unknown: jax.Array = 0.5
    eta_explored: jax.Array = 0.5
    sigma_extent: jax.Array = 1.0
    sigma_min: jax.Array = 0.25
    explore_weight: jax.Array = 0.5
    explore_sigma: jax.Array = 1.0
    replan_radius: jax.Array = 3.0
    window_radius: jax.Array = 1.5
    turn_angle: jax.Array = math.radians(30.0)
    forward_step: jax.Array = 0.25
    stop_radius: jax.Array = 0.25
    stg_lookahead: jax.Array = 0.5
    min_speed: jax.Array = 0.1
    min_goal_distance: jax.Array = 1.0

    def replace(self, **changes) -> "PlannerParams":
        """A copy with the given fields changed; an unknown name raises ``TypeError`` naming it."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"PlannerParams has no field {unknown[0]!r}; known: {sorted(known)}")
        return dataclasses.replace(self, **changes)

    def as_arrays(self) -> "PlannerParams":
        """The same params with every leaf a ``float32`` array (what a ``vmap`` stacks)."""
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), self)


@_pytree_dataclass
class Entities:
    """GSSL entities padded to a fixed capacity ``N``; slots with ``valid == False`` are ignored.

    Attributes:
      center: ``f32[N, 2]`` projected centre ``(x, y)`` in metres.
      extent: ``f32[N, 2]`` footprint size ``(x, y)`` in metres.
      score: ``f32[N]`` the reasoning backend's alpha in ``[0, 1]``.
      explored: ``bool[N]`` already visited (eta = ``eta_explored``) or new (eta = 1).
      valid: ``bool[N]`` occupied slot.
    """

    center: jax.Array
    extent: jax.Array
    score: jax.Array
    explored: jax.Array
    valid: jax.Array

    @classmethod
    def empty(cls, capacity: int) -> "Entities":
        """``capacity`` invalid slots."""
        return cls(
            center=jnp.zeros((capacity, 2), jnp.float32),
            extent=jnp.zeros((capacity, 2), jnp.float32),
            score=jnp.zeros((capacity,), jnp.float32),
            explored=jnp.zeros((capacity,), bool),
            valid=jnp.zeros((capacity,), bool),
        )

    @classmethod
    def from_lists(cls, centers, extents, scores, explored=None, capacity: int | None = None):
        """Entities from per-entity sequences, padded with invalid slots to ``capacity``."""
        n = len(scores)
        capacity = n if capacity is None else capacity
        if capacity < n:
            raise ValueError(f"Entities capacity {capacity} is below the {n} entities given")
        pad = capacity - n
        explored = [False] * n if explored is None else list(explored)
        return cls(
            center=jnp.pad(jnp.asarray(centers, jnp.float32).reshape(n, 2), ((0, pad), (0, 0))),
            extent=jnp.pad(jnp.asarray(extents, jnp.float32).reshape(n, 2), ((0, pad), (0, 0))),
            score=jnp.pad(jnp.asarray(scores, jnp.float32).reshape(n), (0, pad)),
            explored=jnp.pad(jnp.asarray(explored, bool).reshape(n), (0, pad)),
            valid=jnp.arange(capacity) < n,
        )


class ValueLayers(NamedTuple):
    """The multi-layer value map; every field is ``f32[H, W]``."""

    semantic: jax.Array  # [H, W] Phi_sem in [0, 1]
    directional: jax.Array  # [H, W] Phi_dir in [0, 1]
    traversability: jax.Array  # [H, W] Phi_trav in [0, 1)
    total: jax.Array  # [H, W] Phi_sem * Phi_dir * Phi_trav
