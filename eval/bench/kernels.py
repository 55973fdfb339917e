"""``mvpnav bench kernels``: the JAX kernels against the libraries a user would call instead.

Single-map kernels run on three kinds of 480x480 map at 5 cm (:func:`kernel_cases`): the agent's
mid-episode maps of real ProcTHOR houses, fully known houses (ProcTHOR and procedural) and an open
room. The planning step runs on the mid-episode maps. Every comparison is measured interleaved in
one run (reference, then JAX, map after map, repeat after repeat) and reported as medians; compile
time is measured apart from the steady state.
"""
from __future__ import annotations

import functools
import platform
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

import mvpnav_jax as mj

from eval.bench import reference_planner as ref
from eval.bench.planner_maps import PlannerMap, planner_map, random_entities
from eval.bench.report import kernels_planning_table, kernels_single_table
from eval.bench.stamp import write_result
from eval.world.scenes.procthor import SceneFormatError, house_to_scene, load_asset_db, load_houses


def load_bench_maps(procthor_dir: Path | None, count: int, shape=(480, 480)) -> tuple[list[PlannerMap], str]:
    """Planner maps from the first ``count`` houses that fit ``shape``; house-like maps if none."""
    if procthor_dir is not None and (procthor_dir / "asset-database.json").exists():
        db = load_asset_db(procthor_dir / "asset-database.json")
        maps = []
        for name, house in load_houses(procthor_dir / "dev"):
            try:
                scene = house_to_scene(house, db, name=name, source=str(procthor_dir / "dev"),
                                       cell_size=0.05, shape=shape)
            except SceneFormatError:
                raise
            except ValueError:
                continue  # a house larger than the grid
            maps.append(planner_map(scene, seen_radius=4.0, seed=len(maps)))
            if len(maps) == count:
                break
        return maps, f"ProcTHOR houses from {procthor_dir / 'dev'}"
    from eval.world.scenes.procedural import generate_house

    maps = [planner_map(generate_house(s, num_rooms=6).centred(shape), seen_radius=5.0, seed=s)
            for s in range(count)]
    return maps, "procedural houses (ProcTHOR houses not found)"


def _block(x):
    return jax.block_until_ready(x)


def _timed(fn, *args) -> float:
    t = time.perf_counter()
    _block(fn(*args))
    return time.perf_counter() - t


def _compiled(jitted, *args):
    """``(executable, seconds)``: ``jitted`` lowered and compiled for ``args``, not run.

    The bench calls the executable itself: calling ``jitted`` again would compile a second time.
    """
    t = time.perf_counter()
    executable = jitted.lower(*args).compile()
    return executable, time.perf_counter() - t


def _goal_sources(m: PlannerMap, rng) -> np.ndarray:
    cells = np.argwhere(m.free & ~m.unknown)
    src = np.zeros(m.grid.shape, bool)
    src[tuple(cells[rng.integers(len(cells))])] = True
    return src


def _episode(m: PlannerMap, rng, capacity=16):
    """Random scored entities on seen free cells, a heading: one planning-step input."""
    n = int(rng.integers(3, 9))
    ents = random_entities(m, rng, n, capacity, explored=rng.random(n) < 0.3)
    return ents, float(m.pose[2] + rng.uniform(-0.5, 0.5))


class KernelCase(NamedTuple):
    """One single-map input: the Eikonal solve's traversable cells and source, the EDT's mask."""

    traversable: np.ndarray  # bool[H, W]
    sources: np.ndarray  # bool[H, W], one cell
    blocked: np.ndarray  # bool[H, W], the cells distance_transform measures from


def _source_in_largest_component(traversable: np.ndarray, rng) -> np.ndarray:
    labels, count = ndimage.label(traversable)
    biggest = 1 + int(np.argmax(np.bincount(labels.ravel())[1:])) if count else 0
    cells = np.argwhere(labels == biggest) if count else np.argwhere(np.ones_like(traversable))
    src = np.zeros(traversable.shape, bool)
    src[tuple(cells[rng.integers(len(cells))])] = True
    return src


