"""A progress line for long evaluation runs: episodes done, rate, running SR and SPL, ETA.

On a terminal the line is rewritten in place (``\\r``) at most every ``min_interval`` seconds; in a
log file (any stream that is not a TTY) a plain line is written at most every ``10 *
min_interval`` seconds, so logs stay short. ``close`` always writes the final state.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

__all__ = ["Progress"]


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """Counts finished episodes and reports them on ``stream``.

    Args:
      total: episodes in the run (resumed ones included).
      stream: where the line goes.
      min_interval: seconds between terminal updates (10x that between log lines).
      clock: seconds, monotonic (injectable for tests).
      already_done: episodes finished before this process started (a resumed run): they count
        toward done/total but not toward the rate, SR or SPL.
    """

    def __init__(self, total: int, stream: TextIO = sys.stderr, min_interval: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, already_done: int = 0):
        self.total = int(total)
        self.stream = stream
        self.min_interval = float(min_interval)
        self.clock = clock
        self.already_done = int(already_done)
        self.done = self.already_done
        self.errors = 0
        self._success = 0.0
        self._spl = 0.0
        self._scored = 0
        self._start = clock()
        self._last_write = self._start
        self._tty = bool(getattr(stream, "isatty", lambda: False)())
        self._width = 0
        self._dirty = False

    @property
    def rate(self) -> float | None:
        """Episodes per hour since start (this process's episodes only); None before any."""
        elapsed = self.clock() - self._start
        new = self.done - self.already_done
        return 3600.0 * new / elapsed if new > 0 and elapsed > 0 else None

    def line(self) -> str:
        """The current state as one line of text."""
        rate = self.rate
        parts = [f"episodes {self.done}/{self.total}",
                 "- ep/h" if rate is None else f"{rate:.1f} ep/h"]
        if self._scored:
            parts.append(f"SR {100 * self._success / self._scored:.1f}% "
                         f"SPL {100 * self._spl / self._scored:.1f}%")
        if self.errors:
            parts.append(f"errors {self.errors}")
        left = max(self.total - self.done, 0)
        parts.append("ETA -" if rate is None else f"ETA {_duration(3600.0 * left / rate)}")
        return " | ".join(parts)

    def update(self, record: dict) -> None:
        """Count one finished episode (a record of ``eval.run.report``; ``error`` set: an error)."""
        self.done += 1
        if record.get("error") is not None:
            self.errors += 1
        else:
            self._success += float(record["success"])
            self._spl += float(record["spl"])
            self._scored += 1
        self._dirty = True
        now = self.clock()
        interval = self.min_interval if self._tty else 10.0 * self.min_interval
        if now - self._last_write >= interval or self.done >= self.total:
            self._write(now)

    def close(self) -> None:
        """Write the final state (if not written yet) and end the terminal line."""
        if self._dirty:
            self._write(self.clock())
        if self._tty and self._width:
            self.stream.write("\n")
            self._width = 0
        self.stream.flush()

    def _write(self, now: float) -> None:
        text = self.line()
        if self._tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = max(self._width, len(text))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._last_write = now
        self._dirty = False

