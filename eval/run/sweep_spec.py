"""The SPEC of ``mvpnav sweep``: which configs a sweep runs, read, validated and named.

A SPEC is a YAML mapping with exactly one of:

- ``grid``: config keys to lists of values; the points are their cartesian product, the first
  key varying slowest (keys in file order)::

    grid:
      planner.sigma_theta_deg: [15, 30, 60]
      planner.explore_weight: [0.25, 0.5]

- ``points``: a list of override mappings, one per point (``{}`` is the base config; a nested
  mapping ``{planner: {sigma_theta_deg: 15}}`` reads as its dotted keys)::

    points:
      - {}
      - {planner.explore_weight: 0.0, planner.sigma_theta_deg: 5}

- ``search``: an optuna study (``eval.run.sweep_search``): ranges or lists of choices, a trial
  budget, an objective, how many trials are asked at a time and the sampler's seed::

    search:
      space:
        planner.sigma_theta_deg: {low: 5, high: 90}           # a float range
        planner.explore_weight: {low: 0.05, high: 2.0, log: true}
        agent.stage_max_steps: {low: 10, high: 60, step: 10}  # ints: an int range
        agent.llm_rating: [true, false]                       # choices
      trials: 24          # the budget
      objective: spl      # success, spl, soft_spl (maximised) or distance_to_goal (minimised)
      batch: 8            # trials asked at a time (default: the run's --batch-size)
      seed: 0             # the sampler's

  Its points are the trials, named ``trial-0000`` on, known only as the study asks for them.

Every grid or points point becomes ``key=value`` overrides of the base config and a name that is
readable and filesystem-safe (``sigma_theta_deg=15,explore_weight=0.5``: the section dropped where
the last part of the key is unambiguous among the swept keys; "base" for no overrides; unique).
Every point is applied to the base config (``eval.run.config.apply_overrides``) before anything
runs, and a search's bounds and choices are, so a bad key or value is a ``ConfigError`` naming
the SPEC file and the key.

Points that differ only in ``planner.*`` keys other than ``planner.window_radius`` share one agent
and one batch (their ``PlannerParams`` travel in the jobs); a point that differs in anything else
(the window radius fixes a compiled shape; protocol, perception, reasoning and agent keys set up
the agent) runs in a group of its own, one group after another (``group_points``). ``run.*`` keys
say what and where the sweep runs (the episodes, their seeds, the folder), the same for every
point: they are set on the command line, not in a SPEC.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import re
from pathlib import Path
from typing import Any, Sequence

import yaml

from eval.run.config import ConfigError, EvalConfig, apply_overrides, config_to_dict, read_yaml

__all__ = ["SweepPoint", "SweepSpec", "SweepGroup", "SearchRange", "SearchSpace", "load_spec",
           "parse_spec", "make_point", "group_points", "agent_key", "SHARED_EXCEPT", "OBJECTIVES"]

KINDS = ("grid", "points", "search")
# planner keys that change the agent's compiled program: points differing in them do not share it
SHARED_EXCEPT = ("planner.window_radius",)
_MAX_NAME = 120
# a search's objectives and which way each is better
OBJECTIVES = {"success": "maximize", "spl": "maximize", "soft_spl": "maximize",
              "distance_to_goal": "minimize"}
SEARCH_KEYS = ("space", "trials", "objective", "batch", "seed")
_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+-]")


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One point: its name, its overrides (``key=value``, in SPEC order), the values they set
    (key: value as the SPEC gives it) and the base config with them applied."""

    name: str
    overrides: tuple[str, ...]
    values: dict
    config: EvalConfig


