"""Where scenes come from: one ``--scenes SPEC`` for every command.

SPEC is one of
- ``procedural`` (the built-in default) or ``procedural:N``: N generated houses (``--num-scenes``
  otherwise), seeded from ``seed``;
- a saved Scene (``*.scene.json``, written by ``mvpnav scenes generate`` / ``convert``) or a folder
  of them;
- a labelled mesh (``.glb``, ``.gltf``) or a folder of them (see ``eval.world.scenes.mesh``);
- a ProcTHOR house file (``.json`` house or list, ``.jsonl``, ``.jsonl.gz``) or a folder of them, with
  the asset database (``asset_db``).

Bad houses are skipped and reported (``SceneProblem``) when ``skip_bad`` is set, so a long run is
not lost to one malformed house; otherwise the first one raises.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from eval.world.scenes import Scene

__all__ = ["SceneProblem", "load_scenes", "procedural_count", "MESH_SUFFIXES", "SCENE_SUFFIX"]

SCENE_SUFFIX = ".scene.json"
MESH_SUFFIXES = (".glb", ".gltf")


@dataclasses.dataclass(frozen=True)
class SceneProblem:
    """A house that could not be loaded: where it came from and why."""

    source: str
    name: str
    error: str


def _files(folder: Path, suffixes) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name.endswith(suffixes))


def _load_each(paths, load, skip_bad) -> tuple[list[Scene], list[SceneProblem]]:
    scenes, problems = [], []
    for p in paths:
        try:
            scenes.append(load(p))
        except (ValueError, KeyError, OSError) as err:
            if not skip_bad:
                raise
            problems.append(SceneProblem(str(p), p.name, str(err)))
    return scenes, problems


def procedural_count(spec: str, num_scenes: int) -> int:
    """The number of houses of ``procedural`` (``num_scenes``) or ``procedural:N``.

    Raises:
      ValueError: N is not an integer of at least 1; the message names the SPEC.
    """
    n = num_scenes
    if spec.startswith("procedural:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"--scenes {spec!r}: expected procedural:N with N an integer") from None
    if n < 1:
        raise ValueError(f"--scenes {spec!r}: the number of houses must be at least 1")
    return n


def load_scenes(spec: str = "procedural", *, asset_db: str | Path | None = None,
                num_scenes: int = 10, seed: int = 0, skip_bad: bool = False,
                cell_size: float = 0.05) -> tuple[list[Scene], list[SceneProblem]]:
    """Load the scenes a SPEC names (see the module docstring).

    Returns:
      (scenes, problems): the scenes in a stable order, and the houses skipped as malformed.

    Raises:
      FileNotFoundError: the path does not exist.
      ValueError: a ProcTHOR source without an asset database, an empty folder, a bad ``N``, or a
        malformed house when ``skip_bad`` is off; the message names the file and the house.
    """
    if spec == "procedural" or spec.startswith("procedural:"):
        from eval.world.scenes.procedural import generate_houses

        return generate_houses(procedural_count(spec, num_scenes), seed=seed,
                               cell_size=cell_size), []

    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--scenes {spec!r}: no such file or folder")
    if path.name.endswith(SCENE_SUFFIX) or (path.is_dir() and _files(path, (SCENE_SUFFIX,))):
        paths = [path] if path.is_file() else _files(path, (SCENE_SUFFIX,))
        return _load_each(paths, Scene.load, skip_bad)
    if path.name.endswith(MESH_SUFFIXES) or (path.is_dir() and _files(path, MESH_SUFFIXES)):
        from eval.world.scenes.mesh import scene_from_mesh

        paths = [path] if path.is_file() else _files(path, MESH_SUFFIXES)
        load = lambda p: scene_from_mesh(p, name=p.name.split(".")[0], cell_size=cell_size)  # noqa: E731
        return _load_each(paths, load, skip_bad)

    from eval.world.scenes.procthor import load_asset_db, load_procthor

    if asset_db is None:
        raise ValueError(f"--scenes {spec!r} is read as ProcTHOR houses, which need --asset-db "
                         "(the asset-database.json that gives each assetId its type and size)")
    scenes, bad = load_procthor(path, load_asset_db(asset_db), skip_bad=skip_bad,
                                cell_size=cell_size)
    problems = [SceneProblem(str(b.source), b.house, b.error) for b in bad]
    if not scenes and not problems:
        raise ValueError(f"--scenes {spec!r}: no houses found")
    return scenes, problems
