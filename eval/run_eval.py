"""``mvpnav eval``: a config in, a folder of results out (episodes.jsonl, summary.json, report.md,
plots), resumable.

The run: load the scenes (malformed houses are recorded, not fatal), sample the episodes
(Habitat-style, per scene, interleaved so that a prefix of the list spreads over the houses),
build the perception and reasoning backends and the ``BatchAgent``, and let the ``Scheduler``
run every episode not finished yet. A scene where no episode can be sampled is recorded as an
error as well. Each record says which backends stood in for which foundation models.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from eval.agent import AgentSettings, BatchAgent, EpisodeJob
from eval.config import (EvalConfig, backend_specs, config_to_dict, planner_params, protocol_of)
from eval.episodes import EpisodeSamplingError, goal_set, sample_episodes
from eval.progress import Progress
from eval.report import (plot_per_category, plot_trajectories, plot_value_layers, results_table,
                         summarize, trajectory_sample, write_report, write_summary)
from eval.scene_sources import load_scenes
from eval.scheduler import RunFiles, Scheduler, episode_seed
from eval.sim import stack_scenes

__all__ = ["settings_from_config", "make_reasoner_from_config", "build_jobs", "run_eval"]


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


def build_jobs(scenes, cfg: EvalConfig) -> tuple[list[EpisodeJob], list[dict]]:
    """``run.episodes`` episodes over the scenes, and an error record per scene without any.

    Each scene gets ``ceil(episodes / scenes)`` episodes (seeded by the run's seed and the
    scene); the list takes the scenes' first episodes in turn, then their second, and so on."""
    proto = protocol_of(cfg)
    n = cfg.run.episodes
    per_scene = math.ceil(n / max(len(scenes), 1))
    lists, errors = [], []
    for k, scene in enumerate(scenes):
        try:
            eps = sample_episodes(scene, per_scene, cfg.run.seed, min_geodesic=proto.min_geodesic,
                                  max_geodesic=proto.max_geodesic,
                                  view_point_radius=proto.view_point_radius)
        except EpisodeSamplingError as e:
            errors.append(error_record(scene.name, f"no episodes: {e.reason}"))
            eps = []
        lists.append([(k, ep) for ep in eps])
    jobs = []
    for rank in range(per_scene):
        for eps in lists:
            if rank < len(eps) and len(jobs) < n:
                k, ep = eps[rank]
                key = f"{ep.scene_id}/{ep.episode_id}"
                jobs.append(EpisodeJob(key, ep, k, episode_seed(cfg.run.seed, key)))
    return jobs, errors


def error_record(scene_id: str, error: str) -> dict:
    """The record of a scene that yielded no episode (malformed, or nothing to sample)."""
    return {"episode_id": "-", "scene_id": scene_id, "object_category": None, "success": None,
            "spl": None, "soft_spl": None, "distance_to_goal": None, "num_steps": None,
            "path_length": None, "geodesic_distance": None, "collisions": None,
            "stop_reason": "error", "error": error, "fallbacks": []}


def _fingerprint(cfg: EvalConfig, jobs) -> str:
    """What fixes a run's results: the config less where it is written and its batch size (an
    episode's result does not depend on it), and the episode list."""
    d = config_to_dict(cfg)
    for key in ("out", "batch_size", "checkpoint_every"):
        d["run"].pop(key, None)
    return json.dumps({"config": d, "jobs": [j.key for j in jobs]}, sort_keys=True)


