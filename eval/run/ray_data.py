"""The run's files for Ray workers whose node does not see them: packed by the driver, sent
through Ray's object store, unpacked once per node.

A run reads two paths: ``run.scenes`` (a house file or folder; ``procedural`` reads none) and
``run.asset_db``. Episode files are read by the driver alone (the episodes travel with the
units). A worker whose node lacks one of the paths (or every worker, with
``run.ray_ship_data``) asks for it at set-up; the driver packs it as a tar archive, puts it in
the object store once, and the worker unpacks it under ``shipped_root()`` in a folder named by
its content hash, which the node's other workers then reuse.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

__all__ = ["run_paths", "missing_paths", "pack", "unpack", "shipped_root", "with_paths"]


def run_paths(run) -> list[str]:
    """The paths a ``RunConfig`` reads on the workers."""
    scenes = run.scenes
    paths = [] if scenes == "procedural" or scenes.startswith("procedural:") else [scenes]
    return paths + ([str(run.asset_db)] if run.asset_db else [])


def missing_paths(run, force: bool = False) -> list[str]:
    """The run's paths this node lacks (all of them with ``force``)."""
    return [p for p in run_paths(run) if force or not Path(p).exists()]


def pack(path: str | Path) -> bytes:
    """``path`` (a file or a folder) as an uncompressed tar archive holding it by its name.

    Raises:
      FileNotFoundError: the driver lacks it too.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: not on the driver either, so no Ray worker can read it")
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        tar.add(path, arcname=path.name)
    return buffer.getvalue()


def shipped_root() -> Path:
    """Where a node keeps what was shipped to it: ``$MVPNAV_SHIPPED`` or the temp folder's
    ``mvpnav-shipped``."""
    return Path(os.environ.get("MVPNAV_SHIPPED") or Path(tempfile.gettempdir()) / "mvpnav-shipped")


def unpack(data: bytes, root: Path | None = None) -> Path:
    """The path ``pack`` packed, unpacked under ``root`` (default ``shipped_root()``) once per
    content; concurrent workers on one node unpack into their own folder and the first to
    finish keeps its copy."""
    root = Path(root or shipped_root())
    folder = root / hashlib.sha256(data).hexdigest()[:16]
    if not folder.exists():
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=root, prefix=".unpacking-"))
        with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
            tar.extractall(staging, filter="data")
        try:
            staging.rename(folder)
        except OSError:  # another worker got there first
            shutil.rmtree(staging, ignore_errors=True)
    (entry,) = list(folder.iterdir())
    return entry


def with_paths(cfg, mapping: dict[str, Path]):
    """``cfg`` reading ``mapping[path]`` for each of its run paths that ``mapping`` holds."""
    run = cfg.run
    scenes = str(mapping.get(run.scenes, run.scenes))
    asset_db = run.asset_db if run.asset_db is None else str(mapping.get(str(run.asset_db),
                                                                          run.asset_db))
    return dataclasses.replace(cfg, run=dataclasses.replace(run, scenes=scenes,
                                                            asset_db=asset_db))
