"""The run's episodes, house by house, loaded and sampled when the scheduler first needs them.

A run names its houses (a ``SceneCatalog``: names known, nothing converted) and how many
episodes each gets, or a fixed episode file. ``EpisodeFeed.next`` hands out one job at a time:
it opens the next house that still has work (converts it, puts it in the agent's scene pool,
samples its episodes, as ``sample_episodes`` would have up front), hands out its episodes
longest first, and moves on, while a background thread already converts and samples the next
house. So only the houses of the episodes in flight are resident, a house loads once, and a
10,000-house source starts its first episode after converting one house. Which episodes a run holds does not depend on when they are sampled: a house's episodes
come from its own generator (``sample_episodes``' (scene, seed)), and each episode's random
streams from its own seed.

A house that does not load, or where no episode can be sampled, gives an error record (scene
level, ``episode_id`` "-"); an episode of a file whose house is not in the catalog, or whose
start is not navigable there, gives its own error record. Neither stops the run.
"""
from __future__ import annotations

import dataclasses
import math
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Sequence

import numpy as np

from eval.agent import EpisodeJob
from eval.agent.records import episode_record
from eval.world.episodes import Episode, EpisodeSamplingError, sample_episodes
from eval.run.scheduler import episode_seed
from eval.world.sim import ScenePool

__all__ = ["HousePlan", "EpisodeFeed", "plan_sampled", "plan_from_file", "error_record",
           "episode_error_record"]

LOAD_ERRORS = (ValueError, KeyError, OSError)  # a malformed or unreadable house


def error_record(scene_id: str, error: str) -> dict:
    """The record of a scene that yielded no episode (malformed, or nothing to sample)."""
    return episode_error_record("-", scene_id, None, error)


def episode_error_record(episode_id: str, scene_id: str, category: str | None, error: str,
                         geodesic: float | None = None) -> dict:
    """The record of an episode that could not run at all."""
    return episode_record(episode_id, scene_id, category, geodesic, error=error)


@dataclasses.dataclass(frozen=True)
class HousePlan:
    """One house's share of a run: its catalog index and name, and either the number of
    episodes to sample (``count``) or the episodes of a file (``episodes``); ``only``, when
    given, keeps the episodes with these ids (a share of the house's episodes handed to one
    Ray worker: the house still samples all ``count``, so each episode is the one a whole-house
    plan runs)."""

    index: int
    name: str
    count: int = 0
    episodes: tuple[Episode, ...] | None = None
    only: frozenset[str] | None = None

    @property
    def episode_ids(self) -> list[str]:
        if self.episodes is not None:
            ids = [e.episode_id for e in self.episodes]
        else:
            ids = [str(k) for k in range(self.count)]
        return ids if self.only is None else [e for e in ids if e in self.only]


def plan_sampled(names: Sequence[str], episodes: int) -> list[HousePlan]:
    """``episodes`` episodes over the houses ``names``, as if each house drew
    ``ceil(episodes / houses)`` and the run took the houses' first episodes in turn, then their
    second, and so on: the first houses get one more than the rest, a house beyond the first
    ``episodes`` gets none (and is never loaded)."""
    S = len(names)
    if S == 0 or episodes <= 0:
        return []
    per = math.ceil(episodes / S)
    extra = episodes - S * (per - 1)  # houses that take a per-th episode
    plans = [HousePlan(k, name, per - 1 + (k < extra)) for k, name in enumerate(names)]
    return [p for p in plans if p.count > 0]


def plan_from_file(names: Sequence[str], episodes: Sequence[Episode]
                   ) -> tuple[list[HousePlan], list[dict]]:
    """The houses of a fixed episode list, in catalog order, and an error record for each
    episode whose house is not among ``names``."""
    index = {name: k for k, name in enumerate(names)}
    by_scene: dict[str, list[Episode]] = {}
    errors = []
    for ep in episodes:
        if ep.scene_id not in index:
            errors.append(episode_error_record(
                ep.episode_id, ep.scene_id, ep.object_category,
                f"scene {ep.scene_id!r} is not in --scenes", ep.geodesic_distance))
            continue
        by_scene.setdefault(ep.scene_id, []).append(ep)
    plans = [HousePlan(index[name], name, episodes=tuple(eps)) for name, eps in by_scene.items()]
    return sorted(plans, key=lambda p: p.index), errors


