"""``--ray``: runs on a local Ray cluster give a local run's records and folder, a worker killed
mid-run loses nothing, a driver killed mid-run resumes; bad cluster specs and a missing Ray are
clear errors."""
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from eval.run import cli
from eval.run.config import load_config
from eval.run.evaluate import run_eval
from eval.run.ray_executor import RAY_MISSING, RayError, RayPool, RayScheduler, merge_stats

from .conftest import PROCTHOR, QUICK, procthor_available, start_until_first_record

REPO = Path(__file__).resolve().parents[1]
# Ray starts its processes with fork and exec at once, which JAX's warning does not tell apart
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
# four houses, eight episodes on two slots a worker: enough for a worker to die holding work
EIGHT = [q for q in QUICK if not q.startswith(("run.num_scenes", "run.episodes"))] + [
    "run.num_scenes=4", "run.episodes=8", "run.batch_size=2"]


def _records(out: Path, name: str = "episodes.jsonl") -> dict:
    lines = (out / name).read_text().splitlines()
    records = [json.loads(line) for line in lines]
    keyed = {(r.get("point"), r["scene_id"], r["episode_id"]): r for r in records}
    assert len(keyed) == len(records)  # none twice
    return keyed


@pytest.mark.parametrize("flag, value, named", [
    ("--ray", "local:0", "run.ray"), ("--ray", "somewhere", "run.ray"),
    ("--ray-cpus-per-worker", "0", "run.ray_cpus_per_worker")])
