"""The output folder: one writer at a time (an OS lock that dies with its holder), and the disk
failing under a run (full, I/O errors, read-only; a checkpoint that cannot be read)."""
import errno
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval.run import cli
from eval.run.output_folder import LOCK_NAME, FolderInUse, WriteFailed, hold
from eval.run.scheduler import RecordBook, RunFiles

from .conftest import QUICK

REPO = Path(__file__).resolve().parents[1]
HOLDER = ("import sys, time\nfrom eval.run.output_folder import hold\n"
          "with hold(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(600)\n")


@pytest.fixture
def holder(tmp_path):
    """Start a process holding a folder: ``start(folder)`` returns it once it holds it."""
    procs = []

    def start(folder: Path) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], cwd=REPO,
                                stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline() == "held\n"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


# ---------------------------------------------------------------------------------- the lock

def test_a_held_folder_is_refused_naming_the_holder(tmp_path, holder):
    proc = holder(tmp_path / "run")
    with pytest.raises(FolderInUse) as refused:
        with hold(tmp_path / "run"):
            pass
    message = str(refused.value)
    assert str(tmp_path / "run") in message
    assert f"pid {proc.pid} on host {socket.gethostname()}" in message


def test_a_folder_is_free_again_after_the_block(tmp_path, holder):
    with hold(tmp_path / "run"):
        assert json.loads((tmp_path / "run" / LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(FolderInUse):  # one holder, even within a process
            with hold(tmp_path / "run"):
                pass
    holder(tmp_path / "run")  # another process takes it


def test_the_lock_of_a_killed_process_does_not_block(tmp_path, holder):
    proc = holder(tmp_path / "run")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    lock = tmp_path / "run" / LOCK_NAME
    assert json.loads(lock.read_text())["pid"] == proc.pid  # the file stays, naming the dead
    with hold(tmp_path / "run"):
        assert json.loads(lock.read_text())["pid"] == os.getpid()


def test_an_output_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(WriteFailed, match=f"{tmp_path / 'file'} is a file"):
        with hold(tmp_path / "file"):
            pass


@pytest.mark.parametrize("argv", [
    ["eval", "--resume"],
    ["eval"],
    ["sweep", str(REPO / "configs" / "sweeps" / "sigma_theta.yaml"), "--resume"],
    ["ablate", "--only", "full"],
    ["tune", "--no-check"],
], ids=["eval --resume", "eval", "sweep", "ablate", "tune"])
def test_every_command_refuses_a_held_folder_with_status_2(argv, tmp_path, holder, capsys):
    proc = holder(tmp_path / "run")
    assert cli.main([*argv, "--out", str(tmp_path / "run"), *QUICK]) == 2
    err = capsys.readouterr().err
    assert f"mvpnav: error: {tmp_path / 'run'} is in use by another run (pid {proc.pid} on host " \
           f"{socket.gethostname()}" in err


# ---------------------------------------------------------------------------------- the disk

def _fail(code: int):
    def raise_(*args, **kwargs):
        raise OSError(code, os.strerror(code))
    return raise_


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_a_record_that_cannot_be_synced_stops_naming_the_file(code, tmp_path, monkeypatch):
    files = RunFiles(tmp_path, "run")
    files.append({"scene_id": "a", "episode_id": "0"})
    monkeypatch.setattr(os, "fsync", _fail(code))
    with pytest.raises(WriteFailed, match=f"records file {files.records_path}: "
                                          f"{os.strerror(code)}.*--resume"):
        files.append({"scene_id": "a", "episode_id": "1"})
    monkeypatch.undo()
    assert files.read_records()[0] == {"scene_id": "a", "episode_id": "0"}  # synced: kept


def test_a_full_disk_mid_line_leaves_a_torn_line_that_resume_cuts(tmp_path, monkeypatch):
    files = RunFiles(tmp_path, "run")
    files.append({"scene_id": "a", "episode_id": "0"})
    with open(files.records_path, "a") as f:  # what a write cut short by ENOSPC leaves
        f.write('{"scene_id": "a", "epi')
    assert files.read_records() == [{"scene_id": "a", "episode_id": "0"}]
    assert files.records_path.read_text().endswith("}\n")


def test_a_full_device_is_reported_for_the_records_file(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    files = RunFiles(tmp_path, "run")
    files.records_path.symlink_to("/dev/full")  # every write: ENOSPC, from the kernel
    with pytest.raises(WriteFailed, match="No space left on device"):
        files.append({"scene_id": "a", "episode_id": "0"})


def test_a_read_only_folder_is_reported_for_each_file(tmp_path, monkeypatch):
    from eval.run import scheduler

    files = RunFiles(tmp_path, "run")
    # patched, not chmod: the tests may run as root, whom a read-only mode does not stop
    monkeypatch.setattr(scheduler, "open", _fail(errno.EROFS), raising=False)
    with pytest.raises(WriteFailed, match=f"{files.records_path}: Read-only file system"):
        files.append({"scene_id": "a", "episode_id": "0"})
    monkeypatch.setattr(np, "savez_compressed", _fail(errno.EACCES))
    with pytest.raises(WriteFailed, match=f"sample {files.sample_path('a/0')}: Permission"):
        files.save_sample_arrays("a/0", {"trajectory": np.zeros((1, 3))})


def test_a_checkpoint_that_cannot_be_written_stops_naming_it(tmp_path, monkeypatch):
    files = RunFiles(tmp_path, "run")
    files.save_state(np.ones(2, bool), 1)
    manager = files._checkpoints()
    monkeypatch.setattr(manager, "save", _fail(errno.ENOSPC))
    with pytest.raises(WriteFailed, match=f"checkpoint {tmp_path / 'checkpoints' / '2'}: No space"):
        files.save_state(np.ones(2, bool), 2)
    files.close()
    assert RunFiles(tmp_path, "run").load_state()["written"] == 1  # the last good one


def _torn(folder: Path) -> None:
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            path.write_bytes(path.read_bytes()[:3])


def _another_version(folder: Path) -> None:
    """A checkpoint of another layout (no fingerprint), as an older version might leave."""
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as checkpointer:  # its saves are async: wait for them
        for step in folder.iterdir():
            if step.name.isdigit():
                checkpointer.save(step / "default", {"done": np.zeros(3)}, force=True)
                checkpointer.wait_until_finished()


@pytest.mark.parametrize("spoil", [_torn, _another_version], ids=["torn", "another version"])
def test_an_unreadable_checkpoint_is_reported_and_resume_uses_the_records(spoil, tmp_path,
                                                                          capsys):
    files = RunFiles(tmp_path, "run")
    for k in range(2):
        files.append({"scene_id": "a", "episode_id": str(k)})
    files.save_state(np.array([True, True, False]), 2)
    files.close()
    spoil(tmp_path / "checkpoints")
    book = RecordBook(RunFiles(tmp_path, "run"), ["a/0", "a/1", "a/2"], done=set(),
                      recorded=set())
    assert len(book.restore()) == 2 and book.finished.tolist() == [True, True, False]
    err = capsys.readouterr().err
    assert f"mvpnav: warning: cannot read the checkpoint in {tmp_path / 'checkpoints'}" in err
    assert "resuming from" in err and (tmp_path / "checkpoints.unreadable").is_dir()
    book.checkpoint()  # a fresh checkpoint is written beside nothing stale
    assert RunFiles(tmp_path, "run").load_state()["written"] == 2


def test_a_disk_that_fills_mid_run_exits_2_and_resume_loses_nothing(tmp_path, monkeypatch,
                                                                     capsys):
    out = tmp_path / "run"
    argv = ["eval", "--out", str(out), "--batch-size", "1", *QUICK, "protocol.max_steps=15"]
    from eval.run import scheduler

    def fills_after_one(path, mode="r", *args, **kwargs):
        if mode == "a" and Path(path).exists():
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return open(path, mode, *args, **kwargs)

    monkeypatch.setattr(scheduler, "open", fills_after_one, raising=False)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"mvpnav: error: cannot write the records file {out / 'episodes.jsonl'}: No space " \
           "left on device" in err and "Traceback" not in err
    monkeypatch.undo()
    (first,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert cli.main(argv + ["--resume"]) == 0
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert records[0] == first and len({(r["scene_id"], r["episode_id"]) for r in records}) == 3


def test_a_report_that_cannot_be_written_names_it_and_resume_writes_it(tmp_path, monkeypatch,
                                                                      capsys):
    out = tmp_path / "run"
    argv = ["eval", "--out", str(out), "--batch-size", "1", *QUICK, "protocol.max_steps=5"]
    write_text = Path.write_text

    def full_at_the_report(path, *args, **kwargs):
        if path.name == "report.md":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write_text(path, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_at_the_report)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"cannot write the report {out / 'report.md'}: No space left on device" in err
    assert "--resume" in err and "Traceback" not in err
    records = (out / "episodes.jsonl").read_text()
    monkeypatch.undo()
    assert cli.main(argv + ["--resume"]) == 0
    assert (out / "report.md").exists() and (out / "episodes.jsonl").read_text() == records
