"""A geodesic follower: the oracle policy that walks down a goal's distance field, then stops.

The counterpart of habitat-sim's ``ShortestPathFollower`` for sanity checks and upper bounds: it
reads the ground-truth goal field, which no honest agent may, so it is a tool for testing the
world (simulator, episodes, metrics agree with each other), never a baseline an agent is compared
with as if it perceived. Each step it STOPs once the field at its cell is below ``stop_distance``;
otherwise it looks at the ``360 / turn_angle`` headings it can reach by turning, scores each by
the field one forward step ahead (``inf`` if any point of that step is off the field's finite
region), and moves forward when its own heading is best, else turns toward the best one.

Legend: ``H, W`` grid.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from eval.world.metrics import field_at
from mvpnav_jax import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

from .simulator import SimConfig

__all__ = ["follower_action"]


def follower_action(field, origin, cell_size: float, pose, config: SimConfig = SimConfig(),
                    stop_distance: float = 0.05):
    """The follower's action (i32[]) at ``pose`` f32[3] on ``field`` f32[H, W] (grid corner
    ``origin`` f32[2]; ``cell_size`` static)."""
    turns = round(360.0 / config.turn_angle_deg)
    k = jnp.arange(turns)
    signed = jnp.where(k <= turns // 2, k, k - turns)  # turns to the left (+) or right (-)
    headings = pose[2] + signed * math.radians(config.turn_angle_deg)
    n = max(2, math.ceil(config.forward_step / (0.5 * cell_size)) + 1)
    t = jnp.linspace(0.0, config.forward_step, n)
    dirs = jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1)  # [K, 2]
    points = pose[:2] + t[None, :, None] * dirs[:, None, :]  # [K, n, 2]
    values = field_at(field[None], 0, points, origin, cell_size)
    ahead = jnp.where(jnp.all(jnp.isfinite(values), -1), values[:, -1], jnp.inf)
    best = jnp.argmin(ahead)
    here = field_at(field[None], 0, pose[:2], origin, cell_size)
    turn = jnp.where(signed[best] > 0, TURN_LEFT, TURN_RIGHT)
    move = jnp.where(best == 0, MOVE_FORWARD, turn)
    return jnp.where(here < stop_distance, STOP, move).astype(jnp.int32)
