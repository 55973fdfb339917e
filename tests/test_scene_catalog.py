"""Tests for eval.world.scene_catalog: the lazy, cached view of a ``--scenes SPEC``."""

import gzip
import json
import pickle
from functools import lru_cache

import numpy as np
import pytest

import eval.world.scene_catalog as catalog_mod
from eval.world.scene_catalog import RASTERS, SceneLoadError, default_cache_dir, open_catalog
from eval.world.scene_sources import load_scenes
from eval.world.scenes import Room, Scene, Wall
from eval.world.scenes import procthor
from eval.world.scenes.procthor import house_to_scene, load_asset_db, load_houses

from .conftest import PROCTHOR

DEV = PROCTHOR / "dev"
ASSET_DB = PROCTHOR / "asset-database.json"
needs_procthor = pytest.mark.skipif(not ASSET_DB.is_file() or not DEV.is_dir(),
                                    reason=f"ProcTHOR data not found under {PROCTHOR}")


@lru_cache(maxsize=None)
def _db():
    return load_asset_db(ASSET_DB)


def _house(name: str) -> dict:
    return json.loads((DEV / f"{name}.json").read_text())


def _write_jsonl_gz(path, lines):
    with gzip.open(path, "wt") as f:
        f.write("".join(line + "\n" for line in lines))
    return path


def _good_lines():
    """Three dev houses, with blank lines that do not count as houses."""
    return [json.dumps(_house("house_0")), "", json.dumps(_house("house_7")), "   ",
            json.dumps(_house("house_13"))]


def _bad_lines():
    """house_0, a malformed line (file line 2), a blank line, house_7."""
    return [json.dumps(_house("house_0")), '{"rooms": [', "", json.dumps(_house("house_7"))]


def _assert_same(a: Scene, b: Scene):
    assert a.name == b.name and a.grid == b.grid and a.dropped_bands == b.dropped_bands
    for f in RASTERS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and np.array_equal(x, y), f
    assert a.to_dict() == b.to_dict()


def _tiny(name: str, size: float = 2.0) -> Scene:
    square = np.array([[0, 0], [size, 0], [size, size], [0, size]], float)
    return Scene.build(name, [Room(0, "bedroom", square)], [Wall((0.0, 0.0), (size, 0.0))], [], [])


def _boom(*args, **kwargs):
    raise AssertionError("converted a house")


def _cache_files(folder):
    return sorted(p for p in folder.rglob("*") if p.is_file())


# ------------------------------------------------------------------------------ enumeration


def test_procedural_names_and_load_match_the_eager_loader():
    cat = open_catalog("procedural:3", seed=3, cache_dir=None)
    eager, _ = load_scenes("procedural:3", seed=3)
    assert cat.names() == [s.name for s in eager] and len(cat) == 3
    assert [e.source for e in cat.entries] == ["procedural"] * 3
    _assert_same(cat.load(1), eager[1])
    assert cat.cache_misses == 1 and cat.cache_hits == 0
    assert open_catalog("procedural", num_scenes=2, seed=7, cache_dir=None).names() == \
        ["procedural_7", "procedural_8"]


@pytest.mark.parametrize("spec, match", [("procedural:x", "procedural:N"), ("procedural:0", "at least 1")])
def test_bad_procedural_spec(spec, match):
    with pytest.raises(ValueError, match=match):
        open_catalog(spec)


def test_enumeration_converts_nothing(monkeypatch, tmp_path):
    monkeypatch.setattr("eval.world.scenes.procedural.generate_house", _boom)
    monkeypatch.setattr(Scene, "build", classmethod(_boom))
    assert len(open_catalog("procedural:1000", cache_dir=tmp_path)) == 1000
    assert _cache_files(tmp_path) == []


@needs_procthor
def test_procthor_folder_names_without_loading(monkeypatch):
    monkeypatch.setattr(procthor, "house_to_scene", _boom)
    cat = open_catalog(str(DEV), asset_db=ASSET_DB, cache_dir=None)
    assert cat.names() == [name for name, _ in load_houses(DEV)] and len(cat) == 30
    assert cat.entries[0].source == str(DEV / "hallway_houses.json")
    assert cat.index("house_3") == cat.names().index("house_3")
    with pytest.raises(KeyError, match="house_99"):
        cat.index("house_99")
    assert cat.cache_misses == 0


