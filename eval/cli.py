"""The ``mvpnav`` command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PROCTHOR = REPO.parent / "shared" / "scenes" / "procthor"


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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "bench" and args.target == "kernels":
        from mvpnav_jax import configure_host_devices

        configure_host_devices()
        from . import bench_kernels

        sizes = tuple(int(b) for b in args.batch_sizes.split(","))
        bench_kernels.run(args.procthor, args.out, args.maps, args.repeats, sizes,
                          args.replan_interval, args.reference_samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