def kernel_cases(procthor_dir: Path | None, maps: list[PlannerMap], known_count: int,
                 procedural_count: int, shape=(480, 480)) -> dict[str, list[KernelCase]]:
    """The three kinds of map the kernels meet, by name.

    ``mid_episode``: the agent's maps ``maps`` (seen obstacles block, unknown counts as free).
    ``known_procthor`` / ``known_procedural``: fully known houses, traversable = the navigable map,
    the source in its largest component. ``open_room``: one 480x480 room walled at its border.
    """
    rng = np.random.default_rng(0)
    cases = {"mid_episode": [KernelCase(~m.obstacle, _goal_sources(m, rng), m.obstacle) for m in maps]}
    houses = []
    if procthor_dir is not None and (procthor_dir / "asset-database.json").exists():
        db = load_asset_db(procthor_dir / "asset-database.json")
        for name, house in load_houses(procthor_dir / "dev"):
            if len(houses) == known_count:
                break
            try:
                houses.append(house_to_scene(house, db, name=name, source=str(procthor_dir / "dev"),
                                             cell_size=0.05, shape=shape))
            except ValueError:
                continue  # a house larger than the grid
    cases["known_procthor"] = [
        KernelCase(h.navigable, _source_in_largest_component(h.navigable, rng), ~h.navigable)
        for h in houses]
    from eval.world.scenes.procedural import generate_house

    procedural = [generate_house(seed).centred(shape) for seed in range(procedural_count)]
    cases["known_procedural"] = [
        KernelCase(h.navigable, _source_in_largest_component(h.navigable, rng), ~h.navigable)
        for h in procedural]
    room = np.ones(shape, bool)
    room[[0, -1], :] = room[:, [0, -1]] = False
    cases["open_room"] = [KernelCase(room, _source_in_largest_component(room, rng), ~room)
                          for _ in range(2)]
    return {kind: c for kind, c in cases.items() if c}


def _kind_kernels(cases: list[KernelCase], c: float, eik, edt, repeats: int) -> dict:
    """One map kind: medians, ratios, largest errors and the method the solver picked."""
    max_err = {"eikonal_vs_skfmm1": 0.0, "edt_vs_scipy": 0.0}
    for case in cases:
        got = np.asarray(eik(case.traversable, case.sources))
        want = ref.travel_time(case.traversable, case.sources, c, order=1)
        fin = np.isfinite(want)
        max_err["eikonal_vs_skfmm1"] = max(max_err["eikonal_vs_skfmm1"],
                                           float(np.abs(got[fin] - want[fin]).max()))
        got_edt, want_edt = np.asarray(edt(case.blocked)), ref.edt(case.blocked, c)
        max_err["edt_vs_scipy"] = max(max_err["edt_vs_scipy"], float(np.abs(got_edt - want_edt).max()))
    times = {k: [] for k in ("skfmm_order1", "skfmm_order2", "eikonal_distance", "scipy_edt", "distance_transform")}
    for _ in range(repeats):
        for case in cases:
            for order in (1, 2):
                start = time.perf_counter()
                ref.travel_time(case.traversable, case.sources, c, order=order)
                times[f"skfmm_order{order}"].append(time.perf_counter() - start)
            times["eikonal_distance"].append(_timed(eik, case.traversable, case.sources))
            start = time.perf_counter()
            ndimage.distance_transform_edt(~case.blocked)
            times["scipy_edt"].append(time.perf_counter() - start)
            times["distance_transform"].append(_timed(edt, case.blocked))
    med = {k: float(np.median(v)) for k, v in times.items()}
    shares = [float(np.mean(case.traversable & ~case.sources)) for case in cases]
    return {
        "maps": len(cases),
        "traversable_share": [min(shares), max(shares)],
        "median_ms": {k: v * 1e3 for k, v in med.items()},
        "speedup": {
            "eikonal_vs_skfmm_order1": med["skfmm_order1"] / med["eikonal_distance"],
            "eikonal_vs_skfmm_order2": med["skfmm_order2"] / med["eikonal_distance"],
            "edt_vs_scipy": med["scipy_edt"] / med["distance_transform"],
        },
        "max_abs_error_m": max_err,
        "samples": len(times["scipy_edt"]),
    }


def bench_single_kernels(cases: dict[str, list[KernelCase]], c: float, repeats: int) -> dict:
    """eikonal_distance vs scikit-fmm and distance_transform vs scipy, one map at a time, per kind."""
    first = next(iter(cases.values()))[0]
    eik, eik_s = _compiled(jax.jit(functools.partial(mj.eikonal_distance, cell_size=c)),
                           first.traversable, first.sources)
    edt, edt_s = _compiled(jax.jit(functools.partial(mj.distance_transform, cell_size=c)), first.blocked)
    return {"compile_s": {"eikonal_distance": eik_s, "distance_transform": edt_s},
            "by_kind": {kind: _kind_kernels(c_list, c, eik, edt, repeats)
                        for kind, c_list in cases.items()}}


