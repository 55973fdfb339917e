"""A lazy view of a ``--scenes SPEC``: every house known up front, each converted when first asked for.

``open_catalog(spec)`` takes the SPEC grammar of ``eval.world.scene_sources.load_scenes`` (``procedural``,
``procedural:N``, ``*.scene.json``, ``.glb`` / ``.gltf``, ProcTHOR ``.json`` / ``.jsonl`` /
``.jsonl.gz`` or a folder of those, with ``asset_db``) and lists its houses, under the names and in
the order ``load_scenes`` gives them, without converting or rasterising any: a dataset of 10,000
houses opens at the cost of reading its files once. ``SceneCatalog.load(k)`` then reads, converts
and rasterises the k-th house.

Enumeration reads
  - ``procedural:N``: nothing (``procedural_<seed + k>``);
  - ``*.scene.json``: each file's ``"name"`` (JSON-parsed, not built; the file stem if it has none,
    in which case ``load`` raises);
  - ``.glb`` / ``.gltf``: the file names;
  - ProcTHOR ``.jsonl`` / ``.jsonl.gz``: the lines, streamed one at a time and not parsed, counting
    the non-empty ones (``stem[k]``); a ``.json`` file: its first character (``{``: one house named
    by the stem, which ``load`` parses), a list file is parsed to count it.
A house that turns out malformed raises ``SceneLoadError`` from ``load`` and leaves the catalog
usable; a file that cannot be enumerated at all (unreadable, a malformed list file) raises at
``open_catalog``, as ``load_scenes`` would.

Streaming: ``load`` of a ``.jsonl(.gz)`` house keeps the file open at the line after it, so loading
houses in catalog order decompresses each file once; asking for an earlier line reopens the file.
The catalog is not thread-safe.

Disk cache. With a ``cache_dir``, a converted house is stored as one ``.npz`` (every raster array, the
[L, H, W] bands as their values at the occupied cells; ``dropped_bands``; the ``to_dict()`` JSON), and a later load, in this run or the next, rebuilds
the Scene from it without ``Scene.build``. The file is named by a SHA-256 over: the code version (the
bytes of the conversion modules ``eval/world/scenes/{_scene,_raster,procthor,procedural,mesh,
vocabulary}.py`` and of this module, hashed at import), the kind of source, ``cell_size``, the
asset database's content (ProcTHOR), the house's name and its raw source (the ``.jsonl`` line, the
file's bytes, a list file's bytes and index, a ``.gltf``'s buffers, the procedural seed). Changing
any of them misses. Files are written to a temporary name and renamed into place, so a killed run
leaves no torn file (at most a stray ``*.tmp``); an unreadable cache file counts as a miss and is
rewritten. Errors are never cached.

Timings per house on a 2-core CPU (Intel Xeon @ 2.60GHz, no GPU), cache on the local disk:
conversion (a miss, writing its cache file included) and cache load (a hit), the mean over 10
houses after one warm-up, two runs of::

    .venv/bin/python -c "
    import tempfile, time; from pathlib import Path; from eval.world.scene_catalog import open_catalog
    for spec, db in [('procedural:10', None),
                     ('../shared/scenes/procthor/dev', '../shared/scenes/procthor/asset-database.json')]:
        d = tempfile.mkdtemp(); open_catalog(spec, asset_db=db, cache_dir=None).load(0)  # warm-up
        for run in ('convert', 'cached'):
            c = open_catalog(spec, asset_db=db, cache_dir=d); t = time.perf_counter()
            for k in range(10): c.load(k)
            kb = sum(p.stat().st_size for p in Path(d).rglob('*.npz')) / 10 / 1024
            print(spec, run, f'{(time.perf_counter() - t) / 10 * 1e3:.1f} ms/house', f'{kb:.0f} KB')"

  - procedural (seeds 0-9, grids about 250 x 300): conversion 190-235 ms, cache load 10-15 ms;
  - ProcTHOR dev (hallway_houses[0..9], the first 10 in catalog order): conversion 75-125 ms,
    cache load 5-8 ms (plus, once per catalog, about 0.1 s to read and hash the asset database).
A cache file is about 30 KB. Enumerating a ``.jsonl.gz`` of 1,000 dev houses (85 MB of JSON)
takes about 0.2 s, in constant memory.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Callable
from urllib.parse import unquote

import numpy as np

from eval.world.scene_sources import MESH_SUFFIXES, SCENE_SUFFIX, _files, procedural_count
from eval.world.scenes import Scene
from eval.world.scenes import procthor as _procthor
from eval.world.scenes._scene import Room

__all__ = ["SceneLoadError", "CatalogEntry", "SceneCatalog", "open_catalog", "RASTERS",
           "default_cache_dir"]

RASTERS = ("floor", "wall", "door", "door_top", "room", "band_instance", "band_lo", "band_hi",
           "obstacle", "navigable")
"""The Scene's raster fields, as stored in a cache file (``band_*`` are [L, H, W], the rest [H, W])."""
_BANDS = ("band_instance", "band_lo", "band_hi")

