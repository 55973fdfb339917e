"""The value map's tuning objective: the expected cost of a soft midterm goal over recorded
decisions, differentiable in the eight continuous :class:`PlannerParams` of the MVM.

A stage decision (``eval.agent.decision_records``) is the planner's inputs at one stage. Its value
map is the planner's own, layer by layer (:func:`entity_attraction`, :func:`exploration_reward`,
:func:`directional_gain`, :func:`traversability_layer`: the formulas unchanged), evaluated at the
cells a midterm goal can be (``live``: known free cells ahead of the agent, at least
``min_goal_distance`` away, where ``Phi_total`` can be positive; elsewhere it is 0 whatever the
parameters) from what no parameter changes, computed once: each cell's distances to the nearest
frontier, obstacle and unknown cell and its bearing from the agent. A decision's live cells are a
row of ``DecisionCells`` (padded to the group's longest), so decisions of any map size share a
few compiled shapes and nothing is computed for cells that cannot matter. The argmax over the
live cells becomes a distribution

    p_j = softmax_j((Phi_j - Phi_max) / (tau * Phi_max))      over the live cells j,

``Phi_max`` the decision's best value (its gradient flows through the best cell), so ``tau`` is
relative: a cell 10% below the best weighs ``exp(-0.1 / tau)`` of it whatever the decision's
scale (fused values range over orders of magnitude between explore and find stages). As
``tau -> 0`` ``p`` tends to the planner's argmax (:func:`soft_midterm_goal` with a relative
temperature). A decision's loss is ``sum_j p_j cost_j``, each cell's cost given by the caller:
``mvpnav tune``
uses one minus the progress rate of a midterm goal at cell j,
``1 - (D(agent, goal) - D(j, goal)) / D(agent, j)`` on the true navigable map (privileged,
offline only; ``eval.tune.decision_data``).

The parameters are optimised unconstrained: each tuned value is
``lo * (hi / lo) ** sigmoid(u)`` between its bounds (``TUNING_BOUNDS``): positive, log-uniform in
the middle (a step changes a length or a rate by a factor, not an amount), and kept where the
paper's formulas mean something.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._types import Entities, PlannerParams
from ._value_map import directional_gain, entity_attraction, exploration_reward
from ._value_map import traversability_layer

# name: (lower, upper) bound of the tuned value
TUNING_BOUNDS = {
    # the directional layer is cut at +-90 degrees: a wider spread only flattens it
    "sigma_theta": (math.radians(3.0), math.radians(90.0)),
    "k_obstacle": (0.05, 20.0),  # per metre
    "k_unknown": (0.05, 20.0),
    # an explored entity weighs less than a new one (which weighs 1): the paper's eta
    "eta_explored": (0.01, 1.0),
    "sigma_extent": (0.1, 10.0),
    "sigma_min": (0.02, 3.0),  # metres
    # the semantic layer is clipped at 1: a larger peak only flattens the reward's top
    "explore_weight": (0.01, 1.0),
    "explore_sigma": (0.05, 10.0),  # metres
}
TUNED = tuple(TUNING_BOUNDS)


def constrain_params(u: dict, base: PlannerParams) -> PlannerParams:
    """``base`` with each ``TUNED`` field set from its unconstrained ``u[name]`` f32[]."""
    values = {}
    for name, (lo, hi) in TUNING_BOUNDS.items():
        values[name] = lo * (hi / lo) ** jax.nn.sigmoid(u[name])
    return base.replace(**values)


def unconstrain_params(params: PlannerParams) -> dict:
    """The unconstrained ``u`` whose :func:`constrain_params` gives ``params``' tuned values.

    Raises:
      ValueError: a value outside its bound, naming it.
    """
    u = {}
    for name, (lo, hi) in TUNING_BOUNDS.items():
        v = float(getattr(params, name))
        if not lo < v < hi and not math.isclose(v, hi) and not math.isclose(v, lo):
            raise ValueError(f"planner {name} = {v:g} is outside the tuning bounds "
                             f"[{lo:g}, {hi:g}]")
        s = min(max(math.log(v / lo) / math.log(hi / lo), 1e-4), 1 - 1e-4)
        u[name] = jnp.float32(math.log(s / (1 - s)))
    return u


class DecisionCells(NamedTuple):
    """The live cells of D decisions, at most L each (padding cells have ``live`` False), and
    each decision's entities (N slots). Padding decisions have ``weight`` 0.

    Attributes:
      xy: f32[D, L, 2] each cell's centre (x, y) in its decision's map frame.
      d_frontier, d_obstacle, d_unknown: f32[D, L] metres to the nearest frontier, obstacle and
        unknown cell of the decision's map.
      dtheta: f32[D, L] the cell's bearing from the agent minus the decision's heading, wrapped.
      cost: f32[D, L] the cell's cost; live: bool[D, L] a cell (not padding).
      entities: :class:`Entities`, leaves [D, N, ...] (map frame).
      explore: f32[D] the exploration gate; weight: f32[D] 1 for a decision, 0 for padding.
    """

    xy: jax.Array
    d_frontier: jax.Array
    d_obstacle: jax.Array
    d_unknown: jax.Array
    dtheta: jax.Array
    cost: jax.Array
    live: jax.Array
    entities: Entities
    explore: jax.Array
    weight: jax.Array


def cell_values(params: PlannerParams, cells: DecisionCells) -> jax.Array:
    """``f32[D, L]``: ``Phi_total`` at each cell under ``params`` (the planner's layers)."""
    own = jax.tree_util.tree_map(lambda x: x[:, None], cells.entities)  # [D, 1, N, ...]
    attraction = entity_attraction(cells.xy, own, params)
    reward = cells.explore[:, None] * exploration_reward(cells.d_frontier, params)
    semantic = jnp.minimum(attraction + reward, 1.0)
    directional = directional_gain(cells.dtheta, params)
    return semantic * directional * traversability_layer(cells.d_obstacle, cells.d_unknown,
                                                         params)


def soft_goal_cost(total: jax.Array, live: jax.Array, cost: jax.Array,
                   temperature) -> jax.Array:
    """``f32[...]``: ``sum_j p_j cost_j`` over the last axis, ``p`` the relative-temperature
    softmax of ``total`` over the ``live`` cells (module docstring)."""
    t_max = jnp.maximum(jnp.max(jnp.where(live, total, -jnp.inf), axis=-1, keepdims=True), 1e-12)
    # a dead cell's logit is -inf, set after the division: its own would have an infinite
    # derivative in t_max (times a zero weight: NaN)
    z = (jnp.where(live, total, t_max) - t_max) / (temperature * t_max)
    p = jax.nn.softmax(jnp.where(live, z, -jnp.inf), axis=-1)
    return jnp.sum(p * jnp.where(live, cost, 0.0), axis=-1)


def hard_goal_cost(total: jax.Array, live: jax.Array, cost: jax.Array) -> jax.Array:
    """``f32[...]``: the cost of the planner's own choice, the live cell (first along the last
    axis) where ``total`` is largest."""
    best = jnp.argmax(jnp.where(live, total, -jnp.inf), axis=-1)
    return jnp.take_along_axis(cost, best[..., None], axis=-1)[..., 0]


def decision_costs(params: PlannerParams, cells: DecisionCells,
                   temperature) -> tuple[jax.Array, jax.Array]:
    """(soft f32[D], hard f32[D]) goal costs of ``cells``' decisions under ``params``."""
    total = cell_values(params, cells)
    return (soft_goal_cost(total, cells.live, cells.cost, temperature),
            hard_goal_cost(total, cells.live, cells.cost))


def tuning_loss(u: dict, base: PlannerParams, groups, temperature) -> jax.Array:
    """``f32[]``: the mean soft goal cost over every decision of ``groups`` (a sequence of
    :class:`DecisionCells`) under ``constrain_params(u, base)``."""
    params = constrain_params(u, base)
    total, count = 0.0, 0.0
    for cells in groups:
        soft, _ = decision_costs(params, cells, temperature)
        total = total + jnp.sum(cells.weight * soft)
        count = count + jnp.sum(cells.weight)
    return total / jnp.maximum(count, 1.0)
