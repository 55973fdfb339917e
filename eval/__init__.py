"""The world and the harness around the planner, in five packages that follow the data flow.

- ``eval.world``: what an agent runs in and is measured against: scenes (procedural, ProcTHOR,
  meshes) and their lazy catalog, the batched JAX simulator and renderer, ObjectNav episodes and
  Habitat episode files, the protocol, Habitat's metrics, pictures of scenes.
- ``eval.agent``: the MVP-Nav agent over a batch of episode slots (perception, reasoning, planning).
- ``eval.run``: running evaluations: configs, the episode feed and scheduler, ``mvpnav eval`` and
  ``ablate``, reports, progress, the command line.
- ``eval.tune``: ``mvpnav tune``, the value map's parameters tuned by gradient on recorded
  decisions and checked in closed loop.
- ``eval.bench``: the benchmarks (``mvpnav bench ...``) and the reference planner and inputs they
  and the tests compare against.

Imports point down this list and never up: ``world`` imports ``mvpnav_jax`` and no other package
of ``eval``; ``agent`` imports ``world``, ``perception`` and ``mvpnav_jax``; ``run`` imports
``agent`` and ``world`` (its command line also starts the tuning and the benchmarks); ``tune``
imports ``run`` and what is below it; ``bench`` may import anything. ``perception`` reads only
``eval.world.scenes.vocabulary`` (the category names); ``mvpnav_jax`` imports nothing of the
project.
"""