_CONVERSION_MODULES = ("_scene.py", "_raster.py", "procthor.py", "procedural.py", "mesh.py",
                       "vocabulary.py")
_LOAD_ERRORS = (ValueError, KeyError, OSError, EOFError)


def _code_version() -> str:
    """SHA-256 of the modules that decide a conversion, and of this one (the cache format)."""
    here = Path(__file__).resolve()
    h = hashlib.sha256()
    for path in [here.parent / "scenes" / m for m in _CONVERSION_MODULES] + [here]:
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


_CODE_VERSION = _code_version()


class SceneLoadError(ValueError):
    """A house of the catalog that could not be loaded.

    Attributes:
      source: the file it comes from (``procedural`` for a generated house).
      name: the house's name in the catalog.
      reason: what went wrong (a line number for malformed JSON, the field, ...).
    """

    def __init__(self, source: str, name: str, reason: str):
        self.source, self.name, self.reason = str(source), name, reason
        super().__init__(f"{self.source}: house {name!r}: {reason}")

    def __reduce__(self):  # picklable across processes despite the three-argument constructor
        return type(self), (self.source, self.name, self.reason)


def _reason(err: BaseException, source: str, name: str) -> str:
    """``err``'s message without the ``<source>: house '<name>': `` its loader already put first."""
    text = f"KeyError {err}" if isinstance(err, KeyError) else str(err)
    for prefix in (f"{source}: ", f"house {name!r}: ", f"scene {name!r}: "):
        text = text[len(prefix):] if text.startswith(prefix) else text
    return text


@dataclasses.dataclass(frozen=True)
class CatalogEntry:
    """One house of a catalog: its ``name`` (the scene id, as ``load_scenes`` names it) and the
    ``source`` file it comes from (``procedural`` for a generated house)."""

    name: str
    source: str


# ------------------------------------------------------------------------------ reading houses

# A reader turns an entry's locator into (raw content for the cache key, a thunk converting it).
_Read = tuple[bytes, Callable[[], Scene]]


class _Procedural:
    kind = "procedural"

    def __init__(self, cell_size: float):
        self.cell_size = cell_size

    def read(self, seed: int, name: str) -> _Read:
        from eval.world.scenes import procedural

        return f"seed {seed}".encode(), lambda: procedural.generate_house(seed, cell_size=self.cell_size)

    def close(self) -> None:
        pass


class _SceneFiles:
    kind = "scene"

    def read(self, path: Path, name: str) -> _Read:
        return path.read_bytes(), lambda: Scene.load(path)

    def close(self) -> None:
        pass


class _Meshes:
    kind = "mesh"

    def __init__(self, cell_size: float):
        self.cell_size = cell_size

    def read(self, path: Path, name: str) -> _Read:
        from eval.world.scenes import mesh

        return _mesh_bytes(path), lambda: mesh.scene_from_mesh(path, name=name, cell_size=self.cell_size)

    def close(self) -> None:
        pass


