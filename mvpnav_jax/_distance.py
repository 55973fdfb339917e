"""Exact Euclidean distance transform in JAX.

The transform is separable (Felzenszwalb and Huttenlocher, Theory of Computing 2012): a 1-D pass
along columns gives each cell's vertical distance ``g`` to the nearest True cell of its column; the
squared distance is then ``D2(i, j) = min_k g(i, k)^2 + (j - k)^2`` along each row.

On CPU the classical linear-time lower envelope for the second pass is slower here than taking the
minimum directly, because its stack updates become gathers and scatters. The direct minimum only
needs the columns ``k`` that can win: those holding a True cell, and within ``R`` of ``j`` where
``R^2`` bounds ``D2`` (a cell's squared distance to the nearest True cell of its own row or column,
whichever is nearer). The columns ``j`` are cut into blocks of ``_BLOCK``, each with its own range of
``k``; all blocks fold one candidate column per step, in lockstep, so a step is one wide operation
over the whole map. The cost follows the distances in the map: a map of rooms, where every cell is
near a wall, folds a few dozen columns, a map with one True cell all of them. When the blocks
would fold more than ``_DENSE_SHARE`` of the columns, one dense ``[H, W]`` fold per column is
faster and is taken instead; under ``vmap`` the dense fold always is (a ``lax.cond`` there would run
both).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

_BIG = np.float32(1e20)
_BLOCK = 16  # columns j per block
_UNROLL = 2  # candidate columns folded per loop iteration
_DENSE_UNROLL = 4
_DENSE_SHARE = 0.6  # above this share of the columns per block, the dense fold is faster


def _column_distance_sq(mask: jnp.ndarray) -> jnp.ndarray:
    """``f32[H, W]``: squared distance in cells along axis 0 to the nearest True cell; ``_BIG`` if none.

    Two scans over the rows, one down (the last True row so far) and one up (the next); on CPU a
    scan of row vectors is about 5x faster here than ``lax.cummax``/``cummin``, which lower to a
    reduce-window whose windows are as long as the column.
    """
    n, w = mask.shape
    idx = jnp.arange(n, dtype=jnp.int32)
    far = 4 * n + 4

    def latest(seen, row_and_index):
        row, i = row_and_index
        seen = jnp.where(row, i, seen)
        return seen, seen

    _, last = jax.lax.scan(latest, jnp.full((w,), -far, jnp.int32), (mask, idx))
    _, nxt = jax.lax.scan(latest, jnp.full((w,), far, jnp.int32), (mask, idx), reverse=True)
    d = jnp.minimum(idx[:, None] - last, nxt - idx[:, None])
    return jnp.where(d > n, _BIG, d.astype(jnp.float32) ** 2)


def _dense_envelope(g2: jnp.ndarray) -> jnp.ndarray:
    """``min_k g2[:, k] + (j - k)^2`` over every column ``k``: one ``[H, W]`` fold per column."""
    h, w = g2.shape
    pad = (-w) % _DENSE_UNROLL
    cols = jnp.pad(g2, ((0, 0), (0, pad)), constant_values=_BIG).T  # [W', H], row k = column k
    j = jnp.arange(w, dtype=jnp.float32)[None, :]

    def fold(block, best):
        for t in range(_DENSE_UNROLL):
            k = block * _DENSE_UNROLL + t
            best = jnp.minimum(best, cols[k][:, None] + (j - k.astype(jnp.float32)) ** 2)
        return best

    return jax.lax.fori_loop(0, cols.shape[0] // _DENSE_UNROLL, fold, jnp.full((h, w), _BIG))


def _band_plan(g2: jnp.ndarray, bound2: jnp.ndarray, mask: jnp.ndarray):
    """``(k0 i32[nb], k1 i32[nb], steps i32[])``: the candidate columns ``[k0, k1)`` of each block of
    ``_BLOCK`` columns ``j``, given ``bound2 f32[H, W] >=`` the squared distances, and the longest
    range."""
    h, w = g2.shape
    nb = -(-w // _BLOCK)
    bound2 = jnp.pad(bound2, ((0, 0), (0, nb * _BLOCK - w)))
    reach = jnp.sqrt(bound2.reshape(h, nb, _BLOCK).max(axis=(0, 2)))
    reach = jnp.where(reach >= w, w, jnp.floor(reach)).astype(jnp.int32)
    col = jnp.arange(w, dtype=jnp.int32)
    holds = mask.any(0)
    lo = jnp.min(jnp.where(holds, col, w))
    hi = jnp.max(jnp.where(holds, col + 1, 0))
    j0 = jnp.arange(nb, dtype=jnp.int32) * _BLOCK
    k0 = jnp.maximum(lo, j0 - reach)
    k1 = jnp.minimum(hi, j0 + _BLOCK + reach)
    return k0, k1, jnp.max(jnp.maximum(k1 - k0, 0))


def _banded_envelope(g2: jnp.ndarray, k0: jnp.ndarray, k1: jnp.ndarray, steps) -> jnp.ndarray:
    """``min_k g2[:, k] + (j - k)^2`` with each block's ``k`` in ``[k0, k1)``, every block one
    candidate column per step, in lockstep."""
    h, w = g2.shape
    nb = k0.shape[0]
    cols = jnp.pad(g2.T, ((0, 1), (0, 0)), constant_values=_BIG)  # [k, i]; row w: no candidate
    j0 = jnp.arange(nb, dtype=jnp.int32) * _BLOCK
    j = (j0[:, None] + jnp.arange(_BLOCK)[None, :]).astype(jnp.float32)[:, :, None]  # [nb, B, 1]

    def fold(t, best):
        for u in range(_UNROLL):
            k = k0 + t * _UNROLL + u
            cand = cols[jnp.where(k < k1, k, w)]  # [nb, H]
            best = jnp.minimum(best, cand[:, None, :] + (j - k[:, None, None].astype(jnp.float32)) ** 2)
        return best

    best = jax.lax.fori_loop(0, (steps + _UNROLL - 1) // _UNROLL, fold, jnp.full((nb, _BLOCK, h), _BIG))
    return best.reshape(nb * _BLOCK, h)[:w].T


def _row_envelope(g2: jnp.ndarray, bound2: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """``min_k g2[:, k] + (j - k)^2`` for every column ``j`` of ``g2 f32[H, W]``, given
    ``bound2 f32[H, W] >=`` the result and the mask whose columns hold the candidates."""
    k0, k1, steps = _band_plan(g2, bound2, mask)
    # Blocks that need (nearly) every column fold faster all together.
    return jax.lax.cond(steps > _DENSE_SHARE * g2.shape[1], lambda: _dense_envelope(g2),
                        lambda: _banded_envelope(g2, k0, k1, steps))


@custom_vmap
def _envelope(g2: jnp.ndarray, bound2: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    return _row_envelope(g2, bound2, mask)


@_envelope.def_vmap
def _envelope_batched(axis_size, in_batched, g2, bound2, mask):
    """Under ``vmap`` the dense fold alone: the choice would become a select running both."""
    g2 = g2 if in_batched[0] else jnp.broadcast_to(g2, (axis_size,) + g2.shape)
    return jax.vmap(_dense_envelope)(g2), True


def distance_transform(mask: jnp.ndarray, cell_size: float | jnp.ndarray = 1.0) -> jnp.ndarray:
    """Exact Euclidean distance from every cell centre to the nearest True cell centre.

    Args:
      mask: ``bool[H, W]``.
      cell_size: metres per cell (a scalar, may be traced).

    Returns:
      ``f32[H, W]``: 0 on True cells, the distance in metres elsewhere, ``+inf`` everywhere when the
      mask has no True cell. Equals ``scipy.ndimage.distance_transform_edt(~mask) * cell_size``.
    """
    mask = jnp.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"distance_transform expects a 2-D mask, got shape {mask.shape}")
    # the quadratic pass runs along the shorter side: same squared distances (exact integers)
    m = mask.T if mask.shape[0] < mask.shape[1] else mask
    g2 = _column_distance_sq(m)
    d2 = _envelope(g2, jnp.minimum(g2, _column_distance_sq(m.T).T), m)
    d2 = d2.T if mask.shape[0] < mask.shape[1] else d2
    dist = jnp.sqrt(d2) * jnp.asarray(cell_size, jnp.float32)
    return jnp.where(d2 >= _BIG * 0.5, jnp.inf, dist)
