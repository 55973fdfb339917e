"""Bad inputs through the command line: each exits with status 2 and a message naming the file,
key or value, or, found inside a run, becomes an error record while the run goes on.

``CASES`` is the table of docs/evaluation.md's "Bad inputs" section (the test checks that both
list the same inputs): a name, the files to lay out in a temporary folder, the ``mvpnav``
arguments, and what the user sees. ``{tmp}``, ``{db}`` and ``{good}`` in files and arguments
stand for the temporary folder, the ProcTHOR asset database and a good ProcTHOR house. The
command line runs in this process (``eval.run.cli.main``), not as subprocesses: each of those
would pay the imports again.
"""
import copy
import dataclasses
import errno
import gzip
import json
import os
import re
from pathlib import Path
from typing import Callable

import pytest

from eval.run import cli
from eval.world.habitat_io import goals_key

from .conftest import PROCTHOR, procthor_available

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "evaluation.md"
DB = PROCTHOR / "asset-database.json"
GOOD = PROCTHOR / "dev" / "house_0.json"
TINY = ["--scenes", "procedural:1", "--episodes", "1", "protocol.max_steps=5",
        "agent.trajectory_samples=0"]


def _house(change: Callable[[dict], None]) -> Callable[[], str]:
    """A good ProcTHOR house with one ``change``, as JSON (NaN written as JSON's NaN)."""
    def build() -> str:
        house = copy.deepcopy(json.loads(GOOD.read_text()))
        change(house)
        return json.dumps(house)
    return build


def _set(path: str, value) -> Callable[[dict], None]:
    """Set ``rooms.0.floorPolygon.1.x``-style ``path`` of a house to ``value``."""
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]

    def change(house: dict) -> None:
        node = house
        for p in parents:
            node = node[p]
        node[last] = value
    return change


