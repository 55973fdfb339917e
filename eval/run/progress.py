"""The progress line of an evaluation run: a tqdm bar of finished episodes, its rate and ETA,
with the running SR and SPL (and the error count, once there is one) as its postfix.

On a terminal tqdm rewrites the line in place at most every ``min_interval`` seconds. Any other
stream (a log file, CI) gets plain lines, one at most every ``10 * min_interval`` seconds and
never a carriage return; ``close`` writes the final state unless the last line showed it.
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

__all__ = ["Progress"]


class Progress(tqdm):
    """A tqdm bar over a run's episodes; ``add`` counts one finished episode.

    Args:
      total: episodes in the run (resumed ones included).
      stream: where the line goes.
      min_interval: seconds between terminal updates (10x that between log lines).
      already_done: episodes finished before this process started (a resumed run): the count
        starts there (tqdm's ``initial``); the rate, ETA, SR and SPL count only this process's.
      disable: write nothing.
    """

    def __init__(self, total: int, stream: TextIO = sys.stderr, min_interval: float = 1.0,
                 already_done: int = 0, disable: bool = False):
        self._tty = bool(getattr(stream, "isatty", lambda: False)())
        self._logged = None  # the count of the last log line
        self.errors, self._scored, self._success, self._spl = 0, 0, 0.0, 0.0
        # smoothing=0: the mean rate since start; leave=False off a terminal: close ends in
        # display(msg="") (see display), with no carriage return or empty line after it
        super().__init__(total=int(total), initial=int(already_done), file=stream,
                         desc="episodes", unit="ep", miniters=1, smoothing=0,
                         mininterval=min_interval if self._tty else 10.0 * min_interval,
                         dynamic_ncols=self._tty, leave=self._tty, disable=disable)

    def add(self, record: dict) -> None:
        """Count one finished episode (a record of ``eval.run.report``; ``error`` set: an error)."""
        if record.get("error") is not None:
            self.errors += 1
        else:
            self._scored += 1
            self._success += float(record["success"])
            self._spl += float(record["spl"])
        postfix = {}
        if self._scored:
            postfix = {"SR": f"{100 * self._success / self._scored:.1f}%",
                       "SPL": f"{100 * self._spl / self._scored:.1f}%"}
        if self.errors:
            postfix["errors"] = self.errors
        self.set_postfix(postfix, refresh=False)
        self.update()

    def display(self, msg=None, pos=None):
        """tqdm's in-place line on a terminal; elsewhere the current state as a line of its own,
        once per count (a refresh and the final clear of ``close`` alike)."""
        if self._tty:
            return super().display(msg, pos)
        if self.n != self._logged:
            self.fp.write(f"{self}\n")
            self.fp.flush()
            self._logged = self.n
        return False
