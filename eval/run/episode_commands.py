"""``mvpnav episodes generate``: a run's sampled episodes as a Habitat ObjectNav ``json.gz``.

The episodes are the ones ``mvpnav eval`` with the same ``--scenes``, ``--episodes``, ``--seed``
and protocol samples (``eval.run.episode_feed``: the same plan, the same per-house generators), so
``mvpnav eval --episodes-file FILE`` with the same seed gives the sampled run's records. Houses
that fail to load or to host an episode are reported and left out.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from eval.run.config import EvalConfig, protocol_of
from eval.run.episode_feed import LOAD_ERRORS, plan_sampled
from eval.world.episodes import EpisodeSamplingError, goal_set, sample_episodes
from eval.world.habitat_io import write_objectnav
from eval.world.scene_catalog import open_catalog

__all__ = ["generate"]


def generate(cfg: EvalConfig, out: Path, stream=None,
             houses: Sequence[str] | None = None) -> Path:
    """Sample ``cfg``'s episodes house by house and write them to ``out``; returns the path.
    ``houses``: only these of ``run.scenes``' houses (``mvpnav tune``'s split), the episodes
    spread over them.

    Raises:
      ValueError: no episode could be sampled, or a house of ``houses`` is not in the scenes.
    """
    stream = sys.stderr if stream is None else stream
    run, proto = cfg.run, protocol_of(cfg)
    catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                           seed=run.seed)
    names = catalog.names()
    if houses is not None:
        unknown = sorted(set(houses) - set(names))
        if unknown:
            raise ValueError(f"house {unknown[0]!r} is not one of --scenes {run.scenes!r}")
        names = [n for n in names if n in set(houses)]
    episodes, goals = [], []
    for plan in plan_sampled(names, run.episodes):
        try:
            scene = catalog.load(catalog.index(plan.name))
            eps = sample_episodes(scene, plan.count, run.seed, min_geodesic=proto.min_geodesic,
                                  max_geodesic=proto.max_geodesic,
                                  view_point_radius=proto.view_point_radius)
        except EpisodeSamplingError as err:
            print(f"mvpnav episodes: {plan.name}: no episodes: {err.reason}", file=stream)
            continue
        except LOAD_ERRORS as err:
            print(f"mvpnav episodes: {plan.name}: malformed scene: {err}", file=stream)
            continue
        episodes += eps
        goals += [goal_set(scene, c, proto.view_point_radius)
                  for c in sorted({e.object_category for e in eps})]
    if not episodes:
        raise ValueError(f"no episode could be sampled from --scenes {run.scenes!r}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_objectnav(out, episodes, goals)
    print(f"{len(episodes)} episodes in {len({e.scene_id for e in episodes})} houses -> {out}",
          file=stream)
    return out
