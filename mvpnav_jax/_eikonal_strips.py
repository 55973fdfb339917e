"""Eikonal sweeps in strips, only where the front can still change something.

The grid is cut into strips of ``STRIP`` rows. A sweep visits the strips in its order and, in each,
only the diagonals from the first cell that may be out of date to where the front stops changing
anything. Each strip keeps the column interval of its cells that may be out of date: at first those
next to a source; afterwards those next to a cell that changed (in the strip or across its border).
A strip with an empty interval is skipped, and the solve ends after the first sweep that changes
nothing, when every cell is a fixed point of the update (the "locking" of Bak, McLaughlin and Renzi,
J. Comput. Phys. 2010, per strip). Blocked and unreachable regions are never swept, so a house on a
large grid costs what its reachable part costs.

Inside a strip the field is sheared (each row shifted by its index, right for anti-diagonals, left
for diagonals) so that a diagonal is one column, and the columns are updated in place in chunks of
``CHUNK``: a loop whose trip count is static is what lets XLA update in place, and the test whether
a chunk changed anything lives in the loop's condition, where reading the field costs no copy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._eikonal_update import BIG, godunov

# Measured on this project's 480x480 maps (docs/benchmarks.md, "Kernels"): strips of 16 rows beat
# 8, 12, 24, 32 and 48 by 1.1x to 1.8x; chunks of 4 to 32 diagonals differ by 10% at most.
STRIP = 16  # rows per strip
CHUNK = 16  # diagonals per in-place inner loop (fewer on a grid too narrow for them)


def _shear(x: jnp.ndarray, diagonals) -> jnp.ndarray:
    """``[R, W]`` strip to ``[R, W + R + 1]`` with each diagonal in one column.

    Anti-diagonals: ``out[r, r + c + 1] = x[r, c]``. Diagonals (``diagonals`` True):
    ``out[r, c + R - r] = x[r, c]``. Columns 0 and ``W + R`` and the cells off the strip hold ``BIG``.
    One in-place write per row, in a loop (unrolled, it compiles 3x slower and runs no faster): a
    pad and reshape to the anti-diagonal layout lowers to a loop that computes each cell's source
    index, 5x to 7x slower (60 to 85 us against 12 us for a 34x480 strip here).
    """
    r, w = x.shape

    def row(i, out):
        start = r - i if diagonals else i + 1
        return jax.lax.dynamic_update_slice(out, x[i][None], (i, start))

    return jax.lax.fori_loop(0, r, row, jnp.full((r, w + r + 1), BIG, x.dtype))


def _unshear(s: jnp.ndarray, w: int, diagonals) -> jnp.ndarray:
    """Inverse of :func:`_shear`: ``[R, W + R + 1]`` back to ``[R, W]``, by slicing the flat strip
    so that each row's cells start a row of a reshape (row by row slices cost 3x to 5x more)."""
    r = s.shape[0]
    flat = s.reshape(-1)
    if diagonals:
        return flat[r: r + r * (w + r)].reshape(r, w + r)[:, :w]
    return jnp.pad(flat[1:], (0, r + 1)).reshape(r, w + r + 2)[:, :w]


