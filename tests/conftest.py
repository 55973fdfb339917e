"""Shared fixtures: planner maps from real ProcTHOR houses and from the house-like generator."""
import atexit
import os
import shutil
import tempfile

# Two host devices, so the sharded batching strategy is exercised; must precede importing jax.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
# The agent's commands keep compiled kernels on disk (eval.run.cli.compilation_cache_dir): the suite's
# go to one temporary folder, shared with its subprocesses, not to the user's cache.
if "MVPNAV_JAX_CACHE" not in os.environ:
    os.environ["MVPNAV_JAX_CACHE"] = tempfile.mkdtemp(prefix="mvpnav-xla-")
    atexit.register(shutil.rmtree, os.environ["MVPNAV_JAX_CACHE"], ignore_errors=True)
# and the converted houses (eval.world.scene_catalog) to another
if "MVPNAV_SCENE_CACHE" not in os.environ:
    os.environ["MVPNAV_SCENE_CACHE"] = tempfile.mkdtemp(prefix="mvpnav-scenes-")
    atexit.register(shutil.rmtree, os.environ["MVPNAV_SCENE_CACHE"], ignore_errors=True)

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from eval.bench.planner_maps import PlannerMap, planner_map  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared"
PROCTHOR = SHARED / "scenes" / "procthor"


# a short run: two houses, episodes cut at 40 steps
QUICK = ["run.num_scenes=2", "run.episodes=3", "protocol.max_steps=40", "agent.trajectory_samples=1",
         "run.checkpoint_every=1"]
# two houses, an episode each, 40 steps (the sweeps' base config)
TINY = [q for q in QUICK if not q.startswith("run.episodes")] + ["run.episodes=2"]


@pytest.fixture(scope="session")
def sequential(tmp_path_factory):
    """The quick run one episode at a time (its folder, samples included)."""
    from eval.run.config import load_config
    from eval.run.evaluate import run_eval

    out = tmp_path_factory.mktemp("b1")
    run_eval(load_config(None, QUICK + ["run.batch_size=1", f"run.out={out}"]), progress=False)
    return out


@pytest.fixture(scope="session")
def plain_eval(tmp_path_factory):
    """``mvpnav eval`` of the sweeps' base config (``TINY``)."""
    from eval.run.config import load_config
    from eval.run.evaluate import run_eval

    out = tmp_path_factory.mktemp("eval")
    run_eval(load_config(None, TINY + [f"run.out={out}"]), progress=False)
    return out


def procthor_available() -> bool:
    return (PROCTHOR / "asset-database.json").exists()


@pytest.fixture(scope="session")
def procthor_scenes():
    """ProcTHOR dev houses as Scenes, 480x480 at 5 cm (a few, to keep the suite quick)."""
    if not procthor_available():
        pytest.skip(f"ProcTHOR houses not found under {PROCTHOR}")
    from eval.world.scenes.procthor import load_asset_db, load_procthor

    db = load_asset_db(PROCTHOR / "asset-database.json")
    return [load_procthor(PROCTHOR / "dev" / f"{name}.json", db, shape=(480, 480))[0][0]
            for name in ("house_0", "house_7", "house_13")]


@pytest.fixture(scope="session")
def house_maps(procthor_scenes) -> list[PlannerMap]:
    """Mid-episode planner maps on real houses: seen within 4 m of the agent, the rest unknown."""
    return [planner_map(scene, seen_radius=4.0, seed=i) for i, scene in enumerate(procthor_scenes)]


@pytest.fixture(scope="session")
def synthetic_maps() -> list[PlannerMap]:
    """Procedural houses, 480x480 at 5 cm."""
    from eval.world.scenes.procedural import generate_house

    return [planner_map(generate_house(seed, num_rooms=6).centred((480, 480)), seen_radius=5.0,
                        seed=seed) for seed in (1, 2)]


def start_until_first_record(command: list[str], records: Path, **popen):
    """Start ``command`` (a run writing ``records``, a jsonl file) in a subprocess from the
    repository root; return the process once its first record is written (asserting it is
    still running, so a signal sent now lands mid-run)."""
    import subprocess
    import time

    proc = subprocess.Popen(command, cwd=Path(__file__).resolve().parents[1],
                            stdout=subprocess.DEVNULL, **popen)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if records.exists() and records.read_text().count("\n") >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, f"{' '.join(command[2:4])} ended before its first record"
    return proc


def killed_and_resumed(command: list[str], records: Path, jobs: int):
    """Run ``command`` (a sweep of ``jobs`` episodes writing ``records``), SIGKILL its process
    group after its first record, then run it again with ``--resume``: returns the records the
    killed run had written and the finished resume (``subprocess.CompletedProcess``)."""
    import os
    import signal
    import subprocess

    proc = start_until_first_record(command, records, stderr=subprocess.DEVNULL,
                                    start_new_session=True)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = records.read_text().count("\n")
    assert 1 <= done < jobs
    again = subprocess.run(command + ["--resume"], cwd=Path(__file__).resolve().parents[1],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    return done, again