@needs_procthor
def test_jsonl_gz_names_match_and_enumeration_does_not_parse(monkeypatch, tmp_path):
    path = _write_jsonl_gz(tmp_path / "three.jsonl.gz", _good_lines())
    eager, _ = load_scenes(str(path), asset_db=ASSET_DB)
    db = _db()
    with monkeypatch.context() as m:
        for target in ("house_to_scene", "_read_json", "load_asset_db"):
            m.setattr(procthor, target, _boom)
        m.setattr(Scene, "build", classmethod(_boom))
        cat = open_catalog(str(path), asset_db=db, cache_dir=None)
    assert cat.names() == [s.name for s in eager] == ["three[0]", "three[1]", "three[2]"]
    _assert_same(cat.load(1), eager[1])


def test_scene_json_folder_names_are_the_scenes_names(tmp_path):
    _tiny("kitchen_b").save(tmp_path / "a.scene.json")
    _tiny("kitchen_a", 3.0).save(tmp_path / "b.scene.json")
    cat = open_catalog(str(tmp_path), cache_dir=None)
    eager, _ = load_scenes(str(tmp_path))
    assert cat.names() == [s.name for s in eager] == ["kitchen_b", "kitchen_a"]
    _assert_same(cat.load(1), eager[1])
    one = open_catalog(str(tmp_path / "b.scene.json"), cache_dir=None)
    assert one.names() == ["kitchen_a"] and one.entries[0].source == str(tmp_path / "b.scene.json")


def test_mesh_names_match(tmp_path):
    from eval.world.scenes.mesh import export_glb

    export_glb(_tiny("t"), tmp_path / "two.m.glb")
    cat = open_catalog(str(tmp_path), cache_dir=None)
    eager, _ = load_scenes(str(tmp_path))
    assert cat.names() == [s.name for s in eager] == ["two"]
    _assert_same(cat.load(0), eager[0])