def _mesh_bytes(path: Path) -> bytes:
    """The mesh file's bytes, and for a ``.gltf`` those of the buffers and images it refers to."""
    raw = path.read_bytes()
    if not path.name.endswith(".gltf"):
        return raw
    try:
        doc = json.loads(raw)
        uris = [item.get("uri", "") for key in ("buffers", "images") for item in doc.get(key, [])]
    except (ValueError, AttributeError, TypeError):
        return raw  # scene_from_mesh will say what is wrong with it
    parts = [raw]
    for uri in uris:
        ref = path.parent / unquote(uri)
        if uri and not uri.startswith("data:") and ref.is_file():
            parts.append(uri.encode() + b"\0" + ref.read_bytes())
    return b"\0".join(parts)


@dataclasses.dataclass
class _Cursor:
    """An open ``.jsonl(.gz)`` stream; ``line`` is the 0-based number of the next line it reads."""

    path: Path
    stream: object
    line: int = 0


def _open_lines(path: Path):
    """A text stream over a ``.jsonl`` or ``.jsonl.gz``, as ``procthor._load_file`` opens it."""
    return (gzip.open if path.name.endswith(".gz") else open)(path, "rt")


class _Procthor:
    """ProcTHOR houses; a locator is ``(path, None)`` (a one-house file), ``(path, ("list", k))``
    or ``(path, ("line", n))`` (0-based line ``n`` of a ``.jsonl(.gz)``)."""

    kind = "procthor"

    def __init__(self, asset_db: dict, cell_size: float):
        self.asset_db, self.cell_size = asset_db, cell_size
        self._cursor: _Cursor | None = None
        self._list: tuple[Path, bytes, list | None] | None = None  # (file, digest, parsed houses)

    def read(self, loc, name: str) -> _Read:
        path, where = loc
        if where is None:
            text = path.read_text()
            return text.encode(), lambda: self._convert(_procthor._read_json(path, text), path, name)
        if where[0] == "line":
            text = self._line(path, where[1])
            # without its newline, a line cut short is reported at its own number (load_houses,
            # which parses it with the newline, puts an error at its end on the next line)
            return text.encode(), lambda: self._convert(
                _procthor._read_json(path, text.rstrip("\n"), where[1]), path, name)
        digest = self._list_digest(path)
        return digest + f"[{where[1]}]".encode(), lambda: self._convert(self._list_house(path, where[1]),
                                                                        path, name)

    def _convert(self, house, path: Path, name: str) -> Scene:
        return _procthor.house_to_scene(house, self.asset_db, name=name, source=str(path),
                                        cell_size=self.cell_size)

    def _line(self, path: Path, n: int) -> str:
        """Line ``n`` (0-based) of ``path``, read forward from the open cursor when it is at or
        before it, else from a freshly opened stream."""
        c = self._cursor
        if c is None or c.path != path or c.line > n:
            self.close()
            c = self._cursor = _Cursor(path, _open_lines(path))
        try:
            while True:
                text = c.stream.readline()
                c.line += 1
                if not text:
                    raise _procthor.SceneFormatError(f"{path}: line {n + 1}: past the end of the "
                                                     "file (it changed since the catalog was opened)")
                if c.line > n:
                    return text
        except BaseException:
            self.close()  # the stream's position is unknown now
            raise

    def _list_digest(self, path: Path) -> bytes:
        if self._list is None or self._list[0] != path:
            self._list = (path, hashlib.sha256(path.read_bytes()).digest(), None)
        return self._list[1]

    def _list_house(self, path: Path, k: int):
        path, digest, houses = self._list
        if houses is None:
            houses = [h for _, h in _procthor._load_file(path)]
            self._list = (path, digest, houses)
        if k >= len(houses):
            raise _procthor.SceneFormatError(f"{path}: has {len(houses)} houses, not {k + 1} "
                                             "(it changed since the catalog was opened)")
        return houses[k]

    def close(self) -> None:
        if self._cursor is not None:
            self._cursor.stream.close()
            self._cursor = None


# ------------------------------------------------------------------------------ the cache


