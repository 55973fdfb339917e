"""Where and when a benchmark ran: the ``"stamp"`` every ``mvpnav bench`` JSON carries.

``stamp()`` is called when a benchmark writes its JSON; ``describe()`` is the one line
``mvpnav bench report`` prints above each table. Importing this module is cheap: JAX is imported
when a stamp is taken, not before.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

__all__ = ["stamp", "git_commit", "describe", "write_result"]

REPO = Path(__file__).resolve().parents[2]


def git_commit(repo: Path = REPO) -> str | None:
    """The short hash of ``repo``'s HEAD, with ``+dirty`` when tracked files have uncommitted
    changes (untracked files do not count, as for ``git describe --dirty``); None outside a git
    checkout, without git, or in a repository with no commit yet."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True,
                                  text=True, timeout=20)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    head = git("rev-parse", "--short", "HEAD")
    if not head:
        return None
    changes = git("status", "--porcelain", "--untracked-files=no")
    return head + ("+dirty" if changes else "")


def stamp(repo: Path = REPO) -> dict:
    """The machine (architecture, processor, cores, JAX backend and device), the UTC date-time,
    the git commit and the versions of python, jax, numpy (and torch, where it is imported)."""
    import jax
    import numpy as np

    devices = jax.devices()
    versions = {"python": platform.python_version(), "jax": jax.__version__,
                "numpy": np.__version__}
    if "torch" in sys.modules:
        versions["torch"] = sys.modules["torch"].__version__
    return {
        "machine": {"arch": platform.machine(), "processor": platform.processor() or None,
                    "cores": os.cpu_count(), "backend": jax.default_backend(),
                    "device": devices[0].device_kind, "devices": len(devices)},
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "commit": git_commit(repo),
        "versions": versions,
    }


def describe(stamp: dict | None) -> str:
    """The stamp as one line: machine; date; commit; versions (``stamp: not recorded`` for a
    JSON written before benchmarks took one)."""
    if stamp is None:
        return "stamp: not recorded"
    if not isinstance(stamp, dict):
        raise ValueError(f"stamp is a {type(stamp).__name__}, not an object")
    m = stamp.get("machine") or {}
    arch, processor = m.get("arch") or "?", m.get("processor")
    machine = arch if not processor or processor == arch else f"{arch} {processor}"
    if m.get("cores") is not None:
        machine += f", {m['cores']} cores"
    backend, device, count = m.get("backend"), m.get("device"), m.get("devices")
    if backend:
        machine += f", jax {backend}"
        if device and device != backend:
            machine += f" ({count} x {device})" if count and count > 1 else f" ({device})"
        elif count and count > 1:
            machine += f" ({count} devices)"
    commit = stamp.get("commit")
    versions = ", ".join(f"{k} {v}" for k, v in (stamp.get("versions") or {}).items())
    parts = [machine, stamp.get("date") or "date not recorded",
             f"commit {commit}" if commit else "no git commit", versions]
    return "stamp: " + "; ".join(p for p in parts if p)


def write_result(path: Path, result: dict) -> Path:
    """``result`` with its ``"stamp"`` added, written as JSON to ``path`` (folders made)."""
    result["stamp"] = stamp()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    return path
