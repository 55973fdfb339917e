"""Scene sources (``--scenes SPEC``), the protocol presets, drawings and ``mvpnav scenes ...``."""

import json
import shutil

import cv2
import numpy as np
import pytest

from eval.run.cli import main
from eval.world.drawing import first_person_image, topdown_image
from eval.world.protocol import PRESETS, protocol
from eval.world.scene_sources import load_scenes
from eval.world.scenes import Scene
from eval.world.scenes.vocabulary import HM3D_GOALS, palette

from .conftest import PROCTHOR, procthor_available

ASSET_DB = PROCTHOR / "asset-database.json"
needs_procthor = pytest.mark.skipif(not procthor_available(), reason="../shared/scenes/procthor missing")


def test_procedural_spec_is_seeded():
    a, problems = load_scenes("procedural:2", seed=3)
    b, _ = load_scenes("procedural", num_scenes=2, seed=3)
    assert problems == [] and len(a) == 2
    assert [s.to_dict() for s in a] == [s.to_dict() for s in b]
    c, _ = load_scenes("procedural:2", seed=4)
    assert [s.name for s in c] != [s.name for s in a]


@pytest.mark.parametrize("spec, match", [("procedural:x", "procedural:N"), ("procedural:0", "at least 1")])
def test_bad_procedural_spec(spec, match):
    with pytest.raises(ValueError, match=match):
        load_scenes(spec)


@needs_procthor
def test_procthor_spec_needs_the_asset_db():
    with pytest.raises(ValueError, match="--asset-db"):
        load_scenes(str(PROCTHOR / "dev" / "house_0.json"))
    scenes, problems = load_scenes(str(PROCTHOR / "dev" / "house_0.json"), asset_db=ASSET_DB)
    assert [s.name for s in scenes] == ["house_0"] and problems == []


@needs_procthor
def test_bad_houses_are_skipped_and_reported(tmp_path):
    shutil.copy(PROCTHOR / "dev" / "house_1.json", tmp_path / "house_1.json")
    house = json.loads((PROCTHOR / "dev" / "house_2.json").read_text())
    del house["rooms"]
    (tmp_path / "house_2.json").write_text(json.dumps(house))
    with pytest.raises(ValueError, match="house_2"):
        load_scenes(str(tmp_path), asset_db=ASSET_DB)
    scenes, problems = load_scenes(str(tmp_path), asset_db=ASSET_DB, skip_bad=True)
    assert [s.name for s in scenes] == ["house_1"]
    assert len(problems) == 1 and problems[0].name == "house_2" and "rooms" in problems[0].error
    assert "house_2.json" in problems[0].source


def test_saved_scenes_round_trip_through_the_spec(tmp_path):
    assert main(["scenes", "generate", "--n", "2", "--seed", "5", "--out", str(tmp_path)]) == 0
    files = sorted(tmp_path.glob("*.scene.json"))
    assert len(files) == 2
    scenes, _ = load_scenes(str(tmp_path))
    generated, _ = load_scenes("procedural:2", seed=5)
    assert [s.to_dict() for s in scenes] == [s.to_dict() for s in generated]
    one, _ = load_scenes(str(files[0]))
    np.testing.assert_array_equal(one[0].navigable, scenes[0].navigable)


def test_a_broken_scene_file_is_named(tmp_path):
    bad = tmp_path / "broken.scene.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="broken.scene.json"):
        Scene.load(bad)
    data = load_scenes("procedural:1")[0][0].to_dict()
    del data["grid"]["cell_size"]
    bad.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="cell_size"):
        Scene.load(bad)


def test_cli_reports_bad_input_without_a_traceback(tmp_path, capsys):
    assert main(["scenes", "convert", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


@needs_procthor
def test_convert_writes_scenes_and_glbs(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(PROCTHOR / "dev" / "house_3.json", src / "house_3.json")
    (src / "house_4.json").write_text("[1, 2")
    out = tmp_path / "out"
    assert main(["scenes", "convert", str(src), "--asset-db", str(ASSET_DB), "--out", str(out),
                 "--glb"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["house_3.glb", "house_3.scene.json"]
    err = capsys.readouterr().err
    assert "house_4" in err
    back, _ = load_scenes(str(out / "house_3.glb"))
    direct, _ = load_scenes(str(src / "house_3.json"), asset_db=ASSET_DB)
    assert back[0].categories_present() == direct[0].categories_present()
    assert abs(int(back[0].navigable.sum()) - int(direct[0].navigable.sum())) <= 0.01 * direct[0].navigable.sum()


def test_show_draws_the_house_and_a_view(tmp_path, capsys):
    assert main(["scenes", "show", "--scenes", "procedural:1", "--episodes", "4",
                 "--out", str(tmp_path)]) == 0
    top = cv2.imread(str(next(tmp_path.glob("*_topdown.png"))))
    view = cv2.imread(str(next(tmp_path.glob("*_view.png"))))
    assert top.shape[1] >= 600 and len(np.unique(top.reshape(-1, 3), axis=0)) > 8
    assert view.shape == (3 * 120, 3 * 2 * 160, 3)
    printed = capsys.readouterr().out
    assert printed.count("geodesic") == 4 and any(c in printed for c in HM3D_GOALS)


def test_topdown_marks_starts_goals_and_categories():
    scene = load_scenes("procedural:1")[0][0]
    plain = topdown_image(scene, legend=False)
    start = (*np.asarray(scene.grid.cell_to_world(np.argwhere(scene.navigable)[0])), 0.0)
    marked = topdown_image(scene, starts=[start], goals=[np.array([start[:2]])], legend=False)
    assert plain.shape == marked.shape and (plain != marked).any(axis=-1).sum() > 20
    colours = palette()
    top = scene.top_category()
    # every category on the map is drawn in its palette colour somewhere
    flat = plain.reshape(-1, 3)
    for cat in set(np.unique(top)) - {0, 1}:
        assert (flat == colours[cat]).all(-1).any(), cat
    # +y is up: the map's last grid row is the image's first
    scale = plain.shape[1] // scene.grid.shape[1]
    assert (plain[0, ::scale] == colours[top[-1]]).all()


def test_first_person_image_layout():
    rgb = np.zeros((12, 16, 3), np.uint8)
    depth = np.linspace(0, 10, 12 * 16, dtype=np.float32).reshape(12, 16)
    img = first_person_image(rgb, depth, scale=2)
    assert img.shape == (24, 64, 3)
    assert (img[0, 32] == 0).all()  # depth 0 (no hit) is black
    assert img[:, 32:].max() > 0


def test_protocol_presets():
    habitat = protocol()
    assert (habitat.success_distance, habitat.turn_angle_deg, habitat.max_steps) == (0.1, 30.0, 500)
    release = protocol("mvpnav_release")
    assert (release.success_distance, release.turn_angle_deg) == (1.0, 10.0)
    assert release.sim_config().turn_angle_deg == 10.0
    assert protocol(max_steps=300).sim_config().max_steps == 300
    assert protocol(camera_height=1.2).camera().camera_height == 1.2
    assert set(PRESETS) == {"habitat", "mvpnav_release"}
    with pytest.raises(KeyError, match="presets"):
        protocol("objectnav")
    with pytest.raises(TypeError, match="succes_distance"):
        protocol(succes_distance=1.0)
