"""The Godunov upwind update both Eikonal methods share."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# Stand-in for +inf inside the solvers: keeps a - b finite where both neighbours are unreached.
BIG = np.float32(1e10)


def godunov(a: jnp.ndarray, b: jnp.ndarray, f: jnp.ndarray) -> jnp.ndarray:
    """The first-order upwind solution from the smaller vertical ``a`` and horizontal ``b``
    neighbour values and the cell's cost ``f`` (cell size over speed)."""
    diff = a - b
    disc = 2.0 * f * f - diff * diff
    two_sided = 0.5 * (a + b + jnp.sqrt(jnp.maximum(disc, 0.0)))
    return jnp.where(jnp.abs(diff) >= f, jnp.minimum(a, b) + f, two_sided)
