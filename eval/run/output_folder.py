"""A run's output folder: one writer at a time, and writes that fail with a message naming the
file.

``hold(folder)`` takes an exclusive OS lock (``fcntl.flock``) on ``folder/.lock`` for as long as
a run writes into the folder (``mvpnav eval``, a sweep, an ablation, a tuning): a second run into
it, resumed or not, raises ``FolderInUse`` naming the holder's pid and host, which the lock file
holds. The lock is the kernel's, tied to the holder's open file: it goes with the process however
it dies (SIGKILL included), so a stale ``.lock`` left behind does not block a ``--resume``. The
file is never removed (removing a lock file while another process opens it lets two processes
each lock a different file).

``writing(path)`` turns an ``OSError`` of a write (ENOSPC, EIO, a read-only folder) into a
``WriteFailed`` that names the file and says that what was synced before is kept.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Iterator

__all__ = ["LOCK_NAME", "FolderInUse", "WriteFailed", "hold", "writing"]

LOCK_NAME = ".lock"


class FolderInUse(RuntimeError):
    """Another process holds the output folder."""


class WriteFailed(RuntimeError):
    """A write into the output folder failed (disk full, I/O error, read-only)."""


@contextlib.contextmanager
def writing(path: str | Path, what: str = "",
            errors: tuple[type[Exception], ...] = (OSError,)) -> Iterator[None]:
    """Raise ``WriteFailed`` naming ``path`` (and ``what`` it is, e.g. "the checkpoint") for any
    of ``errors`` the block raises."""
    try:
        yield
    except errors as err:
        why = getattr(err, "strerror", None) or err
        raise WriteFailed(f"cannot write {what + ' ' if what else ''}{path}: {why}; the run "
                          "stopped, and what it had synced is kept: free the disk (or fix the "
                          "folder) and continue with --resume") from err


def _holder(fd: int) -> str:
    """Who holds the lock, from what it wrote into the file (read again briefly: the holder
    writes just after it locks)."""
    for _ in range(10):
        text = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        if text:
            try:
                info = json.loads(text)
                return (f"pid {info['pid']} on host {info['host']}, since "
                        f"{info.get('since', '?')}")
            except (ValueError, KeyError, TypeError):
                return f"a process that wrote {text[:80]!r}"
        time.sleep(0.05)
    return "a process that has not said who it is"


def _open(folder: Path) -> int:
    """Create ``folder`` and open its lock file; a path that is a file or cannot be written
    raises ``WriteFailed``."""
    if folder.exists() and not folder.is_dir():
        raise WriteFailed(f"the output folder {folder} is a file; choose another --out")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise WriteFailed(f"cannot write into the output folder {folder}: "
                          f"{err.strerror or err}") from err


@contextlib.contextmanager
def hold(folder: str | Path) -> Iterator[Path]:
    """Hold ``folder`` (created) for the block: its lock file names this process.

    Raises:
      FolderInUse: another process holds it (named by pid and host).
      WriteFailed: the folder cannot be created or written.
    """
    folder = Path(folder)
    fd = _open(folder)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderInUse(f"{folder} is in use by another run ({_holder(fd)}): wait for it "
                              "to finish, or choose another --out") from None
        except OSError as err:  # a file system without locks (some network mounts)
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                raise
            print(f"mvpnav: warning: cannot lock {folder / LOCK_NAME} ({err.strerror}); nothing "
                  "stops a second run from writing into this folder", file=sys.stderr)
        with writing(folder / LOCK_NAME, "the lock file"):
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                      "since": time.strftime("%Y-%m-%d %H:%M:%S")}).encode(), 0)
        try:
            yield folder
        finally:
            with contextlib.suppress(OSError):  # a failing disk must not hide the run's error
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the file releases the lock