@dataclasses.dataclass(frozen=True)
class SearchRange:
    """One searched key: a number range (``low`` to ``high`` inclusive, ``log`` scale, ``step``;
    ``is_int`` where the config key is an int) or, where ``choices`` is set, a list of values."""

    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple | None = None
    is_int: bool = False


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """A ``search:`` SPEC: the searched keys (file order) and their ranges, the trial budget,
    the objective (a metric of ``OBJECTIVES``), the trials asked at a time (None: the run's batch
    size) and the sampler's seed."""

    space: dict
    trials: int
    objective: str = "spl"
    batch: int | None = None
    seed: int = 0

    @property
    def direction(self) -> str:
        return OBJECTIVES[self.objective]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A read SPEC: its file, kind ("grid", "points" or "search"), the swept keys (file order),
    the points (first is the reference of the paired differences; a search's are its trials,
    none until they are asked), the mapping as read and, for a search, its ``SearchSpace``."""

    path: str
    kind: str
    keys: tuple[str, ...]
    points: tuple[SweepPoint, ...]
    raw: dict
    search: SearchSpace | None = None


@dataclasses.dataclass(frozen=True)
class SweepGroup:
    """Points run on one agent in one batch; ``differs``: the keys (with this group's values)
    that set it apart from the base config, beyond the planner values the jobs carry."""

    index: int
    points: tuple[SweepPoint, ...]
    differs: dict

    @property
    def config(self) -> EvalConfig:
        """The config the group's agent is built from (its first point's)."""
        return self.points[0].config


def _error(source: str, message: str) -> ConfigError:
    return ConfigError(f"sweep spec {source}: {message}")


def _value_text(value: Any) -> str:
    """A value as the text of a ``key=value`` override (YAML that reads back as ``value``)."""
    if isinstance(value, str):
        try:
            plain = yaml.safe_load(value) == value
        except yaml.YAMLError:
            plain = False
        return value if plain and value.strip() == value and value else json.dumps(value)
    return json.dumps(value)


def _flatten(mapping: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in mapping.items():
        key = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            out.update(_flatten(value, key))
        else:
            out[key] = value
    return out


def _name_value(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "_".join(_name_value(v) for v in value)
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    return str(value)


def _names(points: Sequence[dict], keys: Sequence[str]) -> list[str]:
    """Readable, filesystem-safe, unique names of the points (mappings of dotted keys)."""
    leaves = [k.rsplit(".", 1)[-1] for k in keys]
    short = {k: leaf if leaves.count(leaf) == 1 else k for k, leaf in zip(keys, leaves)}
    names, seen = [], set()
    for values in points:
        name = ",".join(f"{short[k]}={_name_value(v)}" for k, v in values.items()) or "base"
        name = _UNSAFE.sub("_", name)
        if len(name) > _MAX_NAME:
            digest = hashlib.sha1(name.encode()).hexdigest()[:8]
            name = f"{name[:_MAX_NAME - 9]}~{digest}"
        unique, n = name, 1
        while unique in seen:
            n += 1
            unique = f"{name}~{n}"
        seen.add(unique)
        names.append(unique)
    return names


def _read(path: Path) -> dict:
    data = read_yaml(path, "sweep spec")
    if not isinstance(data, dict):
        raise _error(str(path), "must be a mapping with one of grid, points (got "
                                f"{type(data).__name__})")
    return data


def load_spec(path: str | Path, base: EvalConfig) -> SweepSpec:
    """Read and validate the SPEC file ``path`` against the base config ``base``.

    Raises:
      ConfigError: a missing or malformed file, an unknown top-level key, none or more than one
        of grid, points and search, an empty list, a grid value that is not a list, a point that
        is not a mapping, a ``run.*`` key, a bad key or value (named by ``apply_overrides``), two
        points with the same config, a bad search (an unknown key, a range with low > high, a
        log range from 0 or below, a budget that is not a positive int, an unknown objective);
        each message names the file.
    """
    path = Path(path)
    return parse_spec(_read(path), base, str(path))


def parse_spec(data: dict, base: EvalConfig, source: str = "<spec>") -> SweepSpec:
    """``load_spec`` of an already-read mapping; ``source`` names it in errors."""
    unknown = [k for k in data if k not in KINDS]
    if unknown:
        raise _error(source, f"unknown key {unknown[0]!r}; a spec holds one of "
                             f"{', '.join(KINDS)}")
    given = [k for k in KINDS if k in data]
    if len(given) != 1:
        raise _error(source, "needs exactly one of 'grid', 'points' and 'search'"
                     + (f", got {' and '.join(given)}" if given else ""))
    kind = given[0]
    if kind == "search":
        search = _search(data["search"], base, source)
        return SweepSpec(source, kind, tuple(search.space), (), dict(data), search)
    points = _grid(data["grid"], source) if kind == "grid" else _points(data["points"], source)
    keys = list(dict.fromkeys(k for p in points for k in p))
    for key in keys:
        if key.split(".")[0] == "run":
            raise _error(source, f"{kind} key {key!r}: run.* keys say which episodes run, with "
                                 "which seeds and where, the same for every point; set them on "
                                 "the command line (or in --config)")
    configs = []
    for n, values in enumerate(points):
        overrides = [f"{k}={_value_text(v)}" for k, v in values.items()]
        where = (f"grid point {n + 1} ({', '.join(overrides)})" if kind == "grid"
                 else f"points[{n}]")
        try:
            configs.append((apply_overrides(base, overrides), overrides))
        except ConfigError as e:
            raise _error(source, f"{where}: {e}") from None
    seen: dict[str, int] = {}
    for n, (cfg, _) in enumerate(configs):
        text = json.dumps(config_to_dict(cfg), sort_keys=True)
        if text in seen:
            raise _error(source, f"{kind}: points {seen[text] + 1} and {n + 1} give the same "
                                 f"config ({_describe(points[seen[text]])} and "
                                 f"{_describe(points[n])}); each point must differ")
        seen[text] = n
    names = _names(points, keys)
    return SweepSpec(source, kind, tuple(keys),
                     tuple(SweepPoint(name, tuple(ov), dict(values), cfg)
                           for name, values, (cfg, ov) in zip(names, points, configs)),
                     dict(data))


def make_point(name: str, values: dict, base: EvalConfig) -> SweepPoint:
    """The point ``name`` that sets ``values`` (dotted key: value) on ``base``."""
    overrides = tuple(f"{k}={_value_text(v)}" for k, v in values.items())
    return SweepPoint(name, overrides, dict(values), apply_overrides(base, overrides))


def _describe(values: dict) -> str:
    return "{" + ", ".join(f"{k}: {_value_text(v)}" for k, v in values.items()) + "}"


def _grid(grid, source: str) -> list[dict]:
    if not isinstance(grid, dict):
        raise _error(source, f"grid must be a mapping of config keys to lists of values, got "
                             f"{type(grid).__name__}")
    if not grid:
        raise _error(source, "grid is empty; give at least one key and its values")
    for key, values in grid.items():
        if not isinstance(values, list):
            raise _error(source, f"grid key {key!r}: expected a list of values, got "
                                 f"{values!r}")
        if not values:
            raise _error(source, f"grid key {key!r}: the list of values is empty")
    keys = [str(k) for k in grid]
    return [dict(zip(keys, combo)) for combo in itertools.product(*grid.values())]


def _points(points, source: str) -> list[dict]:
    if not isinstance(points, list):
        raise _error(source, f"points must be a list of override mappings, got "
                             f"{type(points).__name__}")
    if not points:
        raise _error(source, "points is empty; give at least one mapping ({} for the base "
                             "config)")
    out = []
    for n, point in enumerate(points):
        if point is None:
            point = {}
        if not isinstance(point, dict):
            raise _error(source, f"points[{n}]: expected a mapping of config keys to values, "
                                 f"got {point!r}")
        out.append(_flatten(point))
    return out


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _search(search, base: EvalConfig, source: str) -> SearchSpace:
    """Validate a ``search:`` mapping (see the module docstring)."""
    if not isinstance(search, dict):
        raise _error(source, "search must be a mapping with space and trials (and objective, "
                             f"batch, seed), got {type(search).__name__}")
    unknown = [k for k in search if k not in SEARCH_KEYS]
    if unknown:
        raise _error(source, f"search: unknown key {unknown[0]!r}; a search holds "
                             f"{', '.join(SEARCH_KEYS)}")
    space = search.get("space")
    if not isinstance(space, dict) or not space:
        raise _error(source, "search.space must be a non-empty mapping of config keys to ranges "
                             "({low, high[, log][, step]}) or lists of choices, got "
                             f"{space!r}")
    for name in ("trials", "batch", "seed"):
        value = search.get(name)
        if value is None and name != "trials":
            continue
        if not isinstance(value, int) or isinstance(value, bool) or (value < 1 and name != "seed"):
            what = "an int" if name == "seed" else "a positive int"
            raise _error(source, f"search.{name} must be {what}, got {value!r}")
    objective = search.get("objective", "spl")
    if objective not in OBJECTIVES:
        raise _error(source, f"search.objective {objective!r}: expected one of "
                             f"{', '.join(OBJECTIVES)}")
    ranges = {}
    for key, given in _flatten_space(space).items():
        if key.split(".")[0] == "run":
            raise _error(source, f"search key {key!r}: run.* keys say which episodes run, with "
                                 "which seeds and where, the same for every trial; set them on "
                                 "the command line (or in --config)")
        ranges[key] = _range(key, given, base, source)
    return SearchSpace(ranges, search["trials"], objective, search.get("batch"),
                       search.get("seed", 0))


def _flatten_space(space: dict, prefix: str = "") -> dict:
    """Dotted keys to ranges: a nested mapping is a section unless it is a range itself."""
    out = {}
    for key, value in space.items():
        key = f"{prefix}.{key}" if prefix else str(key)
        section = (isinstance(value, dict) and value and not {"low", "high"} & set(value)
                   and all(isinstance(v, (dict, list)) for v in value.values()))
        if section:
            out.update(_flatten_space(value, key))
        else:
            out[key] = value
    return out


def _range(key: str, given, base: EvalConfig, source: str) -> SearchRange:
    where = f"search key {key!r}"
    if isinstance(given, list):
        if not given:
            raise _error(source, f"{where}: the list of choices is empty")
        for choice in given:
            if choice is not None and not isinstance(choice, (bool, int, float, str)):
                raise _error(source, f"{where}: a choice must be a number, a string, a bool or "
                                     f"null (optuna's categorical values), got {choice!r}")
        if len({json.dumps(c) for c in given}) < len(given):
            raise _error(source, f"{where}: the choices {given!r} repeat a value")
        _check_values(key, list(given), base, source)
        return SearchRange(choices=tuple(given))
    if isinstance(given, dict):
        extra = [k for k in given if k not in ("low", "high", "log", "step")]
        if extra:
            raise _error(source, f"{where}: unknown key {extra[0]!r}; a range holds low, high, "
                                 "log, step")
        low, high = given.get("low"), given.get("high")
        if not (_number(low) and _number(high)):
            raise _error(source, f"{where}: low and high must both be numbers, got low={low!r}, "
                                 f"high={high!r}")
        if low > high:
            raise _error(source, f"{where}: low {low} is above high {high}")
        log, step = given.get("log", False), given.get("step")
        if not isinstance(log, bool):
            raise _error(source, f"{where}: log must be true or false, got {log!r}")
        if log and low <= 0:
            raise _error(source, f"{where}: a log range needs low > 0, got {low}")
        if step is not None and (not _number(step) or step <= 0 or log):
            raise _error(source, f"{where}: step must be a number above 0, and cannot go with "
                                 f"log, got step={step!r}")
        _check_values(key, [low, high], base, source)
        current = base
        for part in key.split("."):
            current = getattr(current, part)
        ints = isinstance(current, int) and not isinstance(current, bool)
        if ints and not all(isinstance(v, int) for v in (low, high, step or 1)):
            raise _error(source, f"{where}: {key} is an int; its range takes int low, high and "
                                 f"step, got low={low!r}, high={high!r}, step={step!r}")
        return SearchRange(low, high, log, step, is_int=ints)
    raise _error(source, f"{where}: expected a range {{low, high[, log][, step]}} or a list of "
                         f"choices, got {given!r}")


def _check_values(key: str, values: list, base: EvalConfig, source: str) -> None:
    """The key exists and takes these values."""
    for value in values:
        try:
            apply_overrides(base, [f"{key}={_value_text(value)}"])
        except ConfigError as e:
            raise _error(source, f"search key {key!r}: {e}") from None


def _group_key(cfg: EvalConfig) -> dict:
    """What a group's points share: the config less the planner values jobs carry."""
    d = config_to_dict(cfg)
    shared = {k.split(".", 1)[1] for k in SHARED_EXCEPT}
    d["planner"] = {k: v for k, v in d["planner"].items() if k in shared}
    return _flatten(d)


def agent_key(cfg: EvalConfig) -> str:
    """Equal for two configs whose points can share an agent (and its compiled program)."""
    return json.dumps(_group_key(cfg), sort_keys=True)


def group_points(points: Sequence[SweepPoint], base: EvalConfig,
                 first: int = 0) -> list[SweepGroup]:
    """The points in groups that share an agent, in order of their first point, numbered from
    ``first``; each group's ``differs`` names the keys (and values) that set it apart from the
    base config."""
    base_key = _group_key(base)
    buckets: dict[str, list[SweepPoint]] = {}
    keys: dict[str, dict] = {}
    for point in points:
        key = _group_key(point.config)
        text = agent_key(point.config)
        buckets.setdefault(text, []).append(point)
        keys[text] = key
    return [SweepGroup(first + n, tuple(members),
                       {k: v for k, v in keys[text].items() if base_key.get(k) != v})
            for n, (text, members) in enumerate(buckets.items())]