class _Parsed(Scene):
    """``Scene.from_dict``'s parsing without its ``Scene.build``: ``from_dict`` hands the parsed
    vectors to ``cls.build``, which here returns them as a dict of ``Scene`` fields."""

    @classmethod
    def build(cls, name, rooms, walls, doors, objects, *, grid=None, agent_radius=None,
              agent_height=None, max_bands=None, **_) -> dict:
        rooms = tuple(Room(int(r.id), str(r.room_type), np.asarray(r.polygon, float)) for r in rooms)
        return dict(name=name, grid=grid, rooms=rooms, walls=tuple(walls), doors=tuple(doors),
                    objects=tuple(objects), agent_radius=float(agent_radius),
                    agent_height=float(agent_height), max_bands=int(max_bands))


def _to_arrays(scene: Scene, key: str) -> dict[str, np.ndarray]:
    """A cache file's arrays: the [H, W] rasters as they are; the [L, H, W] bands, mostly empty,
    as their values at ``occupied`` (the flat indices where ``band_instance`` > 0: ``Scene.build``
    writes all three bands there and nowhere else)."""
    occupied = np.flatnonzero(scene.band_instance)
    arrays = {f: getattr(scene, f).reshape(-1)[occupied] if f in _BANDS else getattr(scene, f)
              for f in RASTERS}
    arrays.update(occupied=occupied, dropped_bands=np.array(scene.dropped_bands, np.int64),
                  scene=np.array(json.dumps(scene.to_dict())), key=np.array(key))
    return arrays


def _from_arrays(z, key: str) -> Scene:
    """The Scene a cache file holds. Raises (anything) if the file is not one for ``key``."""
    if str(z["key"][()]) != key:
        raise ValueError("a cache file for another key")
    fields = _Parsed.from_dict(json.loads(str(z["scene"][()])), source="scene cache")
    hw = fields["grid"].shape
    shape = (fields.pop("max_bands"), *hw)
    occupied, rasters = z["occupied"], {}
    for f in RASTERS:
        a = z[f]
        if f in _BANDS:
            band = np.zeros(np.prod(shape), a.dtype)
            band[occupied] = a
            a = band.reshape(shape)
        if a.shape != (shape if f in _BANDS else hw):
            raise ValueError(f"{f} has shape {a.shape}")
        rasters[f] = a
    return Scene(**fields, **rasters, dropped_bands=int(z["dropped_bands"][()]))


def default_cache_dir() -> Path | None:
    """Where ``cache_dir="default"`` puts converted houses: ``$MVPNAV_SCENE_CACHE`` if set (the
    empty string: no cache), else ``$XDG_CACHE_HOME/mvpnav-jax/scenes`` (``~/.cache`` unset)."""
    env = os.environ.get("MVPNAV_SCENE_CACHE")
    if env is not None:
        return Path(env).expanduser() if env else None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mvpnav-jax" / "scenes"


# ------------------------------------------------------------------------------ the catalog