def test_bad_sources(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        open_catalog(str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="--asset-db"):
        open_catalog(str(tmp_path))
    (tmp_path / "notes.txt").write_text("no houses here")
    with pytest.raises(ValueError, match="no houses found"):
        open_catalog(str(tmp_path), asset_db={})
    (tmp_path / "empty.jsonl").write_text("\n\n")
    with pytest.raises(ValueError, match="no houses found"):
        open_catalog(str(tmp_path / "empty.jsonl"), asset_db={})


# ------------------------------------------------------------------------------ streaming loads


@needs_procthor
def test_malformed_line_is_named_and_the_rest_still_loads(monkeypatch, tmp_path):
    path = _write_jsonl_gz(tmp_path / "mixed.jsonl.gz", _bad_lines())
    opened = []
    real_open = catalog_mod._open_lines
    monkeypatch.setattr(catalog_mod, "_open_lines", lambda p: opened.append(p) or real_open(p))
    cat = open_catalog(str(path), asset_db=ASSET_DB, cache_dir=tmp_path / "cache")
    assert cat.names() == ["mixed[0]", "mixed[1]", "mixed[2]"]
    opened.clear()
    first = cat.load(0)
    with pytest.raises(SceneLoadError) as info:
        cat.load(1)
    err = info.value
    assert err.source == str(path) and err.name == "mixed[1]" and "line 2" in err.reason
    assert str(path) in str(err) and "mixed[1]" in str(err) and "malformed JSON" in str(err)
    assert str(pickle.loads(pickle.dumps(err))) == str(err)
    third = cat.load(2)
    assert opened == [path]  # 0, 1, 2 in order: one pass over the file
    want = house_to_scene(_house("house_7"), _db(), name="mixed[2]", source=str(path))
    _assert_same(third, want)
    assert len(_cache_files(tmp_path / "cache")) == 2  # the malformed line is not cached
    _assert_same(cat.load(0), first)
    assert opened == [path, path]  # an earlier house reopens the file


@needs_procthor
def test_an_unknown_asset_is_a_scene_load_error_and_not_cached(tmp_path):
    house = _house("house_0")
    house["objects"][0]["assetId"] = "no_such_asset"
    path = _write_jsonl_gz(tmp_path / "odd.jsonl.gz", [json.dumps(house)])
    cat = open_catalog(str(path), asset_db=ASSET_DB, cache_dir=tmp_path / "cache")
    with pytest.raises(SceneLoadError, match=r"odd\[0\].*unknown assetId 'no_such_asset'"):
        cat.load(0)
    with pytest.raises(IndexError):
        cat.load(1)
    assert not (tmp_path / "cache").exists() and cat.cache_misses == 0


@needs_procthor
def test_list_and_single_house_files_load_by_index(tmp_path):
    cat = open_catalog(str(DEV), asset_db=ASSET_DB, cache_dir=None)
    name, house = load_houses(DEV / "hallway_houses.json")[1]
    src = str(DEV / "hallway_houses.json")
    _assert_same(cat.load(cat.index(name)), house_to_scene(house, _db(), name=name, source=src))
    eager, _ = load_scenes(str(DEV / "house_7.json"), asset_db=ASSET_DB)
    _assert_same(cat.load(cat.index("house_7")), eager[0])


# ------------------------------------------------------------------------------ the disk cache


@needs_procthor
def test_second_catalog_hits_the_cache_without_converting(monkeypatch, tmp_path):
    spec, cache = str(DEV / "house_0.json"), tmp_path / "cache"
    fresh = open_catalog(spec, asset_db=ASSET_DB, cache_dir=cache)
    scene = fresh.load(0)
    assert (fresh.cache_hits, fresh.cache_misses) == (0, 1)
    assert [p.suffix for p in _cache_files(cache)] == [".npz"]
    with monkeypatch.context() as m:
        m.setattr(procthor, "house_to_scene", _boom)
        m.setattr(Scene, "build", classmethod(_boom))
        again = open_catalog(spec, asset_db=ASSET_DB, cache_dir=cache)
        cached = again.load(0)
    assert (again.cache_hits, again.cache_misses) == (1, 0)
    _assert_same(cached, scene)
    # what keys the cache: the raster settings and the code version
    other = open_catalog(spec, asset_db=ASSET_DB, cache_dir=cache, cell_size=0.1)
    assert other.load(0).grid.cell_size == 0.1 and other.cache_misses == 1
    monkeypatch.setattr(catalog_mod, "_CODE_VERSION", "changed")
    newer = open_catalog(spec, asset_db=ASSET_DB, cache_dir=cache)
    newer.load(0)
    assert newer.cache_misses == 1 and len(_cache_files(cache)) == 3


def test_procedural_cache_round_trip(tmp_path):
    a = open_catalog("procedural:1", seed=4, cache_dir=tmp_path)
    scene = a.load(0)
    b = open_catalog("procedural:1", seed=4, cache_dir=tmp_path)
    _assert_same(b.load(0), scene)
    assert b.cache_hits == 1


@pytest.mark.parametrize("damage", [b"not a zip", None])
def test_a_corrupt_cache_file_is_a_miss_and_is_rewritten(tmp_path, damage):
    _tiny("tiny").save(tmp_path / "tiny.scene.json")
    cache = tmp_path / "cache"
    scene = open_catalog(str(tmp_path), cache_dir=cache).load(0)
    (file,) = _cache_files(cache)
    good = file.read_bytes()
    file.write_bytes(good[: len(good) // 2] if damage is None else damage)  # torn, or garbage
    cat = open_catalog(str(tmp_path), cache_dir=cache)
    _assert_same(cat.load(0), scene)
    assert (cat.cache_hits, cat.cache_misses) == (0, 1)
    assert file.read_bytes() == good and _cache_files(cache) == [file]  # no stray temp file
    again = open_catalog(str(tmp_path), cache_dir=cache)
    again.load(0)
    assert again.cache_hits == 1


def test_a_failed_cache_write_leaves_no_file_and_still_loads(monkeypatch, tmp_path):
    _tiny("tiny").save(tmp_path / "tiny.scene.json")
    cache = tmp_path / "cache"

    def killed(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(catalog_mod.np, "savez_compressed", killed)
    cat = open_catalog(str(tmp_path), cache_dir=cache)
    with pytest.warns(UserWarning, match="could not write.*disk full"):
        scene = cat.load(0)
    assert scene.name == "tiny" and _cache_files(cache) == []


def test_cache_dir_none_writes_nothing_and_default_follows_the_environment(monkeypatch, tmp_path):
    _tiny("tiny").save(tmp_path / "tiny.scene.json")
    monkeypatch.setenv("MVPNAV_SCENE_CACHE", str(tmp_path / "env"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    cat = open_catalog(str(tmp_path), cache_dir=None)
    cat.load(0)
    cat.load(0)
    assert cat.cache_misses == 2 and [p.name for p in tmp_path.iterdir()] == ["tiny.scene.json"]
    open_catalog(str(tmp_path)).load(0)
    assert len(_cache_files(tmp_path / "env")) == 1
    monkeypatch.setenv("MVPNAV_SCENE_CACHE", "")
    assert default_cache_dir() is None and open_catalog(str(tmp_path)).cache_dir is None
    monkeypatch.delenv("MVPNAV_SCENE_CACHE")
    assert default_cache_dir() == tmp_path / "xdg" / "mvpnav-jax" / "scenes"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "mvpnav-jax" / "scenes"
