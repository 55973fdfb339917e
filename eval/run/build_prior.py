"""``python -m eval.run.build_prior``: write the shipped co-occurrence prior of the reasoning backends.

The prior counts which categories share a room in procedural houses whose seeds start at
``PRIOR_SEED`` (1_000_000_000), far from the evaluation seeds (0..999_999, ``EVAL_SEEDS``), so no
evaluation scene contributes to it; a seed range that overlaps the evaluation range is refused.
Each house takes about 0.12 s to generate.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from eval.world.scenes.procedural import generate_house
from perception.reasoning.cooccurrence import PRIOR_PATH, cooccurrence_matrix, prior_json

__all__ = ["EVAL_SEEDS", "PRIOR_SEED", "build", "main"]

EVAL_SEEDS = range(0, 1_000_000)  # the procedural seeds evaluation draws from
PRIOR_SEED = 1_000_000_000


def build(houses: int, seed: int, smoothing: float = 1.0) -> dict:
    """The prior file's contents from ``houses`` procedural houses with seeds ``seed...``.

    Raises:
      ValueError: ``houses < 1`` or the seeds overlap ``EVAL_SEEDS``.
    """
    seeds = range(seed, seed + houses)
    if houses < 1:
        raise ValueError(f"need at least one house, got {houses}")
    if seeds.start < EVAL_SEEDS.stop and EVAL_SEEDS.start < seeds.stop:
        raise ValueError(f"seeds {seeds.start}..{seeds.stop - 1} overlap the evaluation seeds "
                         f"{EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}")
    objects = [[(o.category, o.room) for o in generate_house(s).objects] for s in seeds]
    metadata = {
        "source": "room co-occurrence in procedural houses (eval.world.scenes.procedural."
                  "generate_house), seeds disjoint from the evaluation seeds "
                  f"{EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}; "
                  "written by python -m eval.run.build_prior",
        "seeds": [seeds.start, seeds.stop - 1],
        "num_houses": houses,
        "num_rooms": sum(len({room for _, room in h if room >= 0}) for h in objects),
        "smoothing": smoothing,
        "definition": "matrix[a][b] = (rooms with a and b + smoothing * base rate of a) / "
                      "(rooms with b + smoothing); row a = goal category; diagonal 1; "
                      "void/floor/wall/door 0",
    }
    return prior_json(cooccurrence_matrix(objects, smoothing), metadata)


def main(argv: list[str] | None = None) -> int:
    """Build the prior and write it (the shipped file by default)."""
    parser = argparse.ArgumentParser(prog="python -m eval.run.build_prior", description=__doc__)
    parser.add_argument("--houses", type=int, default=300, help="procedural houses to count")
    parser.add_argument("--seed", type=int, default=PRIOR_SEED, help="the first house's seed")
    parser.add_argument("--smoothing", type=float, default=1.0, help="pseudo-rooms")
    parser.add_argument("--out", type=Path, default=PRIOR_PATH, help="the JSON file to write")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    data = build(args.houses, args.seed, args.smoothing)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    print(f"wrote {args.out}: {data['num_houses']} houses, {data['num_rooms']} rooms, "
          f"{time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