class SceneCatalog:
    """The houses of a SPEC, converted on demand (see the module docstring). Make one with
    ``open_catalog``.

    Attributes:
      entries: every house, in ``load_scenes``' order.
      cache_dir: where converted houses are cached, None for no cache.
      cache_hits: loads served from the disk cache.
      cache_misses: loads that converted their house (with or without a cache).
    """

    def __init__(self, entries: list[CatalogEntry], locators: list, reader, settings: str,
                 cache_dir: Path | None):
        self.entries = entries
        self.cache_dir = cache_dir
        self.cache_hits = 0
        self.cache_misses = 0
        self._locators, self._reader, self._settings = locators, reader, settings
        self._index: dict[str, int] | None = None

    def __len__(self) -> int:
        return len(self.entries)

    def names(self) -> list[str]:
        """The houses' names, in catalog order."""
        return [e.name for e in self.entries]

    def index(self, name: str) -> int:
        """The position of the (first) house called ``name``.

        Raises:
          KeyError: no house has that name; the message names it.
        """
        if self._index is None:
            self._index = {}
            for k, e in enumerate(self.entries):
                self._index.setdefault(e.name, k)
        if name not in self._index:
            raise KeyError(f"no scene {name!r} in the catalog ({len(self)} houses)")
        return self._index[name]

    def load(self, k: int) -> Scene:
        """The k-th house as a Scene: from the disk cache if there, else converted (and cached).

        Each call returns a new Scene; keep it if it is needed again.

        Raises:
          IndexError: ``k`` is not in ``0 .. len(self) - 1``.
          SceneLoadError: the house could not be read or converted (malformed JSON, a missing
            field, an unknown asset, a file that changed or vanished); the message names the
            file, the house and the reason. Other houses can still be loaded.
        """
        if not 0 <= k < len(self.entries):
            raise IndexError(f"house {k} of a catalog of {len(self.entries)}")
        entry = self.entries[k]
        try:
            raw, convert = self._reader.read(self._locators[k], entry.name)
            key = self._key(entry.name, raw) if self.cache_dir is not None else None
            scene = self._cached(key) if key is not None else None
            if scene is not None:
                self.cache_hits += 1
                return scene
            scene = convert()
        except _LOAD_ERRORS as err:
            raise SceneLoadError(entry.source, entry.name,
                                 _reason(err, entry.source, entry.name)) from err
        self.cache_misses += 1
        if key is not None:
            self._store(key, scene)
        return scene

    def close(self) -> None:
        """Close the open ``.jsonl(.gz)`` stream, if any (``load`` reopens it when needed)."""
        self._reader.close()

    # ------------------------------------------------------------------ cache files

    def _key(self, name: str, raw: bytes) -> str:
        h = hashlib.sha256()
        for part in (_CODE_VERSION.encode(), self._settings.encode(), name.encode(), raw):
            h.update(b"%d:" % len(part) + part)
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.cache_dir / key[:2] / f"{key}.npz"

    def _cached(self, key: str) -> Scene | None:
        """The Scene cached under ``key``; None if there is none or it cannot be read."""
        try:
            with np.load(self._path(key), allow_pickle=False) as z:
                return _from_arrays(z, key)
        except Exception:  # noqa: BLE001  (absent, torn, corrupt or foreign: a miss, rewritten)
            return None

    def _store(self, key: str, scene: Scene) -> None:
        """Write ``scene`` under ``key`` atomically; a failure to write only warns."""
        path = self._path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{key[:16]}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    np.savez_compressed(f, **_to_arrays(scene, key))
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except Exception as err:  # noqa: BLE001  (a cache that cannot be written costs time only)
            warnings.warn(f"scene cache: could not write {path}: {err}", stacklevel=3)


def _scene_name(path: Path) -> str:
    """The ``name`` a ``*.scene.json`` holds (what ``Scene.load`` names it); its stem if none."""
    try:
        name = json.loads(path.read_bytes()).get("name")
    except (ValueError, AttributeError):
        name = None
    return name if isinstance(name, str) else path.name[: -len(SCENE_SUFFIX)]


def _first_char(path: Path) -> str:
    """The first non-whitespace character of a file (read a few bytes at a time), '' if none."""
    with open(path, "rb") as f:
        while chunk := f.read(256):
            if head := chunk.lstrip(b" \t\r\n"):
                return chr(head[0])
    return ""


def _procthor_houses(path: Path) -> tuple[list[str], list]:
    """Names and locators of the houses in ProcTHOR files (see ``_Procthor``), as
    ``procthor.load_houses`` names them.

    Raises:
      SceneFormatError: a file that cannot be read, or a ``.json`` that is not a house (malformed
        JSON, or neither a house nor a list).
    """
    names, locators = [], []
    for f in _procthor._house_files(path):
        stem = _procthor._stem(f)
        if f.name.endswith((".jsonl", ".jsonl.gz")):
            try:
                with _open_lines(f) as stream:
                    lines = [n for n, text in enumerate(stream) if text.strip()]
            except (OSError, EOFError, UnicodeDecodeError) as err:
                raise _procthor.SceneFormatError(f"{f}: unreadable: {err}") from err
            names += [f"{stem}[{k}]" for k in range(len(lines))]
            locators += [(f, ("line", n)) for n in lines]
        elif _first_char(f) == "{":
            names.append(stem)
            locators.append((f, None))
        else:  # a list (or garbage, which raises as load_houses does)
            houses = _procthor._load_file(f)
            names += [name for name, _ in houses]
            locators += [(f, ("list", k)) for k in range(len(houses))]
    return names, locators


