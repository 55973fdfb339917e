"""Exact Euclidean distance transform in JAX.

The transform is separable (Felzenszwalb and Huttenlocher, Theory of Computing 2012): a 1-D pass
along columns gives each cell's vertical distance ``g`` to the nearest True cell of its column; the
squared distance is then ``D2(i, j) = min_k g(i, k)^2 + (j - k)^2`` along each row.

On CPU a vectorised lower-envelope (the classical linear-time second pass) is slower here than
minimising directly, because its stack updates are gathers and scatters. So the second pass is a
direct minimum: first over a window ``|j - k| <= R``, which is exact wherever the result is at most
``R`` (any ``k`` outside the window costs more than ``R^2``), then over the whole row only for maps
where some cell lies farther than ``R`` from every True cell.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

# Window of the fast exact pass, in cells: at 5 cm, 3.2 m.
_WINDOW = 64
_BIG = 1e20


def _column_distance_sq(mask: jnp.ndarray) -> jnp.ndarray:
    """``f32[H, W]``: squared distance in cells along axis 0 to the nearest True cell; ``_BIG`` if none."""
    n = mask.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)[:, None]
    far = 4 * n + 4
    last = jax.lax.cummax(jnp.where(mask, idx, -far), axis=0)
    nxt = jax.lax.cummin(jnp.where(mask, idx, far), axis=0, reverse=True)
    d = jnp.minimum(idx - last, nxt - idx)
    return jnp.where(d > n, _BIG, d.astype(jnp.float32) ** 2)


def _row_envelope_window(g2: jnp.ndarray, radius: int) -> jnp.ndarray:
    """``min_{|k-j|<=radius} g2[:, k] + (j-k)^2`` for every ``j``; ``g2`` is ``f32[H, W]``."""
    w = g2.shape[1]
    padded = jnp.pad(g2, ((0, 0), (radius, radius)), constant_values=_BIG)
    best = g2
    for off in range(1, radius + 1):
        sq = jnp.float32(off * off)
        left = jax.lax.slice_in_dim(padded, radius - off, radius - off + w, axis=1)
        right = jax.lax.slice_in_dim(padded, radius + off, radius + off + w, axis=1)
        best = jnp.minimum(best, jnp.minimum(left, right) + sq)
    return best


def _row_envelope_full(g2: jnp.ndarray) -> jnp.ndarray:
    """``min_k g2[:, k] + (j-k)^2`` for every ``j``: ``O(H W^2)``."""
    j = jnp.arange(g2.shape[1], dtype=jnp.float32)
    offsets_sq = (j[:, None] - j[None, :]) ** 2  # [W(j), W(k)]
    return jnp.min(g2[:, None, :] + offsets_sq[None], axis=-1)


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
    g2 = _column_distance_sq(mask)
    w = mask.shape[1]
    if w <= 2 * _WINDOW + 1:
        d2 = _row_envelope_full(g2)
    else:
        windowed = _row_envelope_window(g2, _WINDOW)
        exact = jnp.max(jnp.where(jnp.any(mask), windowed, 0.0)) <= _WINDOW**2
        d2 = jax.lax.cond(exact, lambda: windowed, lambda: _row_envelope_full(g2))
    dist = jnp.sqrt(d2) * jnp.asarray(cell_size, jnp.float32)
    return jnp.where(d2 >= _BIG * 0.5, jnp.inf, dist)
