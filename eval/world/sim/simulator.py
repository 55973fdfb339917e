"""The ObjectNav simulator: pure, vmappable ``reset`` and ``step`` over the navigable map.

Habitat's discrete action space (``mvpnav_jax`` STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3)
with habitat-sim's move semantics without sliding: a forward step whose swept segment leaves the
navigable map is not taken at all (the agent stays where it was) and counts as a collision. Turns
never collide. An episode is over once STOP is called or after ``max_steps`` actions (STOP counts
as an action, as in habitat-lab); later actions leave the state unchanged.

Legend: ``B`` episodes; arrays come from ``SceneArrays`` (``S`` scenes, grid ``H, W``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from mvpnav_jax import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

from .scene_arrays import SceneArrays

__all__ = ["SimConfig", "SimState", "reset", "step", "is_navigable"]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The action geometry and episode length (static: hashable, passed to ``jit`` as such).

    Attributes:
      forward_step: metres per MOVE_FORWARD (habitat-lab ObjectNav: 0.25).
      turn_angle_deg: degrees per TURN_LEFT / TURN_RIGHT (habitat-lab: 30; the authors' release
        preset: 10).
      max_steps: actions per episode, STOP included (habitat-lab ObjectNav: 500).
    """

    forward_step: float = 0.25
    turn_angle_deg: float = 30.0
    max_steps: int = 500

    def __post_init__(self):
        if not self.forward_step > 0 or not self.turn_angle_deg > 0 or self.max_steps < 1:
            raise ValueError(f"SimConfig needs positive forward_step, turn_angle_deg and max_steps: {self}")


@dataclasses.dataclass(frozen=True)
class SimState:
    """One episode's simulator state (a pytree; batch it with a leading ``B`` axis).

    Attributes:
      scene: i32[], index into the ``SceneArrays`` stack.
      position: f32[2], the agent's (x, y) in metres.
      yaw: f32[], heading in radians, counter-clockwise from +x, wrapped to (-pi, pi].
      num_steps: i32[], actions taken.
      called_stop: bool[], STOP was called.
      done: bool[], the episode is over (STOP or the step limit).
      path_length: f32[], metres travelled.
      collisions: i32[], forward steps refused by an obstacle.
      collided: bool[], whether the last action collided.
    """

    scene: jax.Array
    position: jax.Array
    yaw: jax.Array
    num_steps: jax.Array
    called_stop: jax.Array
    done: jax.Array
    path_length: jax.Array
    collisions: jax.Array
    collided: jax.Array

    @property
    def pose(self) -> jax.Array:
        """f32[..., 3]: (x, y, yaw), what the renderer and the planner take."""
        return jnp.concatenate([self.position, self.yaw[..., None]], axis=-1)


jax.tree_util.register_dataclass(
    SimState, data_fields=[f.name for f in dataclasses.fields(SimState)], meta_fields=[]
)


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def is_navigable(arrays: SceneArrays, scene: jax.Array, xy: jax.Array) -> jax.Array:
    """bool[...]: whether points ``xy`` f32[..., 2] lie in navigable cells of scene ``scene``
    (outside the grid is not navigable)."""
    ij = jnp.floor((xy[..., ::-1] - arrays.origin[scene][::-1]) / arrays.cell_size).astype(jnp.int32)
    H, W = arrays.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < H) & (ij[..., 1] >= 0) & (ij[..., 1] < W)
    i = jnp.clip(ij[..., 0], 0, H - 1)
    j = jnp.clip(ij[..., 1], 0, W - 1)
    return inside & arrays.navigable[scene, i, j]


def reset(scene: jax.Array, position: jax.Array, yaw: jax.Array) -> SimState:
    """The state at an episode's start: ``scene`` i32[], ``position`` f32[2], ``yaw`` f32[]."""
    zero_i = jnp.zeros((), jnp.int32)
    false = jnp.zeros((), bool)
    return SimState(
        scene=jnp.asarray(scene, jnp.int32),
        position=jnp.asarray(position, jnp.float32),
        yaw=_wrap(jnp.asarray(yaw, jnp.float32)),
        num_steps=zero_i, called_stop=false, done=false,
        path_length=jnp.zeros((), jnp.float32), collisions=zero_i, collided=false,
    )


def step(arrays: SceneArrays, state: SimState, action: jax.Array,
         config: SimConfig = SimConfig()) -> SimState:
    """Apply one action (i32[]) to one episode; a finished episode is returned unchanged.

    The forward move is checked at points every half cell along its segment, end points included,
    so no step can cut through a wall or a corner of the navigable map.
    """
    action = jnp.asarray(action, jnp.int32)
    heading = jnp.stack([jnp.cos(state.yaw), jnp.sin(state.yaw)])
    n = max(2, math.ceil(config.forward_step / (0.5 * arrays.cell_size)) + 1)
    t = jnp.linspace(0.0, config.forward_step, n)
    samples = state.position + t[:, None] * heading
    clear = jnp.all(is_navigable(arrays, state.scene, samples))

    forward = action == MOVE_FORWARD
    moved = forward & clear
    collided = forward & ~clear
    turn = math.radians(config.turn_angle_deg)
    dyaw = jnp.where(action == TURN_LEFT, turn, jnp.where(action == TURN_RIGHT, -turn, 0.0))
    num_steps = state.num_steps + 1
    called_stop = action == STOP
    new = SimState(
        scene=state.scene,
        position=jnp.where(moved, samples[-1], state.position),
        yaw=_wrap(state.yaw + dyaw),
        num_steps=num_steps,
        called_stop=called_stop,
        done=called_stop | (num_steps >= config.max_steps),
        path_length=state.path_length + jnp.where(moved, config.forward_step, 0.0),
        collisions=state.collisions + collided.astype(jnp.int32),
        collided=collided,
    )
    return jax.tree.map(lambda old, nu: jnp.where(state.done, old, nu), state, new)