def test_a_bad_cluster_is_an_error_naming_the_key(flag, value, named, tmp_path, capsys):
    assert cli.main(["eval", "--out", str(tmp_path / "x"), flag, value]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_without_ray_the_error_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(RayError, match=r"pip install -e '\.\[ray\]'"):
        RayPool("local:1")
    assert cli.main(["eval", "--out", str(tmp_path), "--ray", "local:1", *QUICK]) == 2
    assert RAY_MISSING in capsys.readouterr().err


def test_workers_figures_add_up_and_latencies_are_pooled():
    def worker(loads, shape, latencies, failures):
        return {"houses_loaded": loads, "scene_cache": {"hits": loads, "misses": 1},
                "pool": {"slots": 9, "shapes": [shape]},
                "compilations": {"step per pool shape": {"x".join(map(str, shape)): 1},
                                 "stage solver crop shapes": ["128x128"]},
                "reasoning": {"backend": "chat", "requests": len(latencies), "valid_replies": 1,
                              "cache_hits": 0, "fallbacks": 0, "failures": failures,
                              "latency_s": {"median": 0.0}, "latencies": latencies}}

    merged = merge_stats([worker(2, [320, 320], [1.0, 2.0], {"timeout": 1}),
                          worker(3, [320, 320], [3.0, 4.0, 10.0], {"timeout": 2, "http 500": 1})])
    assert merged["houses_loaded"] == 5 and merged["scene_cache"] == {"hits": 5, "misses": 2}
    assert merged["pool"] == {"slots": 18, "shapes": [[320, 320]]}
    assert merged["compilations"]["step per pool shape"] == {"320x320": 2}
    r = merged["reasoning"]
    assert r["requests"] == 5 and r["failures"] == {"http 500": 1, "timeout": 3}
    assert r["latency_s"]["median"] == 3.0 and r["latency_s"]["max"] == 10.0
    assert "latencies" not in r


@pytest.fixture(scope="module")
def ray_cluster():
    """Runs in this module share one local cluster (``ray_pool`` keeps it); it stops after."""
    pytest.importorskip("ray", reason=RAY_MISSING)
    from eval.run.ray_executor import close_pool

    yield
    close_pool()


@pytest.fixture(scope="module")
def local_eight(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    run_eval(load_config(None, EIGHT + [f"run.out={out}", "run.record_decisions=true"]),
             progress=False)
    return out


def _same_decisions(a: Path, b: Path) -> None:
    import numpy as np

    names = sorted(p.name for p in (a / "decisions").iterdir())
    assert names and names == sorted(p.name for p in (b / "decisions").iterdir())
    for name in names:
        with np.load(a / "decisions" / name) as x, np.load(b / "decisions" / name) as y:
            assert sorted(x.files) == sorted(y.files)
            for k in x.files:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}: {k}")


@pytest.mark.ray
def test_a_worker_killed_mid_run_loses_nothing_and_records_equal_a_local_run(
        ray_cluster, local_eight, tmp_path, monkeypatch):
    import ray

    killed = []
    take = RayScheduler._take

    def take_and_kill(self, out, units):
        if not killed:  # at the first return, kill the other worker, which holds episodes
            for w in self.pool.workers:
                pid = ray.get(w.pid.remote())
                if pid != out["worker"]:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    break
        return take(self, out, units)

    monkeypatch.setattr(RayScheduler, "_take", take_and_kill)
    summary = run_eval(load_config(None, EIGHT + [f"run.out={tmp_path}", "run.ray=local:2",
                                                  "run.record_decisions=true"]), progress=False)
    assert killed
    executor = summary["run"]["executor"]
    assert executor["kind"] == "ray" and executor["workers"] == 2
    assert executor["workers_lost"] == 1 and executor["lost"][0]["jobs_requeued"] >= 1
    assert _records(tmp_path) == _records(local_eight)  # every field, action logs included
    # the folder is a local run's: samples for the report, the checkpoint of every episode
    assert sorted(p.name for p in (tmp_path / "samples").iterdir()) == \
        sorted(p.name for p in (local_eight / "samples").iterdir())
    _same_decisions(tmp_path, local_eight)  # the workers send them with the records
    assert (tmp_path / "report.md").exists()
    local = json.loads((local_eight / "summary.json").read_text())["run"]
    assert local["executor"] == {"kind": "local"}


@pytest.mark.ray
def test_a_sweep_on_ray_gives_the_local_sweeps_records(ray_cluster, tmp_path):
    from eval.run.sweep import RECORDS, run_sweep

    spec = tmp_path / "spec.yaml"
    spec.write_text("grid:\n  planner.sigma_theta_deg: [15, 60]\n")
    tiny = [q for q in EIGHT if not q.startswith("run.episodes")] + ["run.episodes=3"]
    outs = {}
    for name, extra in (("local", []), ("ray", ["run.ray=local:2"])):
        outs[name] = tmp_path / name
        run_sweep(load_config(None, tiny + extra + [f"run.out={outs[name]}"]), spec,
                  progress=False, log=open(os.devnull, "w"))
    assert _records(outs["ray"], RECORDS) == _records(outs["local"], RECORDS)
    sweep = json.loads((outs["ray"] / "sweep.json").read_text())
    assert sweep["run"]["executor"]["kind"] == "ray"


@pytest.mark.ray
def test_a_driver_killed_on_ray_resumes_locally(ray_cluster, local_eight, tmp_path):
    pytest.importorskip("ray", reason=RAY_MISSING)
    out = tmp_path / "run"
    command = [sys.executable, "-m", "eval.run.cli", "eval", "--out", str(out), *EIGHT]
    proc = start_until_first_record(command + ["--ray", "local:1"], out / "episodes.jsonl",
                                    stderr=subprocess.DEVNULL, start_new_session=True)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and the cluster it started
    proc.wait()
    done = (out / "episodes.jsonl").read_text().count("\n")
    assert 1 <= done < 8
    again = subprocess.run(command + ["--resume"], cwd=REPO, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"{done} kept from before" in again.stdout
    assert _records(out) == _records(local_eight)


def test_run_files_pack_and_unpack_once_per_content(tmp_path):
    from eval.run.ray_data import missing_paths, pack, unpack, with_paths

    src = tmp_path / "houses"
    src.mkdir()
    (src / "a.json").write_text('{"id": 1}')
    cfg = load_config(None, [f"run.scenes={src}", f"run.asset_db={tmp_path / 'gone.json'}"])
    assert missing_paths(cfg.run) == [str(tmp_path / "gone.json")]
    assert missing_paths(cfg.run, force=True) == [str(src), str(tmp_path / "gone.json")]
    assert missing_paths(load_config(None, ["run.scenes=procedural:3"]).run) == []
    data = pack(src)
    got = unpack(data, tmp_path / "node")
    assert got.name == "houses" and (got / "a.json").read_text() == '{"id": 1}'
    assert unpack(data, tmp_path / "node") == got  # the node's other workers reuse it
    assert with_paths(cfg, {str(src): got}).run.scenes == str(got)
    with pytest.raises(FileNotFoundError, match="gone.json"):
        pack(tmp_path / "gone.json")


@pytest.mark.ray
@pytest.mark.skipif(not procthor_available(), reason="needs ../shared/scenes/procthor")
def test_houses_shipped_through_the_object_store_give_the_same_records(ray_cluster, tmp_path):
    houses = tmp_path / "houses"
    houses.mkdir()
    for name in ("house_0.json", "house_1.json"):
        shutil.copy(PROCTHOR / "dev" / name, houses / name)
    base = [q for q in EIGHT if not q.startswith(("run.num_scenes", "run.episodes"))] + [
        f"run.scenes={houses}", f"run.asset_db={PROCTHOR / 'asset-database.json'}",
        "run.episodes=2"]
    run_eval(load_config(None, base + [f"run.out={tmp_path / 'local'}"]), progress=False)
    summary = run_eval(load_config(None, base + [f"run.out={tmp_path / 'ray'}", "run.ray=local:2",
                                                 "run.ray_ship_data=true"]), progress=False)
    assert summary["run"]["executor"]["shipped"] == sorted(
        [str(houses), str(PROCTHOR / "asset-database.json")])
    assert _records(tmp_path / "ray") == _records(tmp_path / "local")
