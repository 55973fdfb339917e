"""``mvpnav eval``: a config in, a folder of results out (episodes.jsonl, summary.json, report.md,
plots), resumable.

The run: open the scenes as a catalog (names only; a house is converted when its first episode
is due, ``eval.run.episode_feed``), plan each house's episodes (sampled, spread over the houses, or a
fixed episode file), build the perception and reasoning backends and the ``BatchAgent``, and let
the ``Scheduler`` run every episode not finished yet, house by house. A malformed house, or one
where no episode can be sampled, is recorded as an error. Each record says which backends stood
in for which foundation models.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from eval.agent import AgentSettings, BatchAgent
from eval.run import compile_log
from eval.run.config import (RUN_KEYS_BESIDE_RESULTS, EvalConfig, backend_specs, config_to_dict,
                             planner_params, protocol_of)
from eval.run.episode_feed import (EpisodeFeed, HousePlan, ordered_keys, plan_from_file,
                                   plan_sampled)
from eval.world.episodes import goal_set
from eval.world.habitat_io import read_episodes
from eval.run.output_folder import hold, writing
from eval.run.progress import Progress
from eval.run.report import (plot_per_category, plot_trajectories, plot_value_layers, results_table,
                         summarize, trajectory_sample, write_report, write_summary)
from eval.world.scene_catalog import SceneCatalog, open_catalog
from eval.run.scheduler import RunFiles, Scheduler

__all__ = ["settings_from_config", "make_reasoner_from_config", "plan_run", "run_eval",
           "backend_notes", "agent_stats"]


MAP_NOTE = ("each episode's map spans its scene's raster grid (the house's bounding box, not its "
            "contents)")


def settings_from_config(cfg: EvalConfig) -> AgentSettings:
    """The agent's settings from a config's protocol, planner, perception and agent sections."""
    a, p = cfg.agent, cfg.perception
    fields = {f.name for f in dataclasses.fields(AgentSettings)}
    agent = {k: v for k, v in dataclasses.asdict(a).items() if k in fields}
    return AgentSettings(protocol=protocol_of(cfg), params=planner_params(cfg),
                         gssl_capacity=p.gssl_capacity, occupancy_stride=p.occupancy_stride,
                         min_baseline=p.min_baseline, iou_threshold=p.iou_threshold,
                         map_range=p.map_range, free_space=p.free_space, **agent)


def make_reasoner_from_config(cfg: EvalConfig):
    """The reasoning backend: "uniform" when ``agent.llm_rating`` is off (the paper's ablation),
    else ``reasoning.backend``; judge mode simulated at ``reasoning.judge_accuracy``."""
    from perception.reasoning import SimulatedJudge, cooccurrence_reasoner, make_reasoner

    r = cfg.reasoning
    judge = SimulatedJudge(accuracy=1.0 if cfg.perception.oracle else r.judge_accuracy,
                           seed=cfg.run.seed)
    name = r.backend if cfg.agent.llm_rating else "uniform"
    if name == "chat":  # the prior answers (and judges, without images) when the server fails
        return make_reasoner("chat", fallback=cooccurrence_reasoner(judge=judge),
                             **dataclasses.asdict(r.chat))
    return make_reasoner(name, judge=judge)


def plan_run(cfg: EvalConfig) -> tuple[SceneCatalog, list[HousePlan], list[dict]]:
    """The run's houses (``run.scenes``, opened lazily) and what each runs: ``run.episodes``
    sampled episodes spread over the houses (``plan_sampled``), or the episodes of
    ``run.episodes_file``; and an error record for each file episode whose house is not in the
    catalog.

    Raises:
      ValueError: no house has an episode to run.
    """
    run = cfg.run
    catalog = open_catalog(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                           seed=run.seed)
    if run.episodes_file is None:
        plans, errors = plan_sampled(catalog.names(), run.episodes), []
    else:
        plans, errors = plan_from_file(catalog.names(), read_episodes(run.episodes_file))
    if not plans:
        raise ValueError(f"no episode to run from --scenes {run.scenes!r}"
                         + "".join(f"; {e['error']}" for e in errors[:3]))
    return catalog, plans, errors


def _fingerprint(cfg: EvalConfig, keys) -> str:
    """What fixes a run's results: the config less where it is written and its batch size (an
    episode's result does not depend on it), and the episode list."""
    d = config_to_dict(cfg)
    for key in RUN_KEYS_BESIDE_RESULTS:
        d["run"].pop(key, None)
    return json.dumps({"config": d, "jobs": list(keys)}, sort_keys=True)


def run_eval(cfg: EvalConfig, *, resume: bool = False, progress: bool = True,
             stream=None) -> dict:
    """Run (or resume) the evaluation ``cfg`` describes; returns the summary.

    The folder is held (``eval.run.output_folder.hold``) from the first check to the report.

    Raises:
      eval.run.scheduler.ResumeError: ``resume`` on a folder of another run.
      FileExistsError: the folder holds results and ``resume`` is off.
      eval.run.output_folder.FolderInUse: another run writes into the folder.
      eval.run.output_folder.WriteFailed: a write into the folder failed (its file named).
    """
    with hold(cfg.run.out):
        # the stream is looked up now, not at import: a caller (a test) may have replaced it
        return _run_eval(cfg, resume, progress, sys.stderr if stream is None else stream)


def _run_eval(cfg: EvalConfig, resume: bool, progress: bool, stream) -> dict:
    out = Path(cfg.run.out)
    if not resume and (out / "episodes.jsonl").exists():
        raise FileExistsError(f"{out} already holds a run (episodes.jsonl); pass --resume to "
                              "continue it or choose another --out")
    run = cfg.run
    started, started_unix = time.perf_counter(), time.time()
    compile_log.start()
    catalog, plans, errors = plan_run(cfg)
    keys = ordered_keys(plans) + [f"{e['scene_id']}/{e['episode_id']}" for e in errors]
    files = RunFiles(out, _fingerprint(cfg, keys))
    sample = keys[:cfg.agent.trajectory_samples]
    if run.ray is None:
        scheduler, agent_of = _local_scheduler(cfg, catalog, plans, files, keys, sample)
    else:
        from eval.run.ray_executor import RayScheduler, WorkerRecipe, ray_pool

        pool = ray_pool(run)
        scheduler = RayScheduler(pool, WorkerRecipe(cfg), plans, files, keys=keys,
                                 checkpoint_every=run.checkpoint_every, sample=sample)
    kept = scheduler.restore() if resume else []
    have = {(r["scene_id"], r["episode_id"]) for r in kept}
    for e in errors:
        if (e["scene_id"], e["episode_id"]) not in have:
            files.append(e)
    bar = Progress(len(keys) - len(errors), stream=stream,
                   already_done=int(scheduler.finished.sum()), disable=not progress)
    first, last = [], [None]

    def on_record(record):
        last[0] = time.perf_counter() - started
        if not first:
            first.append(last[0])
        bar.add(record)

    scheduler.on_record = on_record
    try:
        scheduler.run()
    finally:
        bar.close()
        files.close()
    wall = time.perf_counter() - started
    if run.ray is None:
        notes, stats = agent_of()
        executor = {"kind": "local"}
    else:
        notes, stats = scheduler.notes, scheduler.stats
        executor = {**pool.describe(), "driver_cpu_s": scheduler.driver_cpu_s}
    notes = {**notes, "map": MAP_NOTE}
    summary = summarize(files.read_records(), protocol_of(cfg).as_dict(), config_to_dict(cfg),
                        notes)
    ran = int(scheduler.finished.sum()) - len(kept)
    summary["run"] = {
        "wall_s": wall, "episodes_run": ran, "episodes_kept": len(kept),
        "episodes_per_hour": 3600.0 * ran / wall if wall > 0 else None,
        "first_record_s": first[0] if first else None, "last_record_s": last[0],
        "first_step_unix": scheduler.first_step,
        "houses": len(catalog), "executor": executor,
        # when this process compiled (or loaded from the cache) a kernel: the run's on Ray is
        # its workers', which these do not hold
        **({"compile_unix": compile_log.times(started_unix)} if run.ray is None else {}),
        # a backend that calls a model counts its requests (this process's, not a resumed
        # run's earlier ones)
        **(stats or {"reasoning": None}),
    }
    # every record is synced by now: a failed write of the summary, a plot or the report names
    # its file (eval.run.report), and --resume writes them again
    write_summary(out, summary)
    records = files.read_records()
    plots = _plots(files, summary, catalog, sample, cfg)
    with writing(out / "videos", "the videos"):
        videos = _videos(out, records, run.videos)
    write_report(out, summary, plots, videos, records)
    return summary


def _local_scheduler(cfg: EvalConfig, catalog, plans, files: RunFiles, keys, sample):
    """The scheduler of a run in this process, and a function giving, after the run, the
    notes on its backends and its agent's figures (``agent_stats``)."""
    from perception.backends import make_backends

    run = cfg.run
    geometry, segmentation = make_backends(backend_specs(cfg))
    reasoner = make_reasoner_from_config(cfg)
    agent = BatchAgent(settings_from_config(cfg), geometry, segmentation, reasoner,
                       run.batch_size)
    feed = EpisodeFeed(catalog, plans, agent.pool, run.seed, protocol_of(cfg),
                       prefetch=run.prefetch)
    scheduler = Scheduler(agent, feed, files, checkpoint_every=run.checkpoint_every,
                          sample=sample, keys=keys, record_decisions=run.record_decisions)

    def after():
        return backend_notes(geometry, segmentation, reasoner), agent_stats(agent, catalog,
                                                                            reasoner)

    return scheduler, after


def backend_notes(geometry, segmentation, reasoner) -> dict:
    """The summary's notes on what stood in for which model: each backend's description."""
    return {"geometry": geometry.description, "segmentation": segmentation.description,
            "reasoning": getattr(reasoner, "description", reasoner.name)}


def agent_stats(agent, catalog, reasoner, latencies: bool = False) -> dict:
    """The summary's figures of one agent: houses loaded, scene cache, pool, compilations,
    reasoning requests (``stats()`` of a backend that calls a model; with ``latencies``, also
    every request's seconds, for ``ray_executor.merge_stats`` to pool)."""
    reasoning = reasoner.stats() if hasattr(reasoner, "stats") else None
    if reasoning is not None and latencies:
        reasoning = {**reasoning, "latencies": reasoner.latencies()}
    return {
        "houses_loaded": agent.pool.loads,
        "scene_cache": {"hits": catalog.cache_hits, "misses": catalog.cache_misses},
        "pool": {"slots": agent.pool.capacity, "shapes": [list(x) for x in agent.pool.shapes]},
        "compilations": {"step per pool shape": dict(agent.traces),
                         "stage solver crop shapes": sorted("x".join(map(str, k))
                                                            for k in agent.planner._stages)},
        "reasoning": reasoning}


def _videos(out: Path, records: list[dict], k: int) -> dict[str, str]:
    """Videos of ``k`` episodes (``eval.run.replay.select_videos``): {key: file relative to
    ``out``}."""
    from eval.run.replay import Replayer, select_videos, video_path  # it builds on this module

    keys = select_videos(records, k)
    if not keys:
        return {}
    replayer = Replayer(out)
    return {key: str(replayer.replay(key, video_path(out, key)).video.relative_to(out))
            for key in keys}


def _plots(files: RunFiles, summary: dict, catalog, sample, cfg: EvalConfig) -> dict:
    """The report's figures from the kept samples (their houses loaded again: from the disk
    cache, usually)."""
    out = files.out
    plots_dir = out / "plots"
    plots_dir.mkdir(exist_ok=True)
    plots = {"SR and SPL per category": plot_per_category(plots_dir / "per_category.png", summary)}
    records = {f"{r['scene_id']}/{r['episode_id']}": r for r in files.read_records()}
    panels, layers = [], []
    radius = protocol_of(cfg).view_point_radius
    for key in sample:
        path = files.sample_path(key)
        r = records.get(key)
        if not path.exists() or r is None:
            continue
        data = np.load(path)
        scene = catalog.load(catalog.index(r["scene_id"]))
        verdict = "success" if r.get("success") else "failure"
        title = f"{r['object_category']}: {verdict}, SPL {r.get('spl', 0):.2f}"
        goals = goal_set(scene, r["object_category"], radius).view_points
        panels.append(trajectory_sample(scene, data["trajectory"], goals, title))
        if len(layers) < cfg.agent.value_map_snapshots and "snapshot_total" in data:
            snap = {k[len("snapshot_"):]: data[k] for k in data.files if k.startswith("snapshot_")}
            snap["title"] = str(snap["title"])
            snap["cell_size"] = float(snap["cell_size"])
            layers.append(snap)
    if panels:
        plots["Trajectories"] = plot_trajectories(plots_dir / "trajectories.png", panels)
    for n, snap in enumerate(layers):
        plots[f"Value map ({snap['title']})"] = plot_value_layers(
            plots_dir / f"value_map_{n}.png", snap)
    return {name: str(Path(p).relative_to(out)) for name, p in plots.items()}


def print_results(summary: dict, out: str | Path, stream=None) -> None:
    """The headline table, then how long the run took and where its report is (on ``stream``,
    default ``sys.stdout``)."""
    stream = sys.stdout if stream is None else stream
    print(results_table(summary), file=stream)
    print(run_footer(summary, out), file=stream)


def run_footer(summary: dict, out: str | Path) -> str:
    """``100 episodes in 5 min 50 s (1029 episodes per hour); report: runs/x/report.md``; a
    resumed run also says how many records it kept."""
    run = summary["run"]
    minutes, seconds = divmod(round(run["wall_s"]), 60)
    took = f"{minutes} min {seconds} s" if minutes else f"{seconds} s"
    rate = run["episodes_per_hour"]
    line = f"{run['episodes_run']} episodes in {took}"
    if rate:
        line += f" ({rate:.0f} episodes per hour)"
    if run.get("episodes_kept"):
        line += f", {run['episodes_kept']} kept from before"
    return f"{line}; report: {Path(out) / 'report.md'}"
