"""``mvpnav scenes show | generate | convert``: look at houses and write them as Scenes or GLBs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from eval.world.scene_sources import SCENE_SUFFIX, SceneProblem, load_scenes

__all__ = ["show", "generate", "convert"]


def _report(problems: list[SceneProblem]) -> None:
    for p in problems:
        print(f"skipped {p.name} ({p.source}): {p.error}", file=sys.stderr)


def _pick(scenes, which: str):
    """A scene by name, or by index when ``which`` is an integer."""
    if which.isdigit():
        k = int(which)
        if k >= len(scenes):
            raise ValueError(f"--scene {which}: only {len(scenes)} scenes")
        return scenes[k]
    for s in scenes:
        if s.name == which:
            return s
    raise ValueError(f"--scene {which!r}: no such scene; have {', '.join(s.name for s in scenes[:20])}")


def show(spec: str, asset_db, which: str, num_episodes: int, seed: int, out: Path) -> list[Path]:
    """Draw one house from above with a sample of episodes, and the first episode's first view.

    Writes ``<out>/<scene>_topdown.png`` and ``<out>/<scene>_view.png``; returns their paths.
    """
    import jax.numpy as jnp

    from eval.world.drawing import first_person_image, save_png, topdown_image
    from eval.world.episodes import sample_episodes, view_points
    from eval.world.sim import stack_scenes
    from eval.world.sim.render import CameraConfig, render

    scenes, problems = load_scenes(spec, asset_db=asset_db, num_scenes=max(1, int(which) + 1)
                                   if which.isdigit() else 1, seed=seed, skip_bad=True)
    _report(problems)
    if not scenes:
        raise ValueError(f"--scenes {spec!r}: no house could be read ("
                         + "; ".join(p.error for p in problems[:3]) + ")")
    scene = _pick(scenes, which)
    episodes = sample_episodes(scene, num_episodes, seed)
    starts = [(*e.start_position, e.start_yaw) for e in episodes]
    goals = [view_points(scene, c) for c in sorted({e.object_category for e in episodes})]
    paths = [save_png(out / f"{scene.name}_topdown.png", topdown_image(scene, starts=starts, goals=goals))]
    if episodes:
        camera = CameraConfig()
        obs = render(stack_scenes([scene]), jnp.int32(0), jnp.asarray(starts[0], jnp.float32), camera)
        view = first_person_image(np.asarray(obs.rgb), np.asarray(obs.depth), camera.max_depth)
        paths.append(save_png(out / f"{scene.name}_view.png", view))
    for e in episodes:
        print(f"{e.episode_id}: find {e.object_category} from ({e.start_position[0]:.2f}, "
              f"{e.start_position[1]:.2f}), geodesic {e.geodesic_distance:.2f} m")
    return paths


def _write(scene, out: Path, glb: bool) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [scene.save(out / f"{scene.name}{SCENE_SUFFIX}")]
    if glb:
        from eval.world.scenes.mesh import export_glb

        paths.append(export_glb(scene, out / f"{scene.name}.glb"))
    return paths


def generate(n: int, seed: int, out: Path, glb: bool) -> list[Path]:
    """Write ``n`` procedural houses (seeds ``seed`` ...) as Scene JSON, and GLB if asked."""
    scenes, _ = load_scenes(f"procedural:{n}", seed=seed)
    paths = [p for s in scenes for p in _write(s, out, glb)]
    print(f"wrote {len(scenes)} houses to {out}")
    return paths


def convert(spec: str, asset_db, out: Path, glb: bool) -> list[Path]:
    """Convert houses (ProcTHOR, meshes, Scenes) to Scene JSON, and GLB if asked; bad houses are
    skipped and listed."""
    scenes, problems = load_scenes(spec, asset_db=asset_db, skip_bad=True)
    _report(problems)
    paths = [p for s in scenes for p in _write(s, out, glb)]
    print(f"wrote {len(scenes)} houses to {out}; skipped {len(problems)}")
    return paths