def bench_planning_step(maps, batch_sizes, repeats: int, replan_interval: int, reference_samples: int) -> dict:
    """The batched planning step per episode against the reference loop (full recompute per step)."""
    params = mj.PlannerParams()
    grid = maps[0].grid
    rng = np.random.default_rng(1)

    def stage_fn(obs, unk, ents, pose, heading):
        return mj.plan_stage(obs, unk, ents, pose, heading, params, grid)

    def step_fn(obs, field, goal, pose):
        return mj.plan_step(obs, field, goal, pose, params, grid)

    out = {"strategy": mj.resolve_strategy("auto"), "replan_interval": replan_interval, "by_batch": {}}
    for B in batch_sizes:
        eps = [(maps[b % len(maps)], *_episode(maps[b % len(maps)], rng)) for b in range(B)]
        obs = jnp.asarray(np.stack([m.obstacle for m, _, _ in eps]))
        unk = jnp.asarray(np.stack([m.unknown for m, _, _ in eps]))
        ents = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[e for _, e, _ in eps])
        poses = jnp.asarray(np.stack([m.pose for m, _, _ in eps]))
        heads = jnp.asarray([h for _, _, h in eps], jnp.float32)
        stage, c_stage = _compiled(jax.jit(mj.batched(stage_fn)), obs, unk, ents, poses, heads)
        plans = _block(stage(obs, unk, ents, poses, heads))
        step, c_step = _compiled(jax.jit(mj.batched(step_fn)), obs, plans.field, plans.goal, poses)
        _block(step(obs, plans.field, plans.goal, poses))
        t_ref, t_stage, t_step = [], [], []
        picks = list(range(min(B, reference_samples)))
        for _ in range(repeats):
            start = time.perf_counter()
            for b in picks:
                m, e, h = eps[b]
                ref.planning_step(m.obstacle, m.unknown, e, m.pose, h, params, grid)
            t_ref.append((time.perf_counter() - start) / len(picks))
            t_stage.append(_timed(stage, obs, unk, ents, poses, heads) / B)
            t_step.append(_timed(step, obs, plans.field, plans.goal, poses) / B)
        r, s, k = (float(np.median(v)) for v in (t_ref, t_stage, t_step))
        amortised = k + s / replan_interval
        out["by_batch"][str(B)] = {
            "compile_s": {"plan_stage": c_stage, "plan_step": c_step},
            "per_episode_ms": {
                "reference_full_recompute": r * 1e3,
                "plan_stage": s * 1e3,
                "plan_step": k * 1e3,
                "amortised_step": amortised * 1e3,
            },
            "speedup_vs_reference": {
                "amortised_step": r / amortised,
                "stage_and_step_every_step": r / (s + k),
                "step_only": r / k,
            },
            "reference_episodes_timed": len(picks),
        }
    return out


def run(procthor_dir: Path | None, out_path: Path, maps_count=4, repeats=5, batch_sizes=(1, 16, 64),
        replan_interval=10, reference_samples=8, known_count=30, procedural_count=8, log=print) -> dict:
    maps, source = load_bench_maps(procthor_dir, maps_count)
    cases = kernel_cases(procthor_dir, maps, known_count, procedural_count)
    log(f"maps: {len(maps)} x {maps[0].grid.shape} at {maps[0].grid.cell_size} m, {source}")
    log(f"machine: {platform.machine()} {platform.processor() or ''}, jax {jax.__version__} "
        f"backend {jax.default_backend()} with {jax.local_device_count()} device(s)")
    result = {
        "maps": [m.name for m in maps],
        "map_source": source,
        "backend": jax.default_backend(),
        "devices": jax.local_device_count(),
        "kernels": bench_single_kernels(cases, maps[0].grid.cell_size, repeats),
    }
    log("\n" + kernels_single_table(result["kernels"]))
    result["planning_step"] = bench_planning_step(maps, batch_sizes, repeats, replan_interval, reference_samples)
    log("\n" + kernels_planning_table(result["planning_step"]))
    write_result(out_path, result)
    log(f"\nwrote {out_path}")
    return result
