"""Exact Euclidean distance transform in JAX.

The transform is separable (Felzenszwalb and Huttenlocher, Theory of Computing 2012): a 1-D pass
along columns gives each cell's vertical distance ``g`` to the nearest True cell of its column; the
squared distance is then ``D2(i, j) = min_k g(i, k)^2 + (j - k)^2`` along each row.

On CPU the classical linear-time lower envelope for the second pass is slower here than taking
the minimum directly, because its stack updates become gathers and scatters. The direct minimum
runs as a loop over ``k`` that folds one column of candidates into an ``[H, W]`` running minimum,
which stays in cache: measured 7.4 ms on a 480x480 house map on the project's 2-core CPU (scipy
6.6 ms), against 17 ms for the same minimum written as one ``[H, W, W]`` reduction.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_BIG = np.float32(1e20)
# Columns folded per loop iteration: fewer loop trips, same arithmetic.
_UNROLL = 4


def _column_distance_sq(mask: jnp.ndarray) -> jnp.ndarray:
    """``f32[H, W]``: squared distance in cells along axis 0 to the nearest True cell; ``_BIG`` if none."""
    n = mask.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)[:, None]
    far = 4 * n + 4
    last = jax.lax.cummax(jnp.where(mask, idx, -far), axis=0)
    nxt = jax.lax.cummin(jnp.where(mask, idx, far), axis=0, reverse=True)
    d = jnp.minimum(idx - last, nxt - idx)
    return jnp.where(d > n, _BIG, d.astype(jnp.float32) ** 2)


def _row_envelope(g2: jnp.ndarray) -> jnp.ndarray:
    """``min_k g2[:, k] + (j - k)^2`` for every column ``j`` of ``g2 f32[H, W]``."""
    h, w = g2.shape
    pad = (-w) % _UNROLL
    cols = jnp.pad(g2, ((0, 0), (0, pad)), constant_values=_BIG).T  # [W', H], row k = column k
    j = jnp.arange(w, dtype=jnp.float32)[None, :]

    def fold(block, best):
        for t in range(_UNROLL):
            k = block * _UNROLL + t
            cand = cols[k][:, None] + (j - k.astype(jnp.float32)) ** 2
            best = jnp.minimum(best, cand)
        return best

    return jax.lax.fori_loop(0, cols.shape[0] // _UNROLL, fold, jnp.full((h, w), _BIG))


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
    if mask.shape[0] < mask.shape[1]:
        d2 = _row_envelope(_column_distance_sq(mask.T)).T
    else:
        d2 = _row_envelope(_column_distance_sq(mask))
    dist = jnp.sqrt(d2) * jnp.asarray(cell_size, jnp.float32)
    return jnp.where(d2 >= _BIG * 0.5, jnp.inf, dist)
