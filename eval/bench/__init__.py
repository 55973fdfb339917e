"""The benchmarks (``mvpnav bench kernels | sim | perception | eval | scale``, one module each)
and what they and the tests compare against: ``reference_planner`` (the planning step in numpy,
scipy and scikit-fmm, as the peers run it), ``planner_maps`` (mid-episode planner inputs from real
houses) and ``rendered_stages`` (rendered perception stages).

May import anything of the project; nothing outside ``eval.bench`` and the tests imports it, except
the command line that starts a benchmark.
"""
