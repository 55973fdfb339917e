"""The ``mvpnav`` command line."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_PROCTHOR = REPO.parent / "shared" / "scenes" / "procthor"
DEFAULT_ASSET_DB = DEFAULT_PROCTHOR / "asset-database.json"


def bench_scale_sources() -> tuple[str, ...]:
    from eval.bench.scale import DEFAULT_SOURCES

    return DEFAULT_SOURCES


def _scene_source_args(p: argparse.ArgumentParser, default: str | None = "procedural") -> None:
    kw = {"default": default} if default is not None else {}
    p.add_argument("--scenes" if default is not None else "scenes", **kw,
                   help="procedural[:N], a ProcTHOR file or folder, *.scene.json or .glb files")
    p.add_argument("--asset-db", type=Path,
                   default=DEFAULT_ASSET_DB if DEFAULT_ASSET_DB.exists() else None,
                   help="ProcTHOR asset database (default: %(default)s)")


def _run_args(p: argparse.ArgumentParser) -> None:
    """The options of an evaluation run: a config, its run keys as flags, key=value overrides."""
    p.add_argument("--config", type=Path, default=None,
                   help="YAML config (default: the built-in defaults, configs/default.yaml)")
    p.add_argument("--scenes", help="procedural[:N] (default) or a ProcTHOR file or folder")
    p.add_argument("--asset-db", type=Path, help="ProcTHOR asset database (default: "
                   f"{DEFAULT_ASSET_DB} for ProcTHOR scenes)")
    p.add_argument("--episodes", type=int, help="episodes in all")
    p.add_argument("--episodes-file", type=Path,
                   help="run the episodes of a Habitat ObjectNav json.gz (or a folder of them) "
                        "instead of sampling --episodes")
    p.add_argument("--seed", type=int, help="the run's seed (episodes and noise)")
    p.add_argument("--batch-size", type=int, help="episode slots simulated at once")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--ray", metavar="CLUSTER",
                   help="run on Ray: local:N (N workers on this machine), auto (the cluster "
                        "RAY_ADDRESS or `ray start` names) or a cluster's address")
    p.add_argument("--ray-cpus-per-worker", type=int, metavar="N",
                   help="CPUs of each Ray worker (default: the cores shared out on local:N, "
                        "one on a cluster)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, e.g. planner.replan_radius=2.5 agent.llm_rating=false")


def _run_flags(args: argparse.Namespace) -> list[str]:
    """The run keys given as flags, as ``run.key=value`` overrides."""
    flags = {"scenes": args.scenes, "episodes": args.episodes, "seed": args.seed,
             "batch_size": args.batch_size, "out": args.out, "asset_db": args.asset_db,
             "episodes_file": getattr(args, "episodes_file", None),
             "ray": getattr(args, "ray", None),
             "ray_cpus_per_worker": getattr(args, "ray_cpus_per_worker", None)}
    return [f"run.{k}={v}" for k, v in flags.items() if v is not None]


def _load_run_config(args: argparse.Namespace):
    """The config: the file, then the flags (as run.* keys), then the key=value overrides."""
    from eval.run.config import load_config

    if getattr(args, "episodes_file", None) is not None and args.episodes is not None:
        raise ValueError("give --episodes or --episodes-file, not both")
    cfg = load_config(args.config, _run_flags(args) + list(args.overrides))
    if cfg.run.scenes.split(":")[0] != "procedural" and cfg.run.asset_db is None \
            and DEFAULT_ASSET_DB.exists():
        from eval.run.config import apply_overrides

        cfg = apply_overrides(cfg, [f"run.asset_db={DEFAULT_ASSET_DB}"])
    return cfg


def _parser() -> argparse.ArgumentParser:
    from eval.tune import DEFAULT_FIXED, DEFAULT_OBJECTIVE

    parser = argparse.ArgumentParser(prog="mvpnav", description="MVP-Nav planning and evaluation")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="target", required=True)
    k = bench_sub.add_parser("kernels", help="planning kernels against scikit-fmm, scipy and the reference loop")
    k.add_argument("--procthor", type=Path, default=DEFAULT_PROCTHOR,
                   help="folder with asset-database.json and dev/ (default: %(default)s)")
    k.add_argument("--maps", type=int, default=4, help="number of mid-episode house maps")
    k.add_argument("--known-maps", type=int, default=30,
                   help="fully known ProcTHOR houses (the dev houses that fit 480x480)")
    k.add_argument("--procedural-maps", type=int, default=8, help="fully known procedural houses")
    k.add_argument("--repeats", type=int, default=5, help="interleaved repeats; medians are reported")
    k.add_argument("--batch-sizes", default="1,16,64", help="comma-separated batch sizes")
    k.add_argument("--replan-interval", type=int, default=10,
                   help="steps per stage used to amortise plan_stage (the paper's stages end after <= 30 steps)")
    k.add_argument("--reference-samples", type=int, default=8,
                   help="episodes of each batch the sequential reference loop is timed on")
    k.add_argument("--out", type=Path, default=Path("bench-results/kernels.json"))
    for target, about, sizes, repeats in (
            ("sim", "rendered frames and simulator steps per second", "1,16,64", 5),
            ("perception", "one perception stage per episode; GSSL precision and recall", "1,8,16", 3)):
        b = bench_sub.add_parser(target, help=about)
        _scene_source_args(b)
        b.add_argument("--num-scenes", type=int, default=4, help="houses (procedural)")
        b.add_argument("--batch-sizes", default=sizes, help="comma-separated batch sizes")
        b.add_argument("--repeats", type=int, default=repeats, help="repeats; medians are reported")
        b.add_argument("--out", type=Path, default=Path(f"bench-results/{target}.json"))

    ev = sub.add_parser("eval", help="evaluate MVP-Nav on ObjectNav episodes")
    _run_args(ev)
    ev.add_argument("--resume", action="store_true",
                    help="continue the run in --out after a crash, a kill or Ctrl-C")
    ab = sub.add_parser("ablate", help="the paper's ablations on the same episodes, as its table")
    _run_args(ab)
    ab.add_argument("--ablations", type=Path, default=None,
                    help="YAML of named override lists (default: configs/ablations.yaml)")
    ab.add_argument("--only", default=None, help="comma-separated ablation names to run")
    ab.add_argument("--resume", action="store_true", help="continue each ablation's run")
    sw = sub.add_parser("sweep", help="planner (and other) settings on the same episodes, "
                        "batched where they share an agent, with paired 95%% intervals")
    sw.add_argument("spec", type=Path, metavar="SPEC.yaml",
                    help="grid: {key: [values]}, points: [{key: value}, ...] or search: "
                         "{space: {key: {low, high} | [choices]}, trials: N} (an optuna study; "
                         "e.g. configs/sweeps/sigma_theta.yaml, configs/sweeps/search.yaml)")
    _run_args(sw)
    sw.set_defaults(out=Path("runs/sweep"))
    sw.add_argument("--resume", action="store_true",
                    help="continue the sweep in --out after a crash, a kill or Ctrl-C (or "
                         "write its tables again)")
    sc = bench_sub.add_parser("scale", help="time to first episode, episodes per hour and "
                              "peak memory on 10 to 1,000 houses")
    sc.add_argument("--sources", default=",".join(bench_scale_sources()),
                    help="comma-separated --scenes specs; procthor-dev: the ProcTHOR dev "
                         "houses (default: %(default)s)")
    sc.add_argument("--episodes", type=int, default=48, help="episodes per source")
    sc.add_argument("--batch-size", type=int, default=8)
    sc.add_argument("--seed", type=int, default=0)
    sc.add_argument("--procthor", type=Path, default=DEFAULT_PROCTHOR)
    sc.add_argument("--out", type=Path, default=Path("bench-results/scale"))
    sc.add_argument("--passes", type=int, default=2,
                    help="runs per source: 1 (cold scene cache) or 2 (then warm)")
    sc.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    bs = bench_sub.add_parser("sweep", help="a sweep of K points x E episodes against one eval "
                              "of K x E episodes, episodes per hour side by side")
    bs.add_argument("spec", type=Path, nargs="?", default=REPO / "configs" / "sweeps" /
                    "sigma_theta.yaml", metavar="SPEC.yaml",
                    help="a grid or points SPEC (default: configs/sweeps/sigma_theta.yaml)")
    bs.add_argument("--config", type=Path, default=None, help="base YAML config")
    bs.add_argument("--episodes", type=int, default=16, help="episodes per point")
    bs.add_argument("--batch-size", type=int, default=8)
    bs.add_argument("--seed", type=int, default=0)
    bs.add_argument("--repeats", type=int, default=1,
                    help="runs of each, alternating which goes first; medians are reported")
    bs.add_argument("--out", type=Path, default=Path("bench-results/sweep"))
    bs.add_argument("overrides", nargs="*", metavar="key=value",
                    help="config overrides for both runs, e.g. run.scenes=procedural:10")
    b = bench_sub.add_parser("eval", help="episodes per hour: the batched agent against the "
                             "sequential reference loop")
    _run_args(b)
    b.add_argument("--reference-episodes", type=int, default=4,
                   help="episodes the sequential reference loop runs")
    b.add_argument("--repeats", type=int, default=1,
                   help="warm and reference passes, alternating; medians are reported")
    bc = bench_sub.add_parser("chat", help="the chat backend against a real language model "
                              "(make llm), side by side with the co-occurrence prior")
    _run_args(bc)
    bc.set_defaults(out=Path("bench-results/chat"))
    bc.add_argument("--concurrency", default="1,8",
                    help="comma-separated reasoning.chat.concurrency values, one chat run each")
    bc.add_argument("--threads", type=int, default=None,
                    help="the model server's decoding threads (default: every core)")
    br = bench_sub.add_parser("ray", help="episodes per hour on a local Ray cluster (one and two "
                              "workers) against a run in this process, same episodes")
    _run_args(br)
    br.set_defaults(out=Path("bench-results/ray"), episodes=64)
    br.add_argument("--repeats", type=int, default=1,
                    help="passes over the four runs, alternating their order; medians reported")
    bt = bench_sub.add_parser("tune", help="one mvpnav tune step over 1,000 recorded decisions "
                              "against numpy with finite differences")
    _run_args(bt)
    bt.set_defaults(out=Path("bench-results/tune"), episodes=80)
    bt.add_argument("--from-run", type=Path, default=None, metavar="DIR",
                    help="the decisions of this run (run.record_decisions=true) instead of "
                         "recording --episodes of them")
    bt.add_argument("--decisions", type=int, default=1000, help="decisions per step")
    bt.add_argument("--repeats", type=int, default=10, help="steps timed; the median is reported")
    rep = bench_sub.add_parser("report", help="the benchmarks' markdown tables from their JSON "
                               "results, printed or written between a file's bench markers")
    rep.add_argument("--results", type=Path, default=Path("bench-results"),
                     help="folder of the JSON results (default: %(default)s; scale from "
                          "scale/scale.json or scale.json, scale-long from "
                          "scale-long/scale.json)")
    written = rep.add_mutually_exclusive_group()
    written.add_argument("--write", type=Path, metavar="FILE",
                         help="replace what lies between <!-- bench:NAME --> and "
                              "<!-- /bench:NAME --> in FILE with NAME's table")
    written.add_argument("--check", type=Path, metavar="FILE",
                         help="exit 1, with a diff, when FILE's tables differ from --write's")

    tn = sub.add_parser("tune", help="the value map's parameters tuned by gradient (optax) on "
                        "recorded decisions, checked in closed loop on held-out houses")
    tn.add_argument("--config", type=Path, default=None,
                    help="YAML config to tune (default: the built-in defaults)")
    tn.add_argument("--scenes", default="procedural:30",
                    help="houses, shared out into train, validation and held out "
                         "(default: %(default)s)")
    tn.add_argument("--asset-db", type=Path, help="ProcTHOR asset database")
    tn.add_argument("--episodes", type=int, default=120,
                    help="episodes whose decisions are recorded (default: %(default)s)")
    tn.add_argument("--check-episodes", type=int, default=None,
                    help="episodes of the closed-loop check on the held-out houses (default: "
                         "--episodes)")
    tn.add_argument("--seed", type=int, default=None, help="the seed (houses' split, episodes)")
    tn.add_argument("--steps", type=int, default=100, help="Adam steps (default: %(default)s)")
    tn.add_argument("--learning-rate", type=float, default=0.05,
                    help="Adam's step in the unconstrained space (default: %(default)s)")
    tn.add_argument("--temperature", type=float, default=0.05,
                    help="the soft goal's temperature, relative to each decision's best value "
                         "(default: %(default)s)")
    tn.add_argument("--objective", default=DEFAULT_OBJECTIVE,
                    help="a cell's cost in hindsight: 1 - the progress rate of a midterm goal "
                         "there to the goal (progress) or to where the goal is seen (sight), or "
                         "the detour through it (detour) (default: %(default)s)")
    tn.add_argument("--fixed", default=",".join(DEFAULT_FIXED), metavar="NAMES",
                    help="parameters kept at the config's values, comma-separated ('' for "
                         "none; default: %(default)s)")
    tn.add_argument("--from-run", type=Path, action="append", default=[], metavar="DIR0",
                    help="learn from the decisions of this earlier run (mvpnav eval ... "
                         "run.record_decisions=true) instead of collecting them; repeat it to "
                         "pool several runs")
    tn.add_argument("--no-check", action="store_true", help="skip the closed-loop check")
    tn.add_argument("--batch-size", type=int, help="episode slots simulated at once")
    tn.add_argument("--ray", metavar="CLUSTER", help="run the episodes on Ray (as mvpnav eval)")
    tn.add_argument("--ray-cpus-per-worker", type=int, metavar="N")
    tn.add_argument("--out", type=Path, default=Path("runs/tune"), help="the tuning's folder")
    tn.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")

    dc = sub.add_parser("decisions", help="a run's recorded stage decisions")
    dc_sub = dc.add_subparsers(dest="action", required=True)
    ds = dc_sub.add_parser("show", help="list an episode's decisions and draw one, planned "
                           "again from its record, with its value layers")
    ds.add_argument("dir", type=Path, metavar="DIR", help="a run made with "
                    "run.record_decisions=true")
    ds.add_argument("key", metavar="KEY", help="the episode, scene/episode")
    ds.add_argument("--stage", type=int, default=None, help="the stage to draw (default: first)")
    ds.add_argument("--out", type=Path, default=None,
                    help="the figure (default: DIR/decisions/KEY-stageK.png)")
    dsum = dc_sub.add_parser("summary", help="how runs explored: decisions by source, the "
                             "goal seen, steps before it was, explore stages turning back")
    dsum.add_argument("dirs", type=Path, nargs="+", metavar="DIR",
                      help="runs made with run.record_decisions=true")

    rp = sub.add_parser("replay", help="one recorded episode of a run again, as a video: what "
                        "the agent saw, its map, the stage's value map")
    rp.add_argument("dir", type=Path, metavar="DIR", help="the run's folder (mvpnav eval --out)")
    rp.add_argument("key", metavar="KEY", help="the episode, scene/episode (as report.md lists "
                    "failures)")
    rp.add_argument("--out", type=Path, default=None,
                    help="the video (default: DIR/videos/KEY.mp4)")
    rp.add_argument("--fps", type=float, default=10.0, help="frames per second (default 10)")

    episodes = sub.add_parser("episodes", help="fixed episode sets")
    episodes_sub = episodes.add_subparsers(dest="action", required=True)
    g = episodes_sub.add_parser("generate", help="sample a run's episodes into a Habitat "
                                "ObjectNav json.gz (mvpnav eval --episodes-file runs them)")
    _run_args(g)
    g.set_defaults(out=None)

    scenes = sub.add_parser("scenes", help="look at, generate and convert houses")
    scenes_sub = scenes.add_subparsers(dest="action", required=True)
    show = scenes_sub.add_parser("show", help="draw a house from above and a first-person view")
    _scene_source_args(show)
    show.add_argument("--scene", default="0", help="scene name or index (default: the first)")
    show.add_argument("--episodes", type=int, default=8, help="episodes drawn on the map")
    show.add_argument("--seed", type=int, default=0)
    show.add_argument("--out", type=Path, default=Path("scene-views"))
    gen = scenes_sub.add_parser("generate", help="write procedural houses as Scenes (and GLBs)")
    gen.add_argument("--n", type=int, default=10, help="number of houses")
    gen.add_argument("--seed", type=int, default=0, help="seed of the first house")
    gen.add_argument("--out", type=Path, required=True)
    gen.add_argument("--glb", action="store_true", help="also write each house as a labelled GLB")
    conv = scenes_sub.add_parser("convert", help="convert houses to Scenes (and GLBs)")
    _scene_source_args(conv, default=None)
    conv.add_argument("--out", type=Path, required=True)
    conv.add_argument("--glb", action="store_true", help="also write each house as a labelled GLB")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run a command; a bad input (file, key or value), a folder another run holds or a write
    that fails (disk full, read-only) prints its message and returns 2."""
    parser = _parser()
    # key=value overrides may also follow options (``--resume key=value``)
    args, extra = parser.parse_known_args(argv)
    loose = [e for e in extra if e.startswith("-") or "=" not in e]
    if loose or (extra and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(loose or extra)}")
    if extra:
        args.overrides = list(args.overrides) + extra
    from eval.run.output_folder import FolderInUse, WriteFailed
    from eval.run.ray_executor import RayError, WorkersLost
    from eval.run.scheduler import ResumeError

    try:
        return _run(args)
    except (ValueError, KeyError, OSError, ResumeError, RayError, FolderInUse,
            WriteFailed) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"mvpnav: error: {message}", file=sys.stderr)
        return 2
    except WorkersLost as err:
        print(f"mvpnav: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mvpnav: interrupted; the finished episodes are saved, continue with --resume",
              file=sys.stderr)
        return 130