def _episodes(change: Callable[[dict], None] | None = None) -> Callable[[], bytes]:
    """A Habitat ObjectNav episode file of one episode in ``procedural_0``, with ``change``."""
    def build() -> bytes:
        data = {"episodes": [{
            "episode_id": "0", "scene_id": "procedural_0", "object_category": "bed",
            "start_position": [1.0, 0.0, -1.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "info": {"geodesic_distance": 3.0}}]}
        if change is not None:
            change(data)
        ep = data["episodes"][0]
        data["goals_by_category"] = {goals_key(ep["scene_id"], "bed"): [{
            "object_id": 1, "position": [2.0, 0.0, -2.0],
            "view_points": [{"agent_state": {"position": [2.0, 0.0, -1.0]}}]}]}
        return gzip.compress(json.dumps(data).encode())
    return build


def _no_write(tmp: Path, monkeypatch) -> None:
    """The output folder refuses writes: a chmod for a normal user; for root, whom modes do
    not stop, ``os.open`` refusing in the lock's module."""
    folder = tmp / "ro"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return
    from eval.run import output_folder

    def refuse(path, *args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    monkeypatch.setattr(output_folder.os, "open", refuse)


@dataclasses.dataclass(frozen=True)
class Case:
    """One bad input: ``files`` (name: text, bytes or a function giving either) laid out in the
    temporary folder, then ``mvpnav argv``; it exits with ``code`` and ``message`` (a regular
    expression, formatted with the folders) in stderr. ``record`` instead: the house ``files``
    holds joins a run of good houses, and its error record holds ``message``."""

    name: str
    files: dict
    argv: tuple = ()
    message: str = ""
    code: int = 2
    record: bool = False
    setup: Callable | None = None
    procthor: bool = False


YAML_ERR = "YAML syntax error in config file"
CASES = [
    # ---- configs
    Case("a config file that does not exist", {}, ("eval", "--config", "{tmp}/nope.yaml"),
         r"config file '{tmp}/nope.yaml' not found"),
    Case("a config file with broken YAML", {"c.yaml": "planner: [1,\n"},
         ("eval", "--config", "{tmp}/c.yaml"), YAML_ERR + r" {tmp}/c.yaml"),
    Case("a config file that is not a mapping", {"c.yaml": "- 1\n- 2\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"{tmp}/c.yaml: a config file must be a mapping"),
    Case("an unknown key in a config file", {"c.yaml": "planner:\n  no_such_key: 1\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"planner.no_such_key.*{tmp}/c.yaml"),
    Case("an unknown section in a config file", {"c.yaml": "plannr:\n  x: 1\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"plannr"),
    Case("a value of the wrong type in a config file", {"c.yaml": "run:\n  batch_size: two\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"run.batch_size: expected int .*got 'two'"),
    Case("a defaults file that does not exist", {"c.yaml": "defaults: [nope.yaml]\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"defaults file 'nope.yaml' of {tmp}/c.yaml"),
    Case("an API key in a config file", {"c.yaml": "reasoning:\n  chat:\n    api_key: sk-1\n"},
         ("eval", "--config", "{tmp}/c.yaml"), r"reasoning.chat.api_key"),
    # ---- key=value overrides
    Case("an override of an unknown key", {}, ("eval", "agent.no_such_key=1"),
         r"agent.no_such_key"),
    Case("an override of the wrong type", {}, ("eval", "run.batch_size=two"),
         r"run.batch_size: expected int .*got 'two' .*in override"),
    Case("an override out of range", {}, ("eval", "agent.judge_radius=-1"),
         r"agent.judge_radius = -1.0: must be"),
    Case("an override whose value is not YAML", {}, ("eval", "planner.replan_radius=[1"),
         r"planner.replan_radius.*'\[1' is not valid YAML \(expected ',' or '\]'"),
    Case("an override of a whole section", {}, ("eval", "planner=1"),
         r"'planner' is a section"),
    Case("an override without a section", {}, ("eval", "seed=1"),
         r"unknown config key 'seed' \(in override 'seed=1'\)"),
    Case("an argument that is not key=value", {}, ("eval", "planner"),
         r"malformed override 'planner': expected section.key=value"),
    Case("an option that does not exist", {}, ("eval", "--no-such-option"),
         r"unrecognized arguments: --no-such-option"),
    Case("a Ray cluster that is not one", {}, ("eval", "--ray", "local:0"), r"run.ray.*local:0"),
    # ---- scene sources
    Case("--scenes that does not exist", {}, ("eval", "--scenes", "{tmp}/none"),
         r"--scenes '{tmp}/none': no such file or folder"),
    Case("--scenes procedural:N with a bad N", {}, ("eval", "--scenes", "procedural:x"),
         r"procedural:x"),
    Case("a folder with no houses", {"houses/readme.txt": "x"},
         ("eval", "--scenes", "{tmp}/houses", "--asset-db", "{db}"),
         r"--scenes '{tmp}/houses': no houses found", procthor=True),
    Case("a house file that is neither a house nor a list", {"houses/number.json": "7"},
         ("eval", "--scenes", "{tmp}/houses", "--asset-db", "{db}"),
         r"{tmp}/houses/number.json: expected a house or a list of houses, got int",
         procthor=True),
    Case("--asset-db that does not exist", {"houses/h.json": "{}"},
         ("eval", "--scenes", "{tmp}/houses", "--asset-db", "{tmp}/no-db.json"),
         r"--asset-db '{tmp}/no-db.json': no such file"),
    Case("an asset database with broken JSON", {"houses/h.json": "{}", "db.json": "{"},
         ("eval", "--scenes", "{tmp}/houses", "--asset-db", "{tmp}/db.json"), r"{tmp}/db.json"),
    Case("a broken Scene file", {"s/a.scene.json": "{"}, ("scenes", "show", "--scenes",
                                                            "{tmp}/s/a.scene.json", "--out",
                                                            "{tmp}/views"),
         r"--scenes '{tmp}/s/a.scene.json': no house could be read \({tmp}/s/a.scene.json: not a "
         "JSON scene"),
    # ---- houses found malformed inside a run: an error record, the run goes on
    Case("a house with broken JSON", {"broken.json": '{"rooms": ['},
         message=r"broken.json: house 'broken': line 1: malformed JSON", record=True),
    Case("a house without rooms (a missing field)",
         {"no_rooms.json": _house(lambda h: h.pop("rooms"))},
         message=r"house 'no_rooms': the house has no 'rooms'", record=True),
    Case("a house with a NaN coordinate",
         {"nan.json": _house(_set("rooms.0.floorPolygon.1.x", float("nan")))},
         message=r"house 'nan': rooms\[0\].floorPolygon\[1\].x is not a finite number: nan",
         record=True),
    Case("an object with a NaN position",
         {"nan_object.json": _house(_set("objects.0.position.x", float("nan")))},
         message=r"objects\[0\].position.x is not a finite number", record=True),
    Case("a house with a huge coordinate",
         {"huge.json": _house(_set("rooms.0.floorPolygon.2.z", 1e9))},
         message=r"house 'huge': the floor spans .* 1e\+09 m, over 8192 cells", record=True),
    Case("an empty house", {"empty.json": json.dumps({"rooms": [], "walls": [], "doors": [],
                                                      "objects": [], "windows": []})},
         message=r"house 'empty': has no rooms", record=True),
    Case("an object whose asset is not in the database",
         {"missing_asset.json": _house(_set("objects.0.assetId", "NoSuchAsset_9"))},
         message=r"objects\[0\] has unknown assetId 'NoSuchAsset_9'", record=True),
    Case("a house in a list that is not a JSON object", {"listed.json": "[7]"},
         message=r"house 'listed\[0\]': is not a JSON object but int", record=True),
    # ---- episode files
    Case("--episodes-file that does not exist", {},
         ("eval", "--scenes", "procedural:1", "--episodes-file", "{tmp}/none.json.gz"),
         r"--episodes-file '{tmp}/none.json.gz': no such file or folder"),
    Case("an episode file that is not gzipped JSON", {"e.json.gz": "not json"},
         ("eval", "--scenes", "procedural:1", "--episodes-file", "{tmp}/e.json.gz"),
         r"{tmp}/e.json.gz: not a \(gzipped\) JSON episode file"),
    Case("an episode without a start position",
         {"e.json.gz": _episodes(lambda d: d["episodes"][0].pop("start_position"))},
         ("eval", "--scenes", "procedural:1", "--episodes-file", "{tmp}/e.json.gz"),
         r"{tmp}/e.json.gz: episodes\[0\]: missing key 'start_position'"),
    Case("an episode with a NaN start position",
         {"e.json.gz": _episodes(lambda d: d["episodes"][0].update(
             start_position=[float("nan"), 0.0, 0.0]))},
         ("eval", "--scenes", "procedural:1", "--episodes-file", "{tmp}/e.json.gz"),
         r"{tmp}/e.json.gz: episodes\[0\]: start_position must be 3 finite numbers"),
    Case("an episode file whose every house is missing",
         {"e.json.gz": _episodes(lambda d: d["episodes"][0].update(scene_id="elsewhere"))},
         ("eval", "--scenes", "procedural:1", "--episodes-file", "{tmp}/e.json.gz"),
         r"no episode to run .*elsewhere"),
    Case("--episodes and --episodes-file together", {"e.json.gz": _episodes()},
         ("eval", "--episodes", "2", "--episodes-file", "{tmp}/e.json.gz"),
         r"give --episodes or --episodes-file, not both"),
    # ---- sweep specs and ablations
    Case("a sweep spec that does not exist", {}, ("sweep", "{tmp}/none.yaml"),
         r"{tmp}/none.yaml.* not found"),
    Case("a sweep spec with broken YAML", {"s.yaml": "grid: [\n"}, ("sweep", "{tmp}/s.yaml"),
         r"{tmp}/s.yaml"),
    Case("a sweep spec with neither grid nor points", {"s.yaml": "x: 1\n"},
         ("sweep", "{tmp}/s.yaml"), r"sweep spec {tmp}/s.yaml: unknown key 'x'"),
    Case("a sweep grid over an unknown key", {"s.yaml": "grid:\n  planner.nope: [1, 2]\n"},
         ("sweep", "{tmp}/s.yaml"), r"sweep spec {tmp}/s.yaml: .*planner.nope"),
    Case("a sweep grid with an empty list", {"s.yaml": "grid:\n  planner.sigma_theta_deg: []\n"},
         ("sweep", "{tmp}/s.yaml"), r"grid key 'planner.sigma_theta_deg': the list of values is "
                                    "empty"),
    Case("a sweep grid over a run.* key",
         {"s.yaml": "grid:\n  run.batch_size: [1, 2]\n"}, ("sweep", "{tmp}/s.yaml"),
         r"grid key 'run.batch_size': run.\* keys"),
    Case("a sweep grid value of the wrong type",
         {"s.yaml": "grid:\n  planner.sigma_theta_deg: [15, wide]\n"}, ("sweep", "{tmp}/s.yaml"),
         r"sweep spec {tmp}/s.yaml: .*planner.sigma_theta_deg: expected float.*'wide'"),
    Case("an ablation name that does not exist", {}, ("ablate", "--only", "nope"),
         r"unknown ablation 'nope'"),
    # ---- the output folder
    Case("--out that is a file", {"file": "x"}, ("eval", "--out", "{tmp}/file"),
         r"the output folder {tmp}/file is a file"),
    Case("--out that cannot be written", {}, ("eval", "--out", "{tmp}/ro/run"),
         r"cannot write into the output folder {tmp}/ro/run.*Permission denied",
         setup=_no_write),
    Case("--out that holds a run, without --resume", {"run/episodes.jsonl": ""},
         ("eval", "--out", "{tmp}/run"), r"{tmp}/run already holds a run.*--resume"),
    Case("--resume of a folder with a record that is not JSON", {"run/episodes.jsonl": "{x\n"},
         ("eval", "--out", "{tmp}/run", "--resume", *TINY), r"{tmp}/run/episodes.jsonl:1: not a "
                                                           "JSON record"),
]
EXITS = [c for c in CASES if not c.record]
RECORDS = [c for c in CASES if c.record]


def _lay_out(case: Case, tmp: Path) -> None:
    for name, content in case.files.items():
        content = content() if callable(content) else content
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def _main(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as exit_:  # argparse's errors
        return exit_.code


def _needs_procthor(case: Case):
    if (case.procthor or case.record) and not procthor_available():
        pytest.skip(f"ProcTHOR houses not found under {PROCTHOR}")


@pytest.mark.parametrize("case", EXITS, ids=[c.name for c in EXITS])
def test_a_bad_input_exits_2_naming_it(case, tmp_path, monkeypatch, capsys):
    _needs_procthor(case)
    _lay_out(case, tmp_path)
    if case.setup is not None:
        case.setup(tmp_path, monkeypatch)
    fill = {"tmp": str(tmp_path), "db": str(DB), "good": str(GOOD)}
    argv = [a.format(**fill) for a in case.argv]
    if "--out" not in argv and argv[0] != "scenes":
        argv += ["--out", str(tmp_path / "out")]
    assert _main(argv) == case.code
    err = capsys.readouterr().err
    assert re.search(case.message.format(**{k: re.escape(v) for k, v in fill.items()}), err), err
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def run_with_bad_houses(tmp_path_factory):
    """One run over a good ProcTHOR house and every malformed house of ``RECORDS``: its
    records by house, its exit status and its stderr."""
    if not procthor_available():
        pytest.skip(f"ProcTHOR houses not found under {PROCTHOR}")
    tmp = tmp_path_factory.mktemp("bad-houses")
    houses = tmp / "houses"
    houses.mkdir()
    (houses / "house_0.json").write_text(GOOD.read_text())
    for case in RECORDS:
        _lay_out(case, houses)
    out = tmp / "out"
    code = cli.main(["eval", "--scenes", str(houses), "--asset-db", str(DB), "--episodes",
                     str(len(RECORDS) + 1), "--out", str(out), "--batch-size", "1",
                     "protocol.max_steps=5", "agent.trajectory_samples=0",
                     "run.checkpoint_every=100"])
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return code, {r["scene_id"]: r for r in records}


@pytest.mark.parametrize("case", RECORDS, ids=[c.name for c in RECORDS])
def test_a_malformed_house_is_an_error_record_and_the_run_goes_on(case, run_with_bad_houses):
    code, by_house = run_with_bad_houses
    assert code == 0
    assert by_house["house_0"]["error"] is None  # the good house ran
    (stem,) = [Path(f).stem for f in case.files]
    (record,) = [r for name, r in by_house.items() if name == stem or name.startswith(stem + "[")]
    assert record["stop_reason"] == "error" and re.search(case.message, record["error"]), record["error"]


def test_the_docs_table_lists_these_inputs():
    text = DOCS.read_text()
    section = text[text.index("## Bad inputs"):]
    section = section[:section.find("\n## ", 1)] if "\n## " in section[1:] else section
    rows = [line.split("|")[1].strip() for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| input") and "---" not in line]
    assert rows == [c.name for c in CASES]
    assert len(CASES) >= 30
