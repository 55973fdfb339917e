"""Eikonal sweeps over the whole grid: the dense method, one diagonal of the grid per step.

Every iteration sweeps all ``H + W - 1`` anti-diagonals four times (ascending and descending, on the
grid and its mirror image), each a ``lax.scan`` step that updates a whole diagonal at once, then
checks whether one more update would change any cell. Its cost is the grid's whatever is reachable,
but each step is one wide vector operation: the better method when most of the grid is open (an
agent's map where unknown cells count as free) and under ``vmap``, where every map moves in lockstep.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._eikonal_update import BIG, godunov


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


def _update_residual(u: jnp.ndarray, cost: jnp.ndarray) -> jnp.ndarray:
    """``f32[]``: the largest decrease one more update of every cell at once would make.

    Zero exactly when ``u`` is a fixed point of the update, which is when a further Gauss-Seidel
    iteration would change nothing; far cheaper than running that iteration to find out.
    """
    p = jnp.pad(u, 1, constant_values=BIG)
    a = jnp.minimum(p[:-2, 1:-1], p[2:, 1:-1])
    b = jnp.minimum(p[1:-1, :-2], p[1:-1, 2:])
    new = jnp.minimum(u, godunov(a, b, cost))
    return jnp.max(jnp.where(new < BIG * 0.5, u - new, 0.0))


def _sweep(s: jnp.ndarray, cost: jnp.ndarray, reverse: bool) -> jnp.ndarray:
    """One Gauss-Seidel sweep over the rows (anti-diagonals) of a skewed field ``s f32[D, H]``."""
    big_row = jnp.full((1, s.shape[1]), BIG, s.dtype)
    prev_rows = jnp.concatenate([big_row, s[:-1]], axis=0)  # s[d-1]
    next_rows = jnp.concatenate([s[1:], big_row], axis=0)  # s[d+1]
    far_rows = prev_rows if reverse else next_rows  # the old neighbour diagonal
    big = jnp.full((1,), BIG, s.dtype)

    def step(fresh, xs):
        old, far, f = xs
        # In diagonal d the neighbours of cell i are (i-1) and (i) on one adjacent diagonal and
        # (i) and (i+1) on the other; which side is "fresh" depends on the direction.
        lo, hi = (far, fresh) if reverse else (fresh, far)
        # lo = diagonal d-1, hi = diagonal d+1.
        a = jnp.minimum(jnp.concatenate([big, lo[:-1]]), jnp.concatenate([hi[1:], big]))
        b = jnp.minimum(lo, hi)
        new = jnp.minimum(old, godunov(a, b, f))
        return new, new

    init = big_row[0]
    _, out = jax.lax.scan(step, init, (s, far_rows, cost), reverse=reverse)
    return out


def solve_grid(cost: jnp.ndarray, field: jnp.ndarray, tol: float, max_iters: int):
    """``(field, iterations, residual)`` from ``field f32[H, W]`` (0 on sources, ``BIG`` elsewhere)
    and ``cost f32[H, W]`` (``BIG`` on blocked cells and sources); stops when one more update would
    change no cell by more than ``tol``."""
    w = cost.shape[1]
    costs = (_skew(cost, BIG), _skew(cost[:, ::-1], BIG))

    def iteration(u):
        s = _sweep(_skew(u, BIG), costs[0], reverse=False)
        s = _sweep(s, costs[0], reverse=True)
        m = _sweep(_skew(_unskew(s, w)[:, ::-1], BIG), costs[1], reverse=False)
        m = _sweep(m, costs[1], reverse=True)
        return _unskew(m, w)[:, ::-1]

    def cond(carry):
        _, it, res = carry
        return (it < max_iters) & (res > tol)

    def body(carry):
        u, it, _ = carry
        new = iteration(u)
        return new, it + 1, _update_residual(new, cost)

    return jax.lax.while_loop(cond, body, (field, jnp.int32(0), jnp.float32(jnp.inf)))
