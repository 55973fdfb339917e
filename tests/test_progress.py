"""The progress line of ``mvpnav eval``: its numbers, a resumed run's count, terminal and log
output."""

import io

import pytest
import tqdm.std

from eval.run.progress import Progress

GOOD = [dict(success=1.0, spl=0.5, error=None), dict(success=0.0, spl=0.0, error=None),
        dict(success=1.0, spl=0.8, error=None), dict(success=0.0, spl=0.0, error=None)]
ERROR = dict(success=None, spl=None, error="scene b: wall outside grid")


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class _TTY(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture
def clock(monkeypatch):
    """tqdm's clock (it reads ``tqdm.std.time`` when a bar starts), stopped at 100 s."""
    clock = _Clock()
    monkeypatch.setattr(tqdm.std, "time", clock)
    return clock


def test_a_log_gets_plain_lines_at_most_every_ten_intervals(clock, tmp_path):
    with open(tmp_path / "run.log", "w") as log:
        progress = Progress(10, stream=log, min_interval=1.0)
        for t, record in zip((101.0, 105.0, 112.0), GOOD):
            clock.t = t
            progress.add(record)  # 1 s and 5 s after the first line: not written; 12 s: written
        clock.t = 115.0
        progress.add(ERROR)  # 3 s after the last line: not written until close
        log.flush()
        assert len((tmp_path / "run.log").read_text().splitlines()) == 2
        progress.close()
    text = (tmp_path / "run.log").read_text()
    assert "\r" not in text and text.endswith("]\n")
    start, third, last = text.splitlines()
    assert " 0/10 [00:00<?" in start
    # 3 episodes in 12 s: 4 s each, 7 left: 28 s; SR 2/3, SPL (0.5 + 0.8) / 3
    assert third.endswith(" 3/10 [00:12<00:28,  4.00s/ep, SR=66.7%, SPL=43.3%]")
    # the error counts toward done and the rate but not toward SR and SPL
    assert last.endswith(" 4/10 [00:15<00:22,  3.75s/ep, SR=66.7%, SPL=43.3%, errors=1]")


def test_close_does_not_repeat_a_log_line_that_showed_the_final_state(clock):
    out = io.StringIO()
    progress = Progress(2, stream=out, min_interval=1.0)
    clock.t = 101.0
    progress.add(GOOD[0])
    clock.t = 130.0
    progress.add(GOOD[1])  # written: the final state
    clock.t = 140.0
    progress.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert lines[-1].endswith(" 2/2 [00:30<00:00, 15.00s/ep, SR=50.0%, SPL=25.0%]")


def test_a_terminal_line_is_rewritten_in_place_and_a_resumed_run_counts_from_its_start(clock):
    out = _TTY()
    progress = Progress(10, stream=out, min_interval=1.0, already_done=4)
    assert out.getvalue().startswith("\r") and " 4/10 [00:00<?, ?ep/s]" in out.getvalue()
    clock.t = 136.0
    progress.add(GOOD[0])
    clock.t = 136.5
    progress.add(GOOD[1])  # within min_interval: not written
    # 5/10: the resumed 4 count toward done, not toward the rate (1 in 36 s) or SR and SPL
    shown = out.getvalue().split("\r")
    assert len(shown) == 3
    assert shown[-1].rstrip().endswith(" 5/10 [00:36<03:00, 36.00s/ep, SR=100.0%, SPL=50.0%]")
    clock.t = 172.0
    for record in (GOOD[2], GOOD[3], GOOD[0], GOOD[1]):
        progress.add(record)
    progress.close()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")  # one line, ended by close
    final = text.split("\r")[-1].rstrip()
    assert final.endswith(" 10/10 [01:12<00:00, 12.00s/ep, SR=50.0%, SPL=30.0%]")  # 6 in 72 s


def test_disabled_writes_nothing(clock):
    out = _TTY()
    progress = Progress(3, stream=out, disable=True)
    for record in (GOOD[0], ERROR, GOOD[1]):
        progress.add(record)
    progress.close()
    assert out.getvalue() == ""
