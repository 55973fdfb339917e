"""Runs on Ray: one actor per worker holding a batched agent, the driver feeding it houses and
writing every record itself.

``run.ray`` (``--ray``) picks the cluster: ``local:N`` starts one on this machine with N workers,
``auto`` joins the cluster ``RAY_ADDRESS`` or a running ``ray start`` names, anything else is
the address of one to join. Each worker (``EvalWorker``) is a Ray actor with
``run.ray_cpus_per_worker`` CPUs (default: this machine's cores shared out on ``local:N``, one
on a cluster): its own XLA host devices and torch threads sized to them, its own catalog of the
run's houses (read from a path every node sees; converted houses cached on its disk), its own
agent and episode feed.

The driver (``RayScheduler``) cuts the run into units, a house's episodes (at most a batch of
them; a big house is shared out), and hands each worker units as its slots free up: every call
to ``EvalWorker.advance`` tops the worker up to its slots and one unit queued and returns the records
finished in the meantime (about every ``ADVANCE_S`` seconds), so the worker's slots never drain
between calls and a slow worker holds nobody back. Within a unit the worker's feed runs the
longest episodes first, as a local run does. The driver alone appends ``episodes.jsonl``, saves
the samples and checkpoints (``RecordBook``): the folder is a local run's, and so is resume.

Records equal a local run's: every episode's random streams come from its own seed, a house's
episodes from its own generator (a worker handed part of a house samples all of it and runs its
share), and results do not depend on the batch or the batching strategy. A worker that dies
(killed, out of memory, its node lost) takes its in-flight episodes with it; the driver puts
every job it had handed that worker and not seen finished back at the front of the queue for
the others, so each episode is recorded once.
"""
from __future__ import annotations

import atexit
import dataclasses
import os
import re
import time
from collections import Counter, deque
from pathlib import Path
from typing import Sequence

from eval.run.config import parse_ray
from eval.run.scheduler import CtrlC, RecordBook, RunFiles, _scene_key, record_key

__all__ = ["RAY_MISSING", "RayError", "WorkersLost", "WorkerRecipe", "EvalWorker", "RayPool",
           "ray_pool", "close_pool", "RayScheduler", "merge_stats"]

RAY_MISSING = ("--ray needs Ray, an optional dependency: pip install -e '.[ray]' "
               "(make setup installs it)")


class RayError(RuntimeError):
    """Ray cannot be used: not installed, or the cluster cannot hold a worker."""


class WorkersLost(RuntimeError):
    """Every worker was lost; the finished episodes are on disk."""


ADVANCE_S = 2.0  # how long a worker steps before it returns what finished


@dataclasses.dataclass(frozen=True)
class WorkerRecipe:
    """What a worker builds its agent from: the run's config (a sweep group's), the sweep
    points it runs (name, ``PlannerParams``; None in an eval), the keys whose samples the
    report keeps, and the run's files sent through the object store (``eval.run.ray_data``)."""

    config: object  # EvalConfig
    points: tuple | None = None
    sample: frozenset = frozenset()
    shipped: dict = dataclasses.field(default_factory=dict)  # path: ObjectRef of its pack()