def _intervals(mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(lo, hi)`` of the True entries of each row of ``bool[..., W]``; ``lo > hi`` where none."""
    w = mask.shape[-1]
    idx = jnp.arange(w, dtype=jnp.int32)
    return jnp.min(jnp.where(mask, idx, w), -1), jnp.max(jnp.where(mask, idx, -1), -1)


def solve_strips(cost: jnp.ndarray, field: jnp.ndarray, tol: float, max_iters: int):
    """``(field, iterations, residual)``, like :func:`solve_grid`; stops after a sweep that changes
    no cell by more than ``tol``."""
    h, w = cost.shape
    s_rows = min(STRIP, h)
    n = -(-h // s_rows)
    r_rows = s_rows + 2  # a strip with the row above and the row below
    width = w + r_rows + 1  # sheared strip
    chunk_cols = min(CHUNK, width - 2)
    pad_rows = ((1, n * s_rows + 1 - h), (0, 0))
    sources = field == 0
    field = jnp.pad(field, pad_rows, constant_values=BIG)
    cost = jnp.pad(cost, pad_rows, constant_values=BIG)

    # Out of date at the start: the cells next to a source, in its strip and the ones beside.
    src = jnp.pad(sources, ((0, n * s_rows - h), (0, 0))).reshape(n, s_rows, w).any(1)
    near = src | jnp.pad(src[1:], ((0, 1), (0, 0))) | jnp.pad(src[:-1], ((1, 0), (0, 0)))
    near = near | jnp.pad(near[:, 1:], ((0, 0), (0, 1))) | jnp.pad(near[:, :-1], ((0, 0), (1, 0)))
    lo0, hi0 = _intervals(near)
    strips = jnp.arange(n, dtype=jnp.int32)

    def next_strip(lo, hi, after, down):
        """The next strip after ``after`` in the sweep's order with cells out of date (or off the end)."""
        due = lo <= hi
        below = jnp.min(jnp.where(due & (strips > after), strips, n))
        above = jnp.max(jnp.where(due & (strips < after), strips, -1))
        return jnp.where(down, below, above)

    def update_column(a_s, c_s, q, diagonals):
        """One diagonal (column ``q`` of the sheared strip ``a_s``) updated in place."""
        left = jax.lax.dynamic_slice(a_s, (0, q - 1), (r_rows, 1))[:, 0]
        right = jax.lax.dynamic_slice(a_s, (0, q + 1), (r_rows, 1))[:, 0]
        old = jax.lax.dynamic_slice(a_s, (1, q), (s_rows, 1))[:, 0]
        f = jax.lax.dynamic_slice(c_s, (1, q), (s_rows, 1))[:, 0]
        # The cell's upper and lower neighbours: one column left and right, one row up and down.
        if diagonals:
            vertical = jnp.minimum(right[:-2], left[2:])
        else:
            vertical = jnp.minimum(left[:-2], right[2:])
        new = jnp.minimum(old, godunov(vertical, jnp.minimum(left[1:-1], right[1:-1]), f))
        new = jnp.where(f >= BIG, old, new)
        return jax.lax.dynamic_update_slice(a_s, new[:, None], (1, q))

    def sweep_strip(a_s, c_s, q_lo, q_hi, ascending, diagonals):
        """Columns from ``q_lo`` up (or ``q_hi`` down), on while out of date or still changing."""
        before = a_s
        step = jnp.where(ascending, 1, -1)
        last_q = width - 2

        def more(carry):
            a_s, q0, started = carry
            done = jnp.clip(jnp.where(ascending, q0 - chunk_cols, q0 + 1), 1, width - 1 - chunk_cols)
            changed = jnp.max(jax.lax.dynamic_slice(before, (1, done), (s_rows, chunk_cols))
                              - jax.lax.dynamic_slice(a_s, (1, done), (s_rows, chunk_cols))) > tol
            pending = jnp.where(ascending, q0 <= q_hi, q0 >= q_lo)
            return (q0 >= 1) & (q0 <= last_q) & (pending | (started & changed))

        def chunk(carry):
            a_s, q0, _ = carry
            a_s = jax.lax.fori_loop(
                0, chunk_cols,
                lambda t, a: update_column(a, c_s, jnp.clip(q0 + step * t, 1, last_q), diagonals),
                a_s)
            return a_s, q0 + step * chunk_cols, jnp.bool_(True)

        start = jnp.where(ascending, q_lo, q_hi)
        return jax.lax.while_loop(more, chunk, (a_s, start, jnp.bool_(False)))[0]

    def strip_pass(field, lo, hi, s, ascending, diagonals):
        """Sweeps strip ``s``; returns its new rows, the updated intervals and the largest change."""
        block = jax.lax.dynamic_slice(field, (s * s_rows, 0), (r_rows, w))
        c_s = _shear(jax.lax.dynamic_slice(cost, (s * s_rows, 0), (r_rows, w)), diagonals)
        q_lo = jnp.clip(lo[s] + 2, 1, width - 2)
        q_hi = jnp.clip(hi[s] + s_rows + 1, 1, width - 2)
        a_s = sweep_strip(_shear(block, diagonals), c_s, q_lo, q_hi, ascending, diagonals)
        rows = _unshear(a_s, w, diagonals)[1:-1]
        drop = block[1:-1] - rows
        changed = drop > tol
        (col_lo, top_lo, bot_lo), (col_hi, top_hi, bot_hi) = _intervals(
            jnp.stack([changed.any(0), changed[0], changed[-1]]))
        # Cells next to a change may be out of date: in this strip, and across each border.
        lo = lo.at[s].set(col_lo - 1)
        hi = hi.at[s].set(col_hi + 1)
        up, down = jnp.maximum(s - 1, 0), jnp.minimum(s + 1, n - 1)
        lo = lo.at[up].min(jnp.where(s > 0, top_lo, w))
        hi = hi.at[up].max(jnp.where(s > 0, top_hi, -1))
        lo = lo.at[down].min(jnp.where(s < n - 1, bot_lo, w))
        hi = hi.at[down].max(jnp.where(s < n - 1, bot_hi, -1))
        return rows, lo, hi, jnp.max(jnp.where(rows < BIG * 0.5, drop, 0.0))

    def sweep(field, lo, hi, ascending, diagonals):
        down = ascending != diagonals  # the strip order that gives every cell its fresh neighbours

        def body(carry):
            # Write the strip done last before reading the next: XLA then updates in place.
            field, lo, hi, s, change, rows, s_done = carry
            field = jax.lax.dynamic_update_slice(field, rows, (s_done * s_rows + 1, 0))
            rows, lo, hi, m = strip_pass(field, lo, hi, s, ascending, diagonals)
            return field, lo, hi, next_strip(lo, hi, s, down), jnp.maximum(change, m), rows, s

        first = next_strip(lo, hi, jnp.where(down, -1, n), down)
        carry = (field, lo, hi, first, jnp.float32(0), field[1:s_rows + 1], jnp.int32(0))
        field, lo, hi, _, change, rows, s_done = jax.lax.while_loop(
            lambda c: (c[3] >= 0) & (c[3] < n), body, carry)
        field = jax.lax.dynamic_update_slice(field, rows, (s_done * s_rows + 1, 0))
        return field, lo, hi, change, (first >= 0) & (first < n)

    def unfinished(state):
        _, lo, hi, it, _ = state
        return (it < max_iters) & jnp.any(lo <= hi)

    def iteration(state):
        field, lo, hi, it, change = state
        for diagonals in (False, True):  # static: the two shears compile apart, each once
            def ascending_then_descending(t, carry, diagonals=diagonals):
                field, lo, hi, change = carry
                field, lo, hi, swept, visited = sweep(field, lo, hi, t == 0, diagonals)
                # the residual: the last sweep that visited a strip
                return field, lo, hi, jnp.where(visited, swept, change)

            field, lo, hi, change = jax.lax.fori_loop(0, 2, ascending_then_descending,
                                                      (field, lo, hi, change))
        return field, lo, hi, it + 1, change

    field, _, _, iterations, residual = jax.lax.while_loop(
        unfinished, iteration, (field, lo0, hi0, jnp.int32(0), jnp.float32(0)))
    return field[1:h + 1], iterations, residual