def ordered_keys(plans: Sequence[HousePlan]) -> list[str]:
    """Every planned episode's key "scene/episode", the houses' first episodes in turn, then
    their second, and so on (so the first keys spread over the houses)."""
    ids = [[f"{p.name}/{e}" for e in p.episode_ids] for p in plans]
    return [row[r] for r in range(max(map(len, ids), default=0)) for row in ids if r < len(row)]


class EpisodeFeed:
    """Jobs house by house for the scheduler.

    Args:
      catalog: the run's houses (``eval.world.scene_catalog.SceneCatalog``).
      plans: what each house runs.
      pool: the agent's scene pool (the feed holds the house it hands out episodes of).
      seed: the run's seed (episode sampling and each episode's seed).
      protocol: the run's ``eval.world.protocol.Protocol`` (geodesic bounds, view point radius).
      done: keys of episodes already finished (a resumed run): skipped, and a house with
        nothing left is not loaded.
      recorded: scenes whose scene-level error is already on disk.
      prefetch: prepare the next house (convert it, sample its episodes) on a background
        thread while the current episodes run.
    """

    def __init__(self, catalog, plans: Sequence[HousePlan], pool: ScenePool, seed: int,
                 protocol, done: set[str] = frozenset(), recorded: set[str] = frozenset(),
                 prefetch: bool = True):
        self.catalog, self.pool, self.seed, self.protocol = catalog, pool, seed, protocol
        self.plans = list(plans)
        self.done, self.recorded = set(done), set(recorded)
        self.keys = ordered_keys(self.plans)
        self.errors: list[dict] = []  # error records found since the last take_errors
        self._next_plan = 0
        self._queue: list[EpisodeJob] = []
        self._held: int | None = None  # the pool slot of the house being handed out
        self._release: int | None = None
        self._pending: dict[int, Future] = {}  # catalog index: (scene, episodes, error)
        self._last: tuple[int, tuple] | None = None  # the house opened last, if opened next too
        self._executor = ThreadPoolExecutor(1, "mvpnav-prefetch") if prefetch else None

    def add(self, plans: Sequence[HousePlan], done: set[str] = frozenset(),
            recorded: set[str] = frozenset()) -> None:
        """More work after the plans given at the start (a Ray worker's feed, topped up by the
        driver): ``plans`` go after the others, ``done`` and ``recorded`` as in the
        constructor."""
        self.plans += plans
        self.keys += ordered_keys(plans)
        self.done |= set(done)
        self.recorded |= set(recorded)

    @property
    def exhausted(self) -> bool:
        """Whether every job has been handed out."""
        return not self._queue and self._next_plan >= len(self.plans)

    def take_errors(self) -> list[dict]:
        """The error records found since the last call."""
        out, self.errors = self.errors, []
        return out

    def next(self) -> EpisodeJob | None:
        """The next job, or None when none is left."""
        if self._release is not None:  # the agent holds it now if it ran its last job
            self.pool.release(self._release)
            self._release = None
        while not self._queue and self._next_plan < len(self.plans):
            self._open(self._next_plan)
            self._next_plan += 1
        if not self._queue:
            return None
        job = self._queue.pop()
        if not self._queue:
            self._release, self._held = self._held, None
        return job

    def _open(self, k: int) -> None:
        """Put the house of plan ``k`` in the pool and queue its unfinished episodes; start
        preparing the next house with work."""
        plan = self.plans[k]
        if not self._has_work(plan):
            return
        pending = self._pending.pop(plan.index, None)
        if pending is not None:
            prepared = pending.result()
        elif self._last is not None and self._last[0] == plan.index:  # a share of the same house
            prepared = self._last[1]
        else:
            prepared = self._prepare(plan)
        # kept only for a share of the same house next (a Ray worker's): else it would keep
        # a released house alive
        same_next = k + 1 < len(self.plans) and self.plans[k + 1].index == plan.index
        self._last = (plan.index, prepared) if same_next else None
        scene, episodes, error = prepared
        self._prefetch_after(k)
        if error is not None:
            self._scene_error(plan.name, error)
            return
        house = self.pool.acquire(plan.name, lambda: scene)
        scene = self.pool.scene(house)
        if plan.only is not None:
            episodes = [ep for ep in episodes if ep.episode_id in plan.only]
        if plan.episodes is not None:
            episodes = [ep for ep in episodes if self._navigable_start(scene, ep)]
        jobs = [EpisodeJob(f"{plan.name}/{ep.episode_id}", ep, scene,
                           episode_seed(self.seed, f"{plan.name}/{ep.episode_id}"))
                for ep in episodes]
        jobs = [j for j in jobs if j.key not in self.done]
        if not jobs:
            self.pool.release(house)
            return
        # popped from the end: the longest first, so a house's short episodes end its share
        self._queue = sorted(jobs, key=lambda j: (j.episode.geodesic_distance, j.key))
        self._held = house

    def _has_work(self, plan: HousePlan) -> bool:
        return any(f"{plan.name}/{e}" not in self.done for e in plan.episode_ids)

    def _prepare(self, plan: HousePlan):
        """(scene, episodes, None), or (None, None, why) for a house that does not load or
        hosts no episode. Runs on the prefetch thread too: it reads the catalog and samples,
        nothing the main thread touches meanwhile."""
        try:
            scene = self.catalog.load(plan.index)
        except LOAD_ERRORS as err:
            return None, None, f"malformed scene ({self.catalog.entries[plan.index].source}): {err}"
        if plan.episodes is not None:
            return scene, list(plan.episodes), None
        proto = self.protocol
        try:
            episodes = sample_episodes(scene, plan.count, self.seed,
                                       min_geodesic=proto.min_geodesic,
                                       max_geodesic=proto.max_geodesic,
                                       view_point_radius=proto.view_point_radius)
        except EpisodeSamplingError as err:
            return None, None, f"no episodes: {err.reason}"
        return scene, episodes, None

    def _prefetch_after(self, k: int) -> None:
        """Prepare the next house with work after plan ``k`` on the background thread, so that
        converting and sampling it overlaps the episodes in flight."""
        if self._executor is None:
            return
        k += 1
        while k < len(self.plans) and not self._has_work(self.plans[k]):
            k += 1
        if k < len(self.plans) and self.plans[k].index not in self._pending \
                and self.plans[k].index != self.plans[k - 1].index:
            self._pending[self.plans[k].index] = self._executor.submit(self._prepare,
                                                                       self.plans[k])

    def close(self) -> None:
        """Stop the prefetch thread (a prepared house not yet opened is dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def _navigable_start(self, scene, ep: Episode) -> bool:
        """Whether ``ep`` starts on a navigable cell of ``scene``; records it if not."""
        i, j = (int(np.floor((ep.start_position[a] - scene.grid.origin[a]) / scene.grid.cell_size))
                for a in (1, 0))
        H, W = scene.grid.shape
        if 0 <= i < H and 0 <= j < W and scene.navigable[i, j]:
            return True
        key = f"{ep.scene_id}/{ep.episode_id}"
        if key not in self.done:
            self.errors.append(episode_error_record(
                ep.episode_id, ep.scene_id, ep.object_category,
                f"start {tuple(round(v, 3) for v in ep.start_position)} is not navigable in "
                f"scene {ep.scene_id!r}", ep.geodesic_distance))
            self.done.add(key)
        return False

    def _scene_error(self, name: str, error: str) -> None:
        if name not in self.recorded:
            self.errors.append(error_record(name, error))
            self.recorded.add(name)
