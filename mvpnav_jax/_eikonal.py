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
one iteration; iterations repeat until one more update would change no cell by more than ``tol``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Stand-in for +inf inside the solver: keeps a - b finite where both neighbours are unreached.
_BIG = np.float32(1e10)


class EikonalResult(NamedTuple):
    """What :func:`eikonal_solve` returns."""

    distance: jnp.ndarray  # [H, W] travel time, +inf where unreachable
    iterations: jnp.ndarray  # i32[] iterations run (four sweeps each)
    residual: jnp.ndarray  # f32[] largest change one more update would make


def _skew(x: jnp.ndarray, pad) -> jnp.ndarray:
    """``[H, W]`` to its ``[H+W-1, H]`` anti-diagonal layout: ``out[d, i] = x[i, d - i]``.

    A shear by reshaping, no gather: with every row padded to ``W + H`` and the whole read back
    with rows of ``W + H - 1``, element ``(i, j)`` lands in column ``i + j``. Cells off the grid
    (``d - i`` outside ``[0, W)``) read ``pad``.
    """
    h, w = x.shape
    padded = jnp.pad(x, ((0, 0), (0, h)), constant_values=pad).reshape(-1)
    return padded[: h * (w + h - 1)].reshape(h, w + h - 1).T


def _unskew(s: jnp.ndarray, w: int) -> jnp.ndarray:
    """Inverse of :func:`_skew`: ``[H+W-1, H]`` back to ``[H, W]``."""
    d, h = s.shape
    flat = jnp.pad(s.T.reshape(-1), (0, h))
    return flat.reshape(h, d + 1)[:, :w]


def _godunov(a: jnp.ndarray, b: jnp.ndarray, f: jnp.ndarray) -> jnp.ndarray:
    diff = a - b
    disc = 2.0 * f * f - diff * diff
    two_sided = 0.5 * (a + b + jnp.sqrt(jnp.maximum(disc, 0.0)))
    return jnp.where(jnp.abs(diff) >= f, jnp.minimum(a, b) + f, two_sided)


def _update_residual(u: jnp.ndarray, cost: jnp.ndarray) -> jnp.ndarray:
    """``f32[]``: the largest decrease one more update of every cell at once would make.

    Zero exactly when ``u`` is a fixed point of the update, which is when a further Gauss-Seidel
    iteration would change nothing; far cheaper than running that iteration to find out.
    """
    p = jnp.pad(u, 1, constant_values=_BIG)
    a = jnp.minimum(p[:-2, 1:-1], p[2:, 1:-1])
    b = jnp.minimum(p[1:-1, :-2], p[1:-1, 2:])
    new = jnp.minimum(u, _godunov(a, b, cost))
    return jnp.max(jnp.where(new < _BIG * 0.5, u - new, 0.0))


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
      tol: stop when one more update would change no cell by more than this (the result's units).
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

    costs = (_skew(cost, _BIG), _skew(cost[:, ::-1], _BIG))

    def iteration(u):
        s = _sweep(_skew(u, _BIG), costs[0], reverse=False)
        s = _sweep(s, costs[0], reverse=True)
        m = _sweep(_skew(_unskew(s, w)[:, ::-1], _BIG), costs[1], reverse=False)
        m = _sweep(m, costs[1], reverse=True)
        return _unskew(m, w)[:, ::-1]

    def cond(carry):
        _, it, res = carry
        return (it < max_iters) & (res > tol)

    def body(carry):
        u, it, _ = carry
        new = iteration(u)
        return new, it + 1, _update_residual(new, cost)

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