def merge_stats(stats: Sequence[dict]) -> dict:
    """The workers' ``agent_stats`` (with ``latencies``) as one: counts summed, shapes joined,
    latencies pooled (medians and percentiles over every worker's requests)."""
    from perception.reasoning.chat import latency_summary

    steps = Counter()
    for s in stats:
        steps.update(s["compilations"]["step per pool shape"])
    out = {"houses_loaded": sum(s["houses_loaded"] for s in stats),
           "scene_cache": {k: sum(s["scene_cache"][k] for s in stats) for k in ("hits", "misses")},
           "pool": {"slots": sum(s["pool"]["slots"] for s in stats),
                    "shapes": [list(x) for x in sorted({tuple(x) for s in stats
                                                        for x in s["pool"]["shapes"]})]},
           "compilations": {"step per pool shape": dict(steps), "stage solver crop shapes": sorted(
               {x for s in stats for x in s["compilations"]["stage solver crop shapes"]})},
           "reasoning": None}
    reasoning = [s["reasoning"] for s in stats if s["reasoning"] is not None]
    if reasoning:
        merged = {k: v for k, v in reasoning[0].items() if k != "latencies"}
        for key in ("requests", "valid_replies", "cache_hits", "fallbacks"):
            merged[key] = sum(r[key] for r in reasoning)
        failures = Counter()
        for r in reasoning:
            failures.update(r["failures"])
        merged["failures"] = dict(sorted(failures.items()))
        merged["latency_s"] = latency_summary([x for r in reasoning for x in r["latencies"]])
        out["reasoning"] = merged
    return out


class EvalWorker:
    """A Ray actor: one batched agent and its feed, fed units of houses by the driver.

    Args:
      cpus: the CPUs Ray gives it: its XLA host devices and torch threads.
      cores: the cores to pin it to (a cluster started on this machine), or None.
    """

    def __init__(self, cpus: int, cores: Sequence[int] | None = None):
        if cores:
            os.sched_setaffinity(0, set(cores))
        flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "",
                       os.environ.get("XLA_FLAGS", ""))
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cpus}".strip()
        import torch

        torch.set_num_threads(cpus)
        from eval.run.cli import enable_compilation_cache

        enable_compilation_cache()
        self.cpus = cpus
        self._agent = None  # (agent_key, agent, catalog, reasoner, notes)
        self._feed, self._sample, self._decisions = None, set(), False
        self._first_step: float | None = None

    def pid(self) -> int:
        return os.getpid()

    def setup(self, recipe: WorkerRecipe) -> dict:
        """Build the agent (kept from the last call while the config's ``agent_key`` is the
        same: a sweep's rounds) and an empty feed for ``recipe``; returns the notes on its
        backends (which model each backend stands for), or ``{"missing": [paths]}``: the run's
        files this node lacks (all of them with ``run.ray_ship_data``) and ``recipe`` does not
        ship."""
        import ray
        from perception.backends import make_backends

        from eval.agent import BatchAgent
        from eval.run.config import backend_specs, protocol_of
        from eval.run.episode_feed import EpisodeFeed
        from eval.run.evaluate import (backend_notes, make_reasoner_from_config,
                                       settings_from_config)
        from eval.run.ray_data import missing_paths, unpack, with_paths
        from eval.run.sweep_spec import agent_key
        from eval.world.scene_catalog import open_catalog

        cfg = recipe.config
        wanted = missing_paths(cfg.run, force=cfg.run.ray_ship_data)
        if any(p not in recipe.shipped for p in wanted):
            return {"missing": [p for p in wanted if p not in recipe.shipped]}
        self.close()
        key = agent_key(cfg)
        if self._agent is None or self._agent[0] != key:
            self._agent = None  # the last agent goes before the next is built
            cfg = with_paths(cfg, {p: unpack(ray.get(recipe.shipped[p])) for p in wanted})
            run = cfg.run
            catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                                   seed=run.seed)
            geometry, segmentation = make_backends(backend_specs(cfg))
            reasoner = make_reasoner_from_config(cfg)
            agent = BatchAgent(settings_from_config(cfg), geometry, segmentation, reasoner,
                               run.batch_size)
            self._agent = (key, agent, catalog, reasoner,
                           backend_notes(geometry, segmentation, reasoner))
        _, agent, catalog, _, notes = self._agent
        run = cfg.run
        feed = EpisodeFeed(catalog, [], agent.pool, run.seed, protocol_of(cfg),
                           prefetch=run.prefetch)
        if recipe.points is not None:
            from eval.run.sweep import PointFeed

            feed = PointFeed(feed, list(recipe.points))
        self._feed, self._sample = feed, set(recipe.sample)
        self._decisions = run.record_decisions
        return notes

    def advance(self, units: Sequence[tuple], more: bool, budget_s: float = ADVANCE_S) -> dict:
        """Queue ``units`` ((HousePlan, done keys, recorded scenes)) and step until about
        ``budget_s`` has passed with a record to return, or until the worker has nothing left
        to do (``more``: the driver holds more work, so return as soon as a slot is free and
        nothing is queued).

        Returns:
          {"records": [(record, sample arrays or None, decision records or None)], "idle": no
           job left,
           "first_step": time.time() of the worker's first step, "worker": its pid}
        """
        from eval.run.scheduler import job_key, sample_arrays, tagged

        agent, feed, sample = self._agent[1], self._feed, self._sample
        for plan, done, recorded in units:
            feed.add([plan], set(done), set(recorded))
        started, out = time.monotonic(), []
        idle = False
        while True:
            for slot in agent.free_slots():
                job = feed.next()
                if job is None:
                    break
                agent.start(slot, job, snapshot=job_key(job) in sample,
                            decisions=self._decisions)
            out += [(e, None, None) for e in feed.take_errors()]
            if not agent.busy and feed.exhausted:
                idle = True
                break
            if more and feed.exhausted and agent.free_slots():
                break
            for outcome in agent.step():
                ok = outcome.record["error"] is None
                kept = ok and job_key(outcome.job) in sample
                out.append((tagged(outcome), sample_arrays(outcome) if kept else None,
                            outcome.decisions if ok else None))
            if self._first_step is None:
                self._first_step = time.time()
            if out and time.monotonic() - started >= budget_s:
                break
        return {"records": out, "idle": idle, "first_step": self._first_step,
                "worker": os.getpid()}

    def stats(self) -> dict:
        """The agent's figures (``eval.run.evaluate.agent_stats``)."""
        from eval.run.evaluate import agent_stats

        _, agent, catalog, reasoner, _ = self._agent
        return agent_stats(agent, catalog, reasoner, latencies=True)

    def close(self) -> None:
        """Stop the feed's prefetch thread."""
        if self._feed is not None:
            self._feed.close()
            self._feed = None


