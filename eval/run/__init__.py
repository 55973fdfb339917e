"""Running evaluations: a config in, a folder of results out.

``config`` (typed YAML with ``key=value`` overrides), ``episode_feed`` (the run's episodes, house
by house), ``scheduler`` (continuous batching, records, checkpoints, resume), ``output_folder``
(one writer per folder; writes that fail naming the file), ``evaluate`` (``mvpnav eval``),
``sweep`` and ``sweep_spec`` (``mvpnav sweep``), ``ablate``, ``stats`` (paired
bootstrap intervals), ``report`` (summary, tables, plots), ``progress``, the commands for scenes
and episode files, ``build_prior`` and ``cli`` (the ``mvpnav`` command line).

Imports ``eval.agent``, ``eval.world``, ``perception`` and ``mvpnav_jax``; only ``cli`` reaches
``eval.bench``, to start a benchmark.
"""