def _asset_db(asset_db) -> tuple[dict, str]:
    """The asset database and the SHA-256 of its content (its file's bytes)."""
    if isinstance(asset_db, dict):
        return asset_db, hashlib.sha256(json.dumps(asset_db, sort_keys=True).encode()).hexdigest()
    if not Path(asset_db).is_file():
        raise FileNotFoundError(f"--asset-db {str(asset_db)!r}: no such file")
    digest = hashlib.sha256(Path(asset_db).read_bytes()).hexdigest()
    return _procthor.load_asset_db(asset_db), digest


def open_catalog(spec: str = "procedural", *, asset_db: str | Path | dict | None = None,
                 num_scenes: int = 10, seed: int = 0, cell_size: float = 0.05,
                 cache_dir: Path | str | None = "default") -> SceneCatalog:
    """The catalog of the houses a SPEC names, none of them converted yet.

    Args:
      spec: as ``load_scenes``' (see the module docstring).
      asset_db: the ProcTHOR asset database (a path, or ``load_asset_db``'s dict); read here once.
      num_scenes: the number of houses of plain ``procedural``.
      seed: procedural houses are ``generate_house(seed + k, cell_size=cell_size)``.
      cell_size: the rasters' cell, metres.
      cache_dir: a folder for converted houses, ``"default"`` for ``default_cache_dir()``, None
        (or ``""``) for no cache.

    Returns:
      the catalog; ``entries`` names the houses exactly as ``load_scenes`` would.

    Raises:
      FileNotFoundError: the path (or the asset database) does not exist.
      ValueError: a ProcTHOR source without an asset database, an empty folder or a source with no
        houses, a bad ``N``; ``SceneFormatError`` for a file that cannot be enumerated.
    """
    if cache_dir == "default":
        cache_dir = default_cache_dir()
    cache_dir = Path(cache_dir) if cache_dir not in (None, "") else None
    settings = f"cell_size {cell_size!r}"
    if spec == "procedural" or spec.startswith("procedural:"):
        seeds = [seed + k for k in range(procedural_count(spec, num_scenes))]
        entries = [CatalogEntry(f"procedural_{s}", "procedural") for s in seeds]
        return SceneCatalog(entries, seeds, _Procedural(cell_size), f"procedural {settings}", cache_dir)

    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--scenes {spec!r}: no such file or folder")
    for suffixes, reader, name in [((SCENE_SUFFIX,), _SceneFiles(), _scene_name),
                                   (MESH_SUFFIXES, _Meshes(cell_size), lambda p: p.name.split(".")[0])]:
        if path.name.endswith(suffixes) or (path.is_dir() and _files(path, suffixes)):
            paths = [path] if path.is_file() else _files(path, suffixes)
            entries = [CatalogEntry(name(p), str(p)) for p in paths]
            return SceneCatalog(entries, paths, reader, f"{reader.kind} {settings}", cache_dir)

    if asset_db is None:
        raise ValueError(f"--scenes {spec!r} is read as ProcTHOR houses, which need --asset-db "
                         "(the asset-database.json that gives each assetId its type and size)")
    db, digest = _asset_db(asset_db)
    names, locators = _procthor_houses(path)
    if not names:
        raise ValueError(f"--scenes {spec!r}: no houses found")
    entries = [CatalogEntry(n, str(f)) for n, (f, _) in zip(names, locators)]
    return SceneCatalog(entries, locators, _Procthor(db, cell_size),
                        f"procthor {settings} asset_db {digest}", cache_dir)