class RayPool:
    """A Ray cluster (started or joined) and its workers.

    Args:
      spec: ``local:N``, ``auto`` or an address (``parse_ray``).
      cpus_per_worker: CPUs per worker; None: this machine's cores shared out (``local:N``),
        one on a cluster.

    Raises:
      RayError: Ray is not installed (how to install it), or the cluster has fewer CPUs than
        one worker needs.
    """

    def __init__(self, spec: str, cpus_per_worker: int | None = None):
        self.requested = (spec, cpus_per_worker)
        try:
            import ray
        except ImportError:
            raise RayError(RAY_MISSING) from None
        import logging

        where, n = parse_ray(spec)
        self.spec = spec
        root = str(Path(__file__).resolve().parents[2])  # workers import this checkout
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        env = {"env_vars": {"PYTHONPATH": path}}
        quiet = {"include_dashboard": False, "log_to_driver": False,
                 "logging_level": logging.WARNING, "runtime_env": env}
        self.started = where == "local"
        cores = os.cpu_count() or 1
        if self.started:
            cpus = cpus_per_worker or max(1, cores // n)
            ray.init(address="local", num_cpus=n * cpus, **quiet)
        else:
            cpus = cpus_per_worker or 1
            ray.init(address=where, **quiet)
            n = int(ray.available_resources().get("CPU", 0) // cpus)  # what is free now
            if n < 1:
                ray.shutdown()
                raise RayError(f"the Ray cluster at {spec} has "
                                   f"{ray.available_resources().get('CPU', 0)} CPUs free, fewer "
                                   f"than one worker's --ray-cpus-per-worker={cpus}")
        self.cpus = cpus
        self.address = ray.get_runtime_context().gcs_address
        actor = ray.remote(num_cpus=cpus, max_restarts=0)(EvalWorker)
        # on this machine each worker gets cores of its own (Ray counts CPUs, it does not pin)
        pins = [[(k * cpus + c) % cores for c in range(cpus)] if self.started else None
                for k in range(n)]
        self.workers = [actor.remote(cpus, pins[k]) for k in range(n)]
        self.lost: list[dict] = []  # describe()'s "lost"
        self.shipped: dict = {}  # path: ObjectRef of the run files sent to workers (ray_data)

    def describe(self) -> dict:
        """``summary.json``'s ``executor``: the cluster, its workers, those lost (why, and how
        many of the run's jobs went back to the queue with each)."""
        return {"kind": "ray", "spec": self.spec, "address": self.address,
                "workers": len(self.workers) + len(self.lost), "cpus_per_worker": self.cpus,
                "workers_lost": len(self.lost), "lost": list(self.lost),
                "shipped": sorted(self.shipped)}

    def drop(self, worker, error: Exception, requeued: int = 0) -> None:
        """Stop using ``worker`` (it died of ``error``), whose ``requeued`` jobs run again."""
        self.workers.remove(worker)
        self.lost.append({"error": f"{type(error).__name__}: {error}".splitlines()[0][:300],
                          "jobs_requeued": requeued})

    def close(self) -> None:
        import ray

        if ray.is_initialized():  # at exit Ray may have shut itself down first
            for w in self.workers:
                ray.kill(w)
            if self.started:
                ray.shutdown()
        self.workers = []


_POOL: list[RayPool] = []  # the process's pool: an ablation's runs share their workers


def ray_pool(run) -> RayPool:
    """The pool for ``run``'s ``ray`` and ``ray_cpus_per_worker`` (a ``RunConfig``), started
    once per process and reused by the runs that follow (``mvpnav ablate``) unless it lost a
    worker; closed at exit."""
    wanted = (run.ray, run.ray_cpus_per_worker)
    if _POOL and _POOL[0].requested == wanted and not _POOL[0].lost:
        return _POOL[0]
    close_pool()
    _POOL.append(RayPool(*wanted))
    return _POOL[0]


@atexit.register
def close_pool() -> None:
    """Stop the process's pool (and the cluster it started)."""
    while _POOL:
        _POOL.pop().close()


@dataclasses.dataclass
class _Unit:
    """A share of one house: its plan (``only`` the episodes), the job keys it covers."""

    plan: object  # HousePlan
    keys: set


class RayScheduler(RecordBook):
    """Runs a run's houses on the workers of ``pool``, writing to ``files``.

    Args:
      pool: the cluster and its workers.
      recipe: what each worker builds its agent from.
      plans: every house's share of the run (``eval.run.episode_feed.HousePlan``).
      files: the run's folder.
      keys: every job key of the run.
      points: the sweep points' names (job keys "point/scene/episode"), or None (an eval).
      plan_errors: records of jobs that cannot run, written at the start unless on disk.
      checkpoint_every, sample, on_record: as ``RecordBook``'s.

    After ``run``: ``notes`` (the backends, from the first worker), ``stats`` (``merge_stats``
    of the workers that finished) and ``driver_cpu_s`` (the CPU time the driver spent feeding
    the workers and writing: what bounds how many workers one driver feeds).
    """

    def __init__(self, pool: RayPool, recipe: WorkerRecipe, plans: Sequence, files: RunFiles, *,
                 keys: Sequence[str], points: Sequence[str] | None = None,
                 plan_errors: Sequence[dict] = (), checkpoint_every: int = 10,
                 sample: Sequence[str] = (), on_record=None):
        self.done: set[str] = set()
        self.recorded: set[str] = set()
        super().__init__(files, keys, checkpoint_every=checkpoint_every, sample=sample,
                         on_record=on_record, done=self.done, recorded=self.recorded)
        self.pool, self.plans = pool, list(plans)
        self.recipe = dataclasses.replace(recipe, sample=frozenset(sample))
        self.points = list(points) if points is not None else None
        self.plan_errors = list(plan_errors)
        batch = recipe.config.run.batch_size
        # episodes per unit: half a batch, so the last units spread over the workers
        self.chunk = max(1, -(-batch // (2 * len(self.points or [None]))))
        # jobs a worker holds: its slots and one unit queued (a slot frees about every 2 s of
        # a 1,500-episode-per-hour worker; more queued would sit there while another worker
        # drains at the end of the run)
        self.target = batch + self.chunk * len(self.points or [None])
        self.notes: dict | None = None
        self.stats: dict | None = None
        self.driver_cpu_s: float | None = None  # this process's CPU time in run()

    # ------------------------------------------------------------------ units

    def _key(self, point: str | None, scene: str, episode: str) -> str:
        return f"{scene}/{episode}" if point is None else f"{point}/{scene}/{episode}"

    def _scene(self, point: str | None, scene: str) -> str:
        return scene if point is None else f"{point}/{scene}"

    def _unit(self, plan, ids: Sequence[str]) -> _Unit | None:
        """The unit running episodes ``ids`` of ``plan`` for every point that has not finished
        them, or None when nothing is left."""
        keys = {self._key(n, plan.name, e) for e in ids for n in self.points or [None]
                if self._scene(n, plan.name) not in self.recorded}
        keys = {k for k in keys if not self.is_finished(k)}
        if not keys:
            return None
        live = [e for e in ids if any(self._key(n, plan.name, e) in keys
                                      for n in self.points or [None])]
        return _Unit(dataclasses.replace(plan, only=frozenset(live)), keys)

    def _units(self) -> deque:
        """Every house's unfinished episodes, in plan order, a unit per ``chunk`` episodes."""
        units = deque()
        for plan in self.plans:
            ids = plan.episode_ids
            for start in range(0, len(ids), self.chunk):
                unit = self._unit(plan, ids[start:start + self.chunk])
                if unit is not None:
                    units.append(unit)
        return units

    def _message(self, unit: _Unit) -> tuple:
        """(plan, the finished keys within it, the scenes recorded for it) for the worker."""
        plan = unit.plan
        done = {self._key(n, plan.name, e) for e in plan.episode_ids
                for n in self.points or [None]} - unit.keys
        recorded = {s for s in (self._scene(n, plan.name) for n in self.points or [None])
                    if s in self.recorded}
        return plan, done, recorded

    # ------------------------------------------------------------------ the run

    def run(self) -> None:
        """Run every unfinished job on the pool's workers. Ctrl-C checkpoints and re-raises,
        leaving a resumable folder.

        Raises:
          WorkersLost: every worker was lost (the records so far stay: resume the run).
        """
        import ray
        from ray.exceptions import RayActorError

        self._write_all([e for e in self.plan_errors if not self.is_finished(record_key(e))])
        queue = self._units()
        held: dict = {}  # worker: [units handed out and not seen finished]
        inflight: dict = {}  # the advance call's ref: worker
        idle: list = []
        interrupted = CtrlC()

        def hand(worker, sent: list) -> bool:
            """Move one unit from the queue to ``worker`` if it holds fewer than ``target``."""
            units = held.setdefault(worker, [])
            if not queue or sum(len(u.keys) for u in units) >= self.target:
                return False
            unit = queue.popleft()
            unit.keys = {k for k in unit.keys if not self.is_finished(k)
                         and k.rsplit("/", 1)[0] not in self.recorded}  # a house that failed
            if unit.keys:
                units.append(unit)
                sent.append(self._message(unit))
            return True

        def call(worker, sent: list | None = None) -> None:
            sent = [] if sent is None else sent
            while hand(worker, sent):
                pass
            inflight[worker.advance.remote(sent, bool(queue))] = worker

        def lose(worker, error) -> None:
            units = held.pop(worker, [])
            self.pool.drop(worker, error, sum(len(u.keys) for u in units))
            for unit in reversed(units):
                queue.appendleft(unit)  # the others run its jobs from their start
            for w in list(idle):
                if queue:
                    idle.remove(w)
                    call(w)
            if not self.pool.workers:
                raise WorkersLost(f"every Ray worker was lost ({self.pool.lost[-1]['error']}); the "
                                   f"finished episodes are in {self.files.records_path}: "
                                   "resume with --resume")

        cpu = time.process_time()
        try:
            self.notes = self._setup(ray, RayActorError, lose)
            first = {w: [] for w in self.pool.workers}
            while any([hand(w, sent) for w, sent in first.items()]):
                pass  # the first units in turn, so a short run spreads over every worker
            for worker, sent in first.items():
                call(worker, sent)
            while inflight:
                interrupted.check()
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
                if not ready:
                    continue
                worker = inflight.pop(ready[0])
                try:
                    out = ray.get(ready[0])
                except RayActorError as error:
                    lose(worker, error)
                    continue
                self._take(out, held[worker])
                if out["idle"] and not queue:
                    if held[worker]:
                        raise RuntimeError(f"a Ray worker ran out of work with jobs "
                                           f"{sorted(k for u in held[worker] for k in u.keys)[:5]} "
                                           "unrecorded")
                    idle.append(worker)
                else:
                    call(worker)
            self.stats = self._stats(ray, RayActorError)
        except KeyboardInterrupt:
            self.checkpoint()
            raise
        finally:
            interrupted.restore()
            self.driver_cpu_s = time.process_time() - cpu
        self.checkpoint()

    def _setup(self, ray, RayActorError, lose) -> dict:
        """Build every worker's agent, shipping the run's files to a worker that lacks them;
        the first worker's notes on its backends."""
        from eval.run.ray_data import pack

        notes = None
        refs = {w.setup.remote(self.recipe): w for w in self.pool.workers}
        for ref, worker in refs.items():
            try:
                got = ray.get(ref)
                if "missing" in got:
                    for path in got["missing"]:
                        if path not in self.pool.shipped:
                            self.pool.shipped[path] = ray.put(pack(path))
                    recipe = dataclasses.replace(self.recipe, shipped={
                        p: self.pool.shipped[p] for p in got["missing"]})
                    got = ray.get(worker.setup.remote(recipe))
            except RayActorError as error:
                lose(worker, error)
                continue
            notes = notes or got
        return notes

    def _take(self, out: dict, units: list) -> None:
        """Write the records of an ``advance`` call and strike them off the worker's units."""
        if out["first_step"] is not None:
            self.first_step = min(self.first_step or out["first_step"], out["first_step"])
        records = []
        for record, arrays, decisions in out["records"]:
            if record["episode_id"] == "-":
                scene = _scene_key(record)
                gone = {self._key(record.get("point"), record["scene_id"], e)
                        for u in units if u.plan.name == record["scene_id"]
                        for e in u.plan.episode_ids}
                for u in units:
                    u.keys -= gone
                if scene in self.recorded:  # each worker with a share of it reports it
                    continue
                self.recorded.add(scene)
            else:
                key = record_key(record)
                for u in units:
                    u.keys.discard(key)
                if self.is_finished(key):
                    continue
                if arrays is not None:
                    self.files.save_sample_arrays(key, arrays)
                if decisions:
                    self.files.save_decisions(key, decisions)
            records.append(record)
        units[:] = [u for u in units if u.keys]
        self._write_all(records)

    def _stats(self, ray, RayActorError) -> dict | None:
        stats = []
        for worker in list(self.pool.workers):
            try:
                stats.append(ray.get(worker.stats.remote()))
            except RayActorError as error:
                self.pool.drop(worker, error)
        return merge_stats(stats) if stats else None
