"""First-order upwind Eikonal solver: Gauss-Seidel fast sweeping along grid diagonals.

Solves ``|grad T| * speed = 1`` with ``T = 0`` on the sources, by the Godunov upwind update

    a = min(T[i-1, j], T[i+1, j]),  b = min(T[i, j-1], T[i, j+1]),  f = cell_size / speed
    T = min(a, b) + f                               if |a - b| >= f
    T = (a + b + sqrt(2 f^2 - (a - b)^2)) / 2       otherwise,

the same discretisation as first-order Fast Marching (scikit-fmm ``order=1``), so both converge to
the same discrete solution. Sweeps follow Detrixhe, Gibou and Min (J. Comput. Phys. 2013): the cells
of one anti-diagonal ``i + j = d`` do not depend on each other, so a sweep is one ``lax.scan`` over
the ``H + W - 1`` anti-diagonals of a skewed copy of the grid, each step updating a whole diagonal.
Four sweep orders (anti-diagonals ascending and descending, on the grid and its mirror image) make
one iteration; iterations repeat until no cell changes by more than ``tol``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Stand-in for +inf inside the solver: keeps a - b finite where both neighbours are unreached.
_BIG = jnp.float32(1e10)


class EikonalResult(NamedTuple):
    """What :func:`eikonal_solve` returns."""

    distance: jnp.ndarray  # [H, W] travel time, +inf where unreachable
    iterations: jnp.ndarray  # i32[] iterations run (four sweeps each)
    residual: jnp.ndarray  # f32[] largest change in the last iteration


def _skew_indices(h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gather indices between a ``[H, W]`` grid and its ``[H+W-1, H]`` anti-diagonal layout.

    Row ``d`` of the skewed layout holds the cells ``(i, d - i)``; ``valid`` marks the real ones.
    """
    d = np.arange(h + w - 1)[:, None]
    i = np.arange(h)[None, :]
    j = d - i
    valid = (j >= 0) & (j < w)
    flat = np.where(valid, i * w + np.clip(j, 0, w - 1), 0)
    d_of = np.arange(h)[:, None] + np.arange(w)[None, :]  # [H, W] the diagonal of each cell
    return flat, valid, d_of


def _godunov(a: jnp.ndarray, b: jnp.ndarray, f: jnp.ndarray) -> jnp.ndarray:
    diff = a - b
    disc = 2.0 * f * f - diff * diff
    two_sided = 0.5 * (a + b + jnp.sqrt(jnp.maximum(disc, 0.0)))
    return jnp.where(jnp.abs(diff) >= f, jnp.minimum(a, b) + f, two_sided)


def _sweep(s: jnp.ndarray, cost: jnp.ndarray, reverse: bool) -> jnp.ndarray:
    """One Gauss-Seidel sweep over the rows (anti-diagonals) of a skewed field ``s f32[D, H]``."""
    big_row = jnp.full((1, s.shape[1]), _BIG, s.dtype)
    prev_rows = jnp.concatenate([big_row, s[:-1]], axis=0)  # s[d-1]
    next_rows = jnp.concatenate([s[1:], big_row], axis=0)  # s[d+1]
    far_rows = prev_rows if reverse else next_rows  # the old neighbour diagonal
    big = jnp.full((1,), _BIG, s.dtype)

    def step(fresh, xs):
        old, far, f = xs
        # In diagonal d the neighbours of cell i are (i-1) and (i) on one adjacent diagonal and
        # (i) and (i+1) on the other; which side is "fresh" depends on the direction.
        lo, hi = (far, fresh) if reverse else (fresh, far)
        # lo = diagonal d-1, hi = diagonal d+1.
        a = jnp.minimum(jnp.concatenate([big, lo[:-1]]), jnp.concatenate([hi[1:], big]))
        b = jnp.minimum(lo, hi)
        new = jnp.minimum(old, _godunov(a, b, f))
        return new, new

    init = big_row[0]
    _, out = jax.lax.scan(step, init, (s, far_rows, cost), reverse=reverse)
    return out


def eikonal_solve(
    traversable: jnp.ndarray,
    sources: jnp.ndarray,
    cell_size: float | jnp.ndarray = 1.0,
    speed: jnp.ndarray | None = None,
    *,
    tol: float = 1e-5,
    max_iters: int = 64,
) -> EikonalResult:
    """Travel time from ``sources`` over ``traversable`` cells, with convergence diagnostics.

    Args:
      traversable: ``bool[H, W]`` cells the front may cross.
      sources: ``bool[H, W]`` cells at time 0. A source counts even where it is not traversable (a
        goal on an obstacle): the front leaves it into its traversable neighbours.
      cell_size: metres per cell.
      speed: optional ``f32[H, W]``, the front's speed per cell (> 0; cells with speed <= 0 or NaN are
        not traversable). ``None`` means 1 everywhere, so the result is a geodesic distance in metres.
      tol: stop when no cell changed by more than this (in the result's units) over an iteration.
      max_iters: bound on iterations (four sweeps each).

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
    h, w = traversable.shape
    c = jnp.asarray(cell_size, jnp.float32)
    if speed is None:
        cost = jnp.where(traversable, c, _BIG)
    else:
        speed = jnp.asarray(speed, jnp.float32)
        ok = traversable & (speed > 0)
        cost = jnp.where(ok, c / jnp.where(ok, speed, 1.0), _BIG)
    # Sources keep 0: a zero-cost update can never lower them, and cost _BIG keeps them fixed.
    cost = jnp.where(sources, _BIG, cost)
    field = jnp.where(sources, 0.0, _BIG).astype(jnp.float32)

    flat, valid, d_of = _skew_indices(h, w)
    cols = np.arange(h)[None, :]

    def skew(x, pad):
        return jnp.where(valid, x.reshape(-1)[flat], pad)

    def unskew(s):
        return s[d_of, np.broadcast_to(np.arange(h)[:, None], (h, w))]

    costs = (skew(cost, _BIG), skew(cost[:, ::-1], _BIG))
    del cols

    def iteration(u):
        s = skew(u, _BIG)
        s = _sweep(s, costs[0], reverse=False)
        s = _sweep(s, costs[0], reverse=True)
        m = skew(unskew(s)[:, ::-1], _BIG)
        m = _sweep(m, costs[1], reverse=False)
        m = _sweep(m, costs[1], reverse=True)
        return unskew(m)[:, ::-1]

    def cond(carry):
        _, it, res = carry
        return (it < max_iters) & (res > tol)

    def body(carry):
        u, it, _ = carry
        new = iteration(u)
        reached = new < _BIG * 0.5
        res = jnp.max(jnp.where(reached, u - new, 0.0))
        return new, it + 1, res

    u, iters, res = jax.lax.while_loop(
        cond, body, (field, jnp.int32(0), jnp.float32(jnp.inf))
    )
    dist = jnp.where(u >= _BIG * 0.5, jnp.inf, u)
    return EikonalResult(dist, iters, res)


def eikonal_distance(
    traversable: jnp.ndarray,
    sources: jnp.ndarray,
    cell_size: float | jnp.ndarray = 1.0,
    speed: jnp.ndarray | None = None,
    *,
    tol: float = 1e-5,
    max_iters: int = 64,
) -> jnp.ndarray:
    """``f32[H, W]`` travel time from ``sources`` (see :func:`eikonal_solve` for the arguments)."""
    return eikonal_solve(
        traversable, sources, cell_size, speed, tol=tol, max_iters=max_iters
    ).distance
