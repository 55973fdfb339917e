"""``mvpnav eval`` end to end: continuous batching, batch-size independence, resume after a kill,
config errors, and a malformed scene among good ones."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eval.run import cli
from eval.agent import BatchAgent
from eval.run.config import load_config
from eval.run.evaluate import run_eval

from .conftest import PROCTHOR, QUICK, procthor_available, start_until_first_record

REPO = Path(__file__).resolve().parents[1]
METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "path_length",
           "collisions", "stop_reason", "stages")


def _by_key(records):
    return {(r["scene_id"], r["episode_id"]): {k: r[k] for k in METRICS} for r in records}


def _records(out: Path):
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_slots_refill_and_results_do_not_depend_on_batch_size(sequential, tmp_path, monkeypatch):
    """Also a relative ``--out``, as the README's commands give it: the report's links hold."""
    starts = []
    original = BatchAgent.start

    def start(self, slot, job, snapshot=False, decisions=False):
        starts.append((slot, job.key))
        return original(self, slot, job, snapshot, decisions)

    monkeypatch.setattr(BatchAgent, "start", start)
    monkeypatch.chdir(tmp_path.parent)
    summary = run_eval(load_config(None, QUICK + ["run.batch_size=2", f"run.out={tmp_path.name}"]),
                       progress=False)
    # three episodes on two slots: a freed slot took the third
    assert len(starts) == 3 and len({slot for slot, _ in starts}) == 2
    assert _by_key(_records(tmp_path)) == _by_key(_records(sequential))
    # the longest episodes (by geodesic distance) first: the run's tail holds short ones
    geodesic = {f"{r['scene_id']}/{r['episode_id']}": r["geodesic_distance"]
                for r in _records(tmp_path)}
    # house by house (each loads once), each house's longest episodes first: the house's tail,
    # where its slot may take the next house's episode, holds short ones
    houses = [key.split("/")[0] for _, key in starts]
    runs = [h for k, h in enumerate(houses) if k == 0 or houses[k - 1] != h]
    assert runs == list(dict.fromkeys(houses)) and len(runs) == 2
    for house in set(houses):
        order = [geodesic[key] for _, key in starts if key.startswith(house + "/")]
        assert order == sorted(order, reverse=True)
    assert summary["num_episodes"] == 3
    for name in ("summary.json", "report.md", "plots/per_category.png", "plots/trajectories.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    report = (tmp_path / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(links) >= 3 and "not written" not in report  # bars, trajectories, a value map
    assert all((tmp_path / link).stat().st_size > 0 for link in links)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["protocol"]["max_steps"] == 40 and written["config"]["run"]["batch_size"] == 2


def _run_until_first_record(out: Path, **popen):
    """``mvpnav eval`` of four episodes on one slot in a subprocess, returned (command, process)
    once its first record is written: the episodes finish seconds apart, so a signal sent now
    lands between two of them."""
    command = [sys.executable, "-m", "eval.run.cli", "eval", "--out", str(out), "--batch-size", "1",
               *QUICK, "run.episodes=4"]
    return command, start_until_first_record(command, out / "episodes.jsonl", **popen)


def test_resume_after_sigkill_equals_a_clean_run(sequential, tmp_path, capsys):
    out = tmp_path / "run"
    command, proc = _run_until_first_record(out, stderr=subprocess.DEVNULL, start_new_session=True)
    records = out / "episodes.jsonl"
    # a second run into the folder while the first writes it is refused, naming the first
    assert cli.main(command[3:] + ["--resume"]) == 2
    assert f"{out} is in use by another run (pid {proc.pid} on host" in capsys.readouterr().err
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    # its lock file stays behind, naming the dead process; the resume below is not blocked
    assert json.loads((out / ".lock").read_text())["pid"] == proc.pid
    done = records.read_text().count("\n")
    assert 1 <= done < 4
    again = subprocess.run(command + ["--resume"], cwd=REPO, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    # the run ends with its time, its rate and where its report is
    footer = (rf"\n{4 - done} episodes in (\d+ min )?\d+ s \(\d+ episodes per hour\), "
              rf"{done} kept from before; report: {re.escape(str(out / 'report.md'))}\n")
    assert re.search(footer, again.stdout), again.stdout[-500:]
    resumed = _records(out)
    keys = [(r["scene_id"], r["episode_id"]) for r in resumed]
    assert len(keys) == len(set(keys)) == 4  # nothing lost, nothing run twice
    clean = _by_key(_records(sequential))  # the first three episodes of the same list
    assert {k: v for k, v in _by_key(resumed).items() if k in clean} == clean
    assert any(Path(os.environ[cli.CACHE_ENV]).iterdir())  # compiled kernels kept for the next run
    # resuming a finished folder of another config is refused
    other = subprocess.run(command + ["--resume", "protocol.max_steps=41"], cwd=REPO,
                           capture_output=True, text=True, timeout=600)
    assert other.returncode == 2 and "another run" in other.stderr


def test_compilation_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(cli.CACHE_ENV, str(tmp_path / "x"))
    assert cli.compilation_cache_dir() == tmp_path / "x"
    monkeypatch.setenv(cli.CACHE_ENV, "")
    assert cli.compilation_cache_dir() is None
    monkeypatch.delenv(cli.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.compilation_cache_dir() == tmp_path / "mvpnav-jax" / "xla"


@pytest.mark.parametrize("override, named", [
    ("agent.no_such_key=1", "agent.no_such_key"),
    ("agent.judge_radius=-1", "agent.judge_radius"),
    ("run.batch_size=two", "run.batch_size"),
])
def test_config_errors_name_the_key(override, named, tmp_path, capsys):
    assert cli.main(["eval", "--out", str(tmp_path), override]) == 2
    err = capsys.readouterr().err
    assert named in err and "error" in err
    assert not (tmp_path / "episodes.jsonl").exists()


def test_an_existing_run_is_not_overwritten(sequential, capsys):
    assert cli.main(["eval", "--out", str(sequential), *QUICK]) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.skipif(not procthor_available(), reason="ProcTHOR houses not found")
def test_a_malformed_scene_is_recorded_and_the_run_goes_on(tmp_path):
    houses = tmp_path / "houses"
    houses.mkdir()
    shutil.copy(PROCTHOR / "dev" / "house_0.json", houses / "house_0.json")
    (houses / "broken.json").write_text('{"rooms": [')
    out = tmp_path / "out"
    cfg = load_config(None, [f"run.scenes={houses}", f"run.asset_db={PROCTHOR / 'asset-database.json'}",
                             "run.episodes=4", "protocol.max_steps=15", "run.batch_size=2",
                             "agent.trajectory_samples=0", f"run.out={out}"])
    summary = run_eval(cfg, progress=False)
    # houses load when their episodes are due: the broken one's share is its error record
    assert summary["num_episodes"] == 2 and summary["num_errors"] == 1
    (error,) = [r for r in _records(out) if r["error"]]
    assert "broken.json" in error["error"] and error["stop_reason"] == "error"
    assert error["scene_id"] == "broken" and error["episode_id"] == "-"
    # a resume knows the house is broken and records it once
    run_eval(cfg, resume=True, progress=False)
    assert len([r for r in _records(out) if r["error"]]) == 1


@pytest.mark.parametrize("part, method", [("start", "_start"), ("perception", "_perceive_one"),
                                          ("action", "_action")])
def test_an_error_in_one_episode_is_recorded_and_the_others_run_on(part, method, sequential,
                                                                    tmp_path, monkeypatch):
    victim = sorted(_by_key(_records(sequential)))[1]
    original = getattr(BatchAgent, method)

    def failing(self, slot, *args):
        job = self.slots[slot].job if self.slots[slot] is not None else args[0]
        if (job.episode.scene_id, job.episode.episode_id) == victim:
            raise RuntimeError("injected")
        return original(self, slot, *args)

    monkeypatch.setattr(BatchAgent, method, failing)
    summary = run_eval(load_config(None, QUICK + ["run.batch_size=2", f"run.out={tmp_path}"]),
                       progress=False)
    records = _records(tmp_path)
    (error,) = [r for r in records if r["error"]]
    assert (error["scene_id"], error["episode_id"]) == victim
    assert error["error"].startswith(f"{part}: RuntimeError: injected (test_eval_run.py:")
    assert error["stop_reason"] == "error" and error["success"] is None
    # the other episodes give what they give in a clean run, one at a time
    others = _by_key(r for r in records if not r["error"])
    clean = _by_key(_records(sequential))
    assert others == {k: v for k, v in clean.items() if k != victim}
    assert summary["num_episodes"] == 2 and summary["num_errors"] == 1


def test_a_reasoning_error_ends_only_its_episode(sequential, tmp_path, monkeypatch):
    from perception.reasoning.prior import PriorReasoner

    victim = sorted(_by_key(_records(sequential)))[1]
    original = PriorReasoner.decide
    calls = []

    def failing(self, queries):
        calls.append(len(queries))
        if any(q.episode_key == "/".join(victim) for q in queries):
            raise RuntimeError("injected")
        return original(self, queries)

    monkeypatch.setattr(PriorReasoner, "decide", failing)
    summary = run_eval(load_config(None, QUICK + ["run.batch_size=3", f"run.out={tmp_path}"]),
                       progress=False)
    records = _records(tmp_path)
    (error,) = [r for r in records if r["error"]]
    assert (error["scene_id"], error["episode_id"]) == victim
    assert error["error"].startswith("reasoning: RuntimeError: injected (test_eval_run.py:")
    assert 3 in calls  # a batched call raised, and was retried one episode at a time
    others = _by_key(r for r in records if not r["error"])
    clean = _by_key(_records(sequential))
    assert others == {k: v for k, v in clean.items() if k != victim}
    assert summary["num_episodes"] == 2 and summary["num_errors"] == 1


def test_bench_eval_reports_both_loops_and_their_ratio(tmp_path, capsys):
    from eval.bench.eval import run

    cfg = load_config(None, ["run.num_scenes=1", "run.episodes=2", "protocol.max_steps=20",
                             "run.batch_size=2"])
    row = run(cfg, reference_episodes=1, out=tmp_path / "eval.json", repeats=3)
    rates = row["episodes_per_hour"]
    assert row["episodes"] == 2 and all(v > 0 for v in rates.values())
    # three alternating passes of each loop, and their medians
    assert [len(v) for v in row["runs"].values()] == [3, 3]
    assert rates["batched_warm"] == sorted(row["runs"]["batched_warm"])[1]
    assert rates["reference"] == sorted(row["runs"]["reference"])[1]
    assert row["speedup_warm_vs_reference"] == pytest.approx(rates["batched_warm"] / rates["reference"])
    assert json.loads((tmp_path / "eval.json").read_text())["batch_size"] == 2
    printed = capsys.readouterr().out
    assert "warm batched / reference" in printed and "action logs: " in printed
    log = row["action_log"]
    assert log["steps"] == pytest.approx(row["mean_steps"]["batched"] * row["episodes"])
    assert 0 < log["share_of_warm_pass"] < 0.02  # the bound, with room to spare


def test_bench_eval_refuses_a_pass_whose_records_differ_from_the_first():
    from eval.bench.eval import _same_records

    first = [{"scene_id": "a", "episode_id": "0", "spl": 0.5},
             {"scene_id": "a", "episode_id": "1", "spl": 0.25}]
    _same_records("batched", first, first[::-1])  # the order episodes finish in may differ
    changed = [first[0], {**first[1], "spl": 0.3}]
    with pytest.raises(RuntimeError, match="batched pass on the same agent gave other records"):
        _same_records("batched", first, changed)


def test_a_failing_chat_server_falls_back_to_the_prior_and_the_record_says_so(tmp_path):
    import http.server
    import threading

    class Failing(http.server.BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802
            self.send_response(500)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Failing)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/v1"
        cfg = load_config(None, ["run.num_scenes=1", "run.episodes=1", "protocol.max_steps=15",
                                 "agent.trajectory_samples=0", "reasoning.backend=chat",
                                 f"reasoning.chat.base_url={url}", "reasoning.chat.retries=1",
                                 f"run.out={tmp_path}"])
        summary = run_eval(cfg, progress=False)
    finally:
        server.shutdown()
    (record,) = _records(tmp_path)
    assert record["fallbacks"] and all(f.startswith("chat") for f in record["fallbacks"])
    assert summary["num_fallbacks"] >= 1


def test_ablate_runs_each_switch_on_the_same_episodes_and_writes_the_table(tmp_path):
    from eval.run.ablate import run_ablations

    cfg = load_config(None, ["run.num_scenes=1", "run.episodes=1", "protocol.max_steps=15",
                             "agent.trajectory_samples=0", f"run.out={tmp_path}"])
    table = run_ablations(cfg, only=["no_llm_rating", "full"])
    assert "w/o LLM rating" in table and "full MVP-Nav" in table
    assert (tmp_path / "ablation.md").read_text().strip() == table.strip()
    keys = [[(r["scene_id"], r["episode_id"]) for r in _records(tmp_path / name)]
            for name in ("no_llm_rating", "full")]
    assert keys[0] == keys[1] and len(keys[0]) == 1
    summary = json.loads((tmp_path / "no_llm_rating" / "summary.json").read_text())
    assert summary["config"]["agent"]["llm_rating"] is False
    with pytest.raises(ValueError, match="unknown ablation"):
        run_ablations(cfg, only=["no_such_thing"])


def test_ctrl_c_checkpoints_and_leaves_a_resumable_folder(tmp_path):
    out = tmp_path / "run"
    # SIGINT handled as in a terminal, even where the test runs in a background job (which
    # ignores it, and a child would inherit that)
    _, proc = _run_until_first_record(
        out, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "--resume" in err
    steps = [int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps and 1 <= max(steps) <= len(_records(out))  # checkpointed what was written


def test_ctrl_c_is_a_flag_the_run_checks_between_steps():
    # a KeyboardInterrupt raised inside a garbage-collection callback is dropped; the run's
    # handler only sets a flag, which the scheduler checks between steps
    from eval.run.scheduler import CtrlC

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("SIGINT is not Python's default here")
    ctrl_c = CtrlC()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert ctrl_c.pressed
        with pytest.raises(KeyboardInterrupt):
            ctrl_c.check()
    finally:
        ctrl_c.restore()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