CACHE_ENV = "MVPNAV_JAX_CACHE"


def compilation_cache_dir() -> Path | None:
    """Where the agent's commands keep XLA's compiled kernels: ``$MVPNAV_JAX_CACHE`` (empty: no
    cache), else ``$XDG_CACHE_HOME/mvpnav-jax/xla`` (``~/.cache`` by default)."""
    if CACHE_ENV in os.environ:
        return Path(os.environ[CACHE_ENV]) if os.environ[CACHE_ENV] else None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mvpnav-jax" / "xla"


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache: a run compiles a few dozen kernels (a stage solver
    per crop shape, the step, the renderer), 20 s of a 24-episode run on this CPU; the next run
    loads them."""
    import jax

    path = compilation_cache_dir()
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


def _agent_process() -> None:
    """A process that runs the agent: a CPU device per core, the compilation cache."""
    from mvpnav_jax import configure_host_devices

    try:  # the agent's per-episode kernels then use every core
        configure_host_devices()
    except RuntimeError:  # called in a process that already uses JAX: its devices stay
        pass
    enable_compilation_cache()


def _run(args: argparse.Namespace) -> int:
    if args.command == "replay":
        _agent_process()
        return _replay(args)
    if args.command == "tune":
        _agent_process()
        return _tune(args)
    if args.command == "decisions":
        if args.action == "summary":
            from eval.tune.exploration import summary

            summary(args.dirs)
        else:
            from eval.run.decision_commands import show

            show(args.dir, args.key, args.stage, args.out)
        return 0
    if args.command in ("eval", "ablate", "sweep") or (
            args.command == "bench" and args.target in ("eval", "chat", "ray", "tune")):
        _agent_process()
        cfg = _load_run_config(args)
        if args.command == "sweep":
            from eval.run.sweep import run_sweep
            from eval.run.sweep_spec import load_spec

            spec = load_spec(args.spec, cfg)  # a bad SPEC stops here, before anything runs
            run_sweep(cfg, spec, resume=args.resume,
                      base_overrides=_run_flags(args) + list(args.overrides),
                      config_file=args.config)
        elif args.command == "eval":
            from eval.run.evaluate import print_results, run_eval

            summary = run_eval(cfg, resume=args.resume)
            print_results(summary, cfg.run.out)
        elif args.command == "ablate":
            from eval.run.ablate import run_ablations

            only = args.only.split(",") if args.only else None
            print(run_ablations(cfg, args.ablations, only, resume=args.resume))
        elif args.target == "tune":
            from eval.bench.tune import run as bench_tune

            bench_tune(cfg, from_run=args.from_run, decisions=args.decisions,
                       repeats=args.repeats, out=args.out)
        elif args.target == "ray":
            from eval.bench.ray_cluster import run as bench_ray

            bench_ray(cfg, args.repeats, args.out)
        elif args.target == "chat":
            from eval.bench.chat import run as bench_chat

            bench_chat(cfg, tuple(int(c) for c in args.concurrency.split(",")), args.out,
                       args.threads)
        else:
            from eval.bench.eval import run as bench_eval

            bench_eval(cfg, args.reference_episodes, repeats=args.repeats)
    elif args.command == "bench" and args.target == "report":
        from eval.bench import report as bench_report

        return bench_report.main(args.results, args.write, args.check)
    elif args.command == "bench" and args.target == "scale":
        from eval.bench import scale as bench_scale

        bench_scale.run(args.sources.split(","), args.episodes, args.batch_size, args.seed,
                        args.out, args.procthor, list(args.overrides), args.passes)
    elif args.command == "bench" and args.target == "sweep":
        from eval.bench import sweep as bench_sweep

        bench_sweep.run(args.spec, args.episodes, args.batch_size, args.seed, args.out,
                        list(args.overrides), args.repeats, args.config)
    elif args.command == "bench" and args.target == "kernels":
        from mvpnav_jax import configure_host_devices

        configure_host_devices()
        from eval.bench import kernels as bench_kernels

        sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        bench_kernels.run(args.procthor, args.out, args.maps, args.repeats, sizes,
                          args.replan_interval, args.reference_samples, args.known_maps,
                          args.procedural_maps)
    elif args.command == "bench":
        run = importlib.import_module(f"eval.bench.{args.target}").run
        sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        run(args.scenes, args.asset_db, args.num_scenes, sizes, args.repeats, args.out)
    elif args.command == "episodes":
        from eval.run.episode_commands import generate

        if args.out is None:
            raise ValueError("mvpnav episodes generate needs --out FILE.json.gz")
        out = args.out
        args.out = None
        generate(_load_run_config(args), out)
    elif args.command == "scenes":
        from eval.run import scene_commands as sc

        if args.action == "show":
            sc.show(args.scenes, args.asset_db, args.scene, args.episodes, args.seed, args.out)
        elif args.action == "generate":
            sc.generate(args.n, args.seed, args.out, args.glb)
        else:
            sc.convert(args.scenes, args.asset_db, args.out, args.glb)
    return 0


def _tune(args: argparse.Namespace) -> int:
    """``mvpnav tune``: the tuning, then its check's table and where the results are."""
    from eval.tune.command import run_tune

    out = args.out
    args.out, args.episodes_file = None, None
    cfg = _load_run_config(args)
    result = run_tune(cfg, out=out, steps=args.steps, from_runs=args.from_run,
                      check_episodes=args.check_episodes, learning_rate=args.learning_rate,
                      temperature=args.temperature, objective=args.objective,
                      fixed=[n.strip() for n in args.fixed.split(",") if n.strip()],
                      check=not args.no_check)
    before, after = result["params_before"], result["params_after"]
    print(f"{result['decisions']['train']} training and {result['decisions']['validation']} "
          f"validation decisions; validation loss {result['validation_loss'][0]:.4f} -> "
          f"{result['validation_loss'][result['best_step']]:.4f} (step {result['best_step']} "
          f"of {args.steps}); a step takes {result['step_s']:.3f} s")
    for name in before:
        print(f"  {name:15s} {before[name]:9.4f} -> {after[name]:9.4f}")
    check = result.get("check")
    if check and "table" in check:
        print(f"\nClosed loop on {len(check['houses'])} held-out houses:\n{check['table']}\n"
              f"{check['helps']}")
    print(f"tuned config: {out / 'tuned.yaml'}; details: {out / 'tune.json'}, {out / 'tune.png'}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    """``mvpnav replay``: the video, and whether the replay took the recorded actions (1 when
    it did not)."""
    from eval.run.replay import replay_episode, video_path

    out = args.out if args.out is not None else video_path(args.dir, args.key)
    replay = replay_episode(args.dir, args.key, out, fps=args.fps)
    r = replay.replayed
    print(f"{args.key}: {r['num_steps']} steps, {r['stop_reason']}, success {r['success']:.0f}, "
          f"SPL {r['spl']:.2f}; {replay.frames} frames in {replay.wall_s:.1f} s; video: "
          f"{replay.video}")
    if replay.diverged_at is not None:
        print(f"mvpnav: warning: the replay left the recorded actions at step "
              f"{replay.diverged_at} (a backend that is not deterministic?)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
