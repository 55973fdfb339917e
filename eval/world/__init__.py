"""The world an agent runs in and is measured against.

``scenes`` (houses as vectors and rasters; ``vocabulary`` names the categories), ``scene_sources``
and ``scene_catalog`` (a ``--scenes SPEC``, eagerly or lazily with a disk cache), ``sim`` (the
batched JAX simulator, renderer and scene pool), ``episodes`` (ObjectNav goals, geodesic fields,
the sampler), ``habitat_io`` (Habitat episode files), ``protocol`` (every number that makes two
results comparable), ``metrics`` (Habitat's measures), ``gssl_scoring`` (a GSSL against the scene,
for evaluation only) and ``drawing`` (pictures of scenes and views).

Imports ``mvpnav_jax`` and libraries, never ``eval.agent``, ``eval.run`` or ``eval.bench``.
"""