def run_eval(cfg: EvalConfig, *, resume: bool = False, progress: bool = True,
             stream=sys.stderr) -> dict:
    """Run (or resume) the evaluation ``cfg`` describes; returns the summary.

    Raises:
      eval.scheduler.ResumeError: ``resume`` on a folder of another run.
      FileExistsError: the folder holds results and ``resume`` is off.
    """
    from perception.backends import make_backends

    out = Path(cfg.run.out)
    if not resume and (out / "episodes.jsonl").exists():
        raise FileExistsError(f"{out} already holds a run (episodes.jsonl); pass --resume to "
                              "continue it or choose another --out")
    run = cfg.run
    scenes, problems = load_scenes(run.scenes, asset_db=run.asset_db, num_scenes=run.num_scenes,
                                   seed=run.seed, skip_bad=True)
    errors = [error_record(p.name, f"malformed scene ({p.source}): {p.error}") for p in problems]
    jobs, sampling_errors = build_jobs(scenes, cfg)
    errors += sampling_errors
    if not jobs:
        raise ValueError(f"no episode to run from --scenes {run.scenes!r}: "
                         + "; ".join(e["error"] for e in errors))
    files = RunFiles(out, _fingerprint(cfg, jobs))
    geometry, segmentation = make_backends(backend_specs(cfg))
    reasoner = make_reasoner_from_config(cfg)
    settings = settings_from_config(cfg)
    agent = BatchAgent(scenes, stack_scenes(scenes), settings, geometry, segmentation, reasoner,
                       run.batch_size)
    sample = range(min(cfg.agent.trajectory_samples, len(jobs)))
    scheduler = Scheduler(agent, jobs, files, checkpoint_every=run.checkpoint_every,
                          sample=sample)
    kept = scheduler.restore() if resume else []
    have = {(r["scene_id"], r["episode_id"]) for r in kept}
    for e in errors:
        if (e["scene_id"], e["episode_id"]) not in have:
            files.append(e)
    bar = Progress(len(jobs), stream=stream, already_done=int(scheduler.finished.sum()))
    if progress:
        scheduler.on_record = bar.update
    try:
        scheduler.run()
    finally:
        if progress:
            bar.close()
        files.close()
    notes = {"geometry": geometry.description, "segmentation": segmentation.description,
             "reasoning": getattr(reasoner, "description", reasoner.name),
             "map": "each episode's map spans its scene's raster grid (the house's bounding box, "
                    "not its contents)"}
    summary = summarize(files.read_records(), protocol_of(cfg).as_dict(), config_to_dict(cfg),
                        notes)
    write_summary(out, summary)
    write_report(out, summary, _plots(files, summary, scenes, jobs, sample, cfg))
    return summary


def _plots(files: RunFiles, summary: dict, scenes, jobs, sample, cfg: EvalConfig) -> dict:
    """The report's figures from the kept samples."""
    out = files.out
    plots_dir = out / "plots"
    plots_dir.mkdir(exist_ok=True)
    plots = {"SR and SPL per category": plot_per_category(plots_dir / "per_category.png", summary)}
    records = {(r["scene_id"], r["episode_id"]): r for r in files.read_records()}
    panels, layers = [], []
    radius = protocol_of(cfg).view_point_radius
    for k in sample:
        job = jobs[k]
        path = files.sample_path(job.key)
        if not path.exists():
            continue
        data = np.load(path)
        scene = scenes[job.scene_index]
        r = records.get((job.episode.scene_id, job.episode.episode_id), {})
        verdict = "success" if r.get("success") else "failure"
        title = f"{job.episode.object_category}: {verdict}, SPL {r.get('spl', 0):.2f}"
        goals = goal_set(scene, job.episode.object_category, radius).view_points
        panels.append(trajectory_sample(scene, data["trajectory"], goals, title))
        if len(layers) < cfg.agent.value_map_snapshots and "snapshot_total" in data:
            snap = {key[len("snapshot_"):]: data[key] for key in data.files
                    if key.startswith("snapshot_")}
            snap["title"] = str(snap["title"])
            snap["cell_size"] = float(snap["cell_size"])
            layers.append(snap)
    if panels:
        plots["Trajectories"] = plot_trajectories(plots_dir / "trajectories.png", panels)
    for n, snap in enumerate(layers):
        plots[f"Value map ({snap['title']})"] = plot_value_layers(
            plots_dir / f"value_map_{n}.png", snap)
    return {name: str(Path(p).relative_to(out)) for name, p in plots.items()}


def print_results(summary: dict, stream=sys.stdout) -> None:
    """The headline table."""
    print(results_table(summary), file=stream)
