"""The ``mvpnav`` command line."""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PROCTHOR = REPO.parent / "shared" / "scenes" / "procthor"
DEFAULT_ASSET_DB = DEFAULT_PROCTHOR / "asset-database.json"


def _scene_source_args(p: argparse.ArgumentParser, default: str | None = "procedural") -> None:
    kw = {"default": default} if default is not None else {}
    p.add_argument("--scenes" if default is not None else "scenes", **kw,
                   help="procedural[:N], a ProcTHOR file or folder, *.scene.json or .glb files")
    p.add_argument("--asset-db", type=Path,
                   default=DEFAULT_ASSET_DB if DEFAULT_ASSET_DB.exists() else None,
                   help="ProcTHOR asset database (default: %(default)s)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mvpnav", description="MVP-Nav planning and evaluation")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="target", required=True)
    k = bench_sub.add_parser("kernels", help="planning kernels against scikit-fmm, scipy and the reference loop")
    k.add_argument("--procthor", type=Path, default=DEFAULT_PROCTHOR,
                   help="folder with asset-database.json and dev/ (default: %(default)s)")
    k.add_argument("--maps", type=int, default=4, help="number of house maps")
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
    """Run a command; a bad input (file, key or value) prints its message and returns 2."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except (ValueError, KeyError, FileNotFoundError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"mvpnav: error: {message}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.command == "bench" and args.target == "kernels":
        from mvpnav_jax import configure_host_devices

        configure_host_devices()
        from . import bench_kernels

        sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        bench_kernels.run(args.procthor, args.out, args.maps, args.repeats, sizes,
                          args.replan_interval, args.reference_samples)
    elif args.command == "bench":
        run = importlib.import_module(f".bench_{args.target}", __package__).run
        sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        run(args.scenes, args.asset_db, args.num_scenes, sizes, args.repeats, args.out)
    elif args.command == "scenes":
        from . import scene_commands as sc

        if args.action == "show":
            sc.show(args.scenes, args.asset_db, args.scene, args.episodes, args.seed, args.out)
        elif args.action == "generate":
            sc.generate(args.n, args.seed, args.out, args.glb)
        else:
            sc.convert(args.scenes, args.asset_db, args.out, args.glb)
    return 0


if __name__ == "__main__":
    sys.exit(main())
