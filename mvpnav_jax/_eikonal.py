"""First-order upwind Eikonal solver by Gauss-Seidel fast sweeping, with two sweep methods.

Solves ``|grad T| * speed = 1`` with ``T = 0`` on the sources, by the Godunov upwind update

    a = min(T[i-1, j], T[i+1, j]),  b = min(T[i, j-1], T[i, j+1]),  f = cell_size / speed
    T = min(a, b) + f                               if |a - b| >= f
    T = (a + b + sqrt(2 f^2 - (a - b)^2)) / 2       otherwise,

the same discretisation as first-order Fast Marching (scikit-fmm ``order=1``), so both converge to
the same discrete solution. Sweeps follow Detrixhe, Gibou and Min (J. Comput. Phys. 2013): the cells
of one diagonal do not depend on each other, so one step updates a whole diagonal, in four orders
(anti-diagonals ``i + j`` ascending and descending, diagonals ``i - j`` ascending and descending).

Two methods reach the same fixed point (``_eikonal_grid`` and ``_eikonal_strips``):

- the grid method sweeps every diagonal of the grid, one wide step each: its cost is the grid's,
  about ``4 (H + W) H`` cell updates per iteration, whatever is reachable;
- the strip method sweeps strips of rows, only over the cells that may still change: its cost
  follows the reachable cells, about ``(cells in the traversable rows' span) x sweeps``, but each step
  is narrow.

``"auto"`` takes the strip method for one map at a time (``jit``, ``lax.map``): on this project's CPU
it is the faster one on every kind of map measured, fully known houses, an agent's maps (unknown
counts as free) and an open room (docs/benchmarks.md, "Kernels"). Under ``vmap`` it takes the grid
method, whose wide steps batch in lockstep, where the strips' narrow ones would run as long as the
slowest map in the batch.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from ._eikonal_grid import solve_grid
from ._eikonal_strips import solve_strips
from ._eikonal_update import BIG

class EikonalResult(NamedTuple):
    """What :func:`eikonal_solve` returns."""

    distance: jnp.ndarray  # [H, W] travel time, +inf where unreachable
    iterations: jnp.ndarray  # i32[] iterations run (four sweeps each)
    residual: jnp.ndarray  # f32[] largest change the last check found (<= tol when converged)


METHODS = ("auto", "grid", "strips")


@functools.lru_cache(maxsize=None)
def _solver(tol: float, max_iters: int, method: str):
    """``(cost, field) -> (field, iterations, residual)`` by ``method``, batched as described in the
    module docstring."""
    if method == "grid":
        return lambda cost, field: solve_grid(cost, field, tol, max_iters)
    if method == "strips":
        return lambda cost, field: solve_strips(cost, field, tol, max_iters)

    @custom_vmap
    def solve(cost, field):
        return solve_strips(cost, field, tol, max_iters)

    @solve.def_vmap
    def _batched(axis_size, in_batched, cost, field):
        cost, field = (x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
                       for x, batched in zip((cost, field), in_batched))
        out = jax.vmap(lambda c, f: solve_grid(c, f, tol, max_iters))(cost, field)
        return out, (True, True, True)

    return solve


def sweep_inputs(traversable, sources, cell_size, speed) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(cost, field)`` both methods start from: ``f32[H, W]`` cost per cell (cell size over speed,
    ``BIG`` on blocked cells and sources) and ``f32[H, W]`` field (0 on sources, ``BIG`` elsewhere)."""
    c = jnp.asarray(cell_size, jnp.float32)
    if speed is None:
        cost = jnp.where(traversable, c, BIG)
    else:
        speed = jnp.asarray(speed, jnp.float32)
        ok = traversable & (speed > 0)
        cost = jnp.where(ok, c / jnp.where(ok, speed, 1.0), BIG)
    # Cost BIG freezes a cell: sources keep 0 (the front leaves them), blocked cells stay unreached.
    cost = jnp.where(sources, BIG, cost)
    return cost, jnp.where(sources, 0.0, BIG).astype(jnp.float32)


def eikonal_solve(
    traversable: jnp.ndarray,
    sources: jnp.ndarray,
    cell_size: float | jnp.ndarray = 1.0,
    speed: jnp.ndarray | None = None,
    *,
    tol: float = 1e-5,
    max_iters: int = 64,
    method: str = "auto",
) -> EikonalResult:
    """Travel time from ``sources`` over ``traversable`` cells, with convergence diagnostics.

    Args:
      traversable: ``bool[H, W]`` cells the front may cross.
      sources: ``bool[H, W]`` cells at time 0. A source counts even where it is not traversable (a
        goal on an obstacle): the front leaves it into its traversable neighbours.
      cell_size: metres per cell.
      speed: optional ``f32[H, W]``, the front's speed per cell (> 0; cells with speed <= 0 or NaN are
        not traversable). ``None`` means 1 everywhere, so the result is a geodesic distance in metres.
      tol: stop when one more update would change no cell by more than this (the result's units).
      max_iters: bound on iterations (four sweeps each).
      method: ``"grid"``, ``"strips"`` or ``"auto"`` (see the module docstring); static.

    Returns:
      :class:`EikonalResult`; ``distance`` is ``f32[H, W]``, 0 on sources, ``+inf`` where unreachable
      (everywhere when there is no source).
    """
    traversable = jnp.asarray(traversable, bool)
    sources = jnp.asarray(sources, bool)
    if traversable.ndim != 2 or traversable.shape != sources.shape:
        raise ValueError(
            f"eikonal: traversable {traversable.shape} and sources {sources.shape} must be the "
            "same 2-D shape"
        )
    if method not in METHODS:
        raise ValueError(f"eikonal: method {method!r} is not one of {', '.join(METHODS)}")
    u, iters, res = _solver(float(tol), int(max_iters), method)(*sweep_inputs(traversable, sources, cell_size, speed))
    return EikonalResult(jnp.where(u >= BIG * 0.5, jnp.inf, u), iters, res)


def eikonal_distance(
    traversable: jnp.ndarray,
    sources: jnp.ndarray,
    cell_size: float | jnp.ndarray = 1.0,
    speed: jnp.ndarray | None = None,
    *,
    tol: float = 1e-5,
    max_iters: int = 64,
    method: str = "auto",
) -> jnp.ndarray:
    """``f32[H, W]`` travel time from ``sources`` (see :func:`eikonal_solve` for the arguments)."""
    return eikonal_solve(
        traversable, sources, cell_size, speed, tol=tol, max_iters=max_iters, method=method
    ).distance
