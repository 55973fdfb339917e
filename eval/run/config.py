"""Evaluation configs: typed, validated YAML, composed from defaults, overridable as ``key=value``.

An ``EvalConfig`` holds one frozen dataclass per section (``protocol``, ``planner``, ``perception``,
``reasoning``, ``agent``, ``run``). Its defaults are the dataclass defaults;
``configs/default.yaml`` writes every one of them out. A file may start with
``defaults: [a.yaml, ...]`` (paths relative to the file): those are composed in order (mappings
deep-merged), then the file's own keys on top.
Overrides are ``section.key=value`` or ``section.sub.key=value``; the value is parsed as YAML
(``true``, ``0.5``, ``[0.5, 2.0]``, ``null``) and checked against the field's declared type.

Sections that mirror another dataclass are built from it by introspection, so a new field there
appears here without an edit:

- ``protocol``: ``name`` (a preset of ``eval.world.protocol.PRESETS``) and every other field of
  ``eval.world.protocol.Protocol`` as an optional override (null keeps the preset's value).
- ``planner``: every field of ``mvpnav_jax.PlannerParams`` except ``turn_angle`` and
  ``forward_step`` (those come from the protocol). ``PlannerParams.sigma_theta`` is radians; the
  config holds it in degrees as ``sigma_theta_deg``, converted by ``planner_params``.
- ``perception.simulated``: every field of ``perception.backends.SimulatedPerceptionConfig``
  (its tuples are YAML lists of two numbers).

Type rules: an int field takes an integral number only (``3`` or ``3.0``, not ``3.5`` or ``true``);
a float field takes any number (also ``1e-3``, which YAML 1.1 reads as a string); a bool field only
``true``/``false``; a str field only a string; ``X | None`` also ``null``. Every error is a
``ConfigError`` that names the dotted key, the offending value or file, and what was expected.

A config never holds an API key: ``reasoning.chat.api_key_env`` names the environment variable
that does, and a key named ``api_key`` anywhere is rejected.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Sequence

import yaml

from eval.agent.settings import AgentSettings
from eval.world.protocol import PRESETS, Protocol, protocol
from mvpnav_jax import PlannerParams
from perception.backends import (GEOMETRY_BACKENDS, SEGMENTATION_BACKENDS,
                                 SimulatedPerceptionConfig)

__all__ = [
    "CONFIG_DIR", "REASONING_BACKENDS", "ConfigError", "EvalConfig", "ProtocolConfig",
    "PlannerConfig", "PerceptionConfig", "SimulatedConfig", "ReasoningConfig", "ChatConfig",
    "AgentConfig", "RunConfig", "load_config", "apply_overrides", "config_to_dict",
    "config_from_dict", "RUN_KEYS_BESIDE_RESULTS",
    "protocol_of", "planner_params", "simulated_perception_config", "backend_specs",
    "load_ablations", "read_yaml",
]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
REASONING_BACKENDS = ("cooccurrence", "embedding", "uniform", "chat")
CHAT_FORMATS = ("json_schema", "json_object+schema", "json_object")  # perception.reasoning.chat


class ConfigError(ValueError):
    """A config file, override or value that cannot be accepted; the message says which and why."""


# ---------------------------------------------------------------------------------------------
# Sections.

_PROTOCOL_TYPES = typing.get_type_hints(Protocol)
ProtocolConfig = dataclasses.make_dataclass(
    "ProtocolConfig",
    [("name", str, dataclasses.field(default="habitat"))]
    + [(f.name, _PROTOCOL_TYPES[f.name] | None, dataclasses.field(default=None))
       for f in dataclasses.fields(Protocol) if f.name != "name"],
    frozen=True, namespace={
        "__module__": __name__,
        "__doc__": "The protocol: ``name`` a preset of ``eval.world.protocol.PRESETS``; every other "
                   "field overrides that preset's field of the same name (None: keep it)."})

_FROM_PROTOCOL = ("turn_angle", "forward_step")  # PlannerParams fields the protocol sets
_IN_DEGREES = {"sigma_theta": "sigma_theta_deg"}  # PlannerParams radians -> config degrees


def _planner_fields():
    out = []
    for f in dataclasses.fields(PlannerParams):
        if f.name in _FROM_PROTOCOL:
            continue
        if f.name in _IN_DEGREES:
            out.append((_IN_DEGREES[f.name], float,
                        dataclasses.field(default=round(math.degrees(f.default), 9))))
        else:
            out.append((f.name, float, dataclasses.field(default=float(f.default))))
    return out


PlannerConfig = dataclasses.make_dataclass(
    "PlannerConfig", _planner_fields(), frozen=True,
    namespace={
        "__module__": __name__,
        "__doc__": "``mvpnav_jax.PlannerParams`` as floats, less ``turn_angle`` and "
                   "``forward_step`` (from the protocol); ``sigma_theta_deg`` is "
                   "``PlannerParams.sigma_theta`` in degrees (default 30)."})

_SIMULATED_TYPES = typing.get_type_hints(SimulatedPerceptionConfig)
SimulatedConfig = dataclasses.make_dataclass(
    "SimulatedConfig",
    [(f.name, _SIMULATED_TYPES[f.name], dataclasses.field(default=f.default))
     for f in dataclasses.fields(SimulatedPerceptionConfig)],
    frozen=True, namespace={
        "__module__": __name__,
        "__doc__": "Every field of ``perception.backends.SimulatedPerceptionConfig``: the rates "
                   "of the simulated foundation models."})


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """The perception front-end.

    Attributes:
      geometry, segmentation: backend names of ``perception.backends.make_backends``.
      oracle: perfect perception; both backends become "oracle" whatever the two names say.
      occupancy_stride: pixel stride of the back-projection into BEV occupancy.
      min_baseline: metres of trajectory baseline below which scale comes from the camera height
        instead of Umeyama alignment (a rotation-only scan is degenerate).
      iou_threshold: 3D IoU above which a detection joins a GSSL entry.
      gssl_capacity: entity slots N of the GSSL and its padded tensors.
      map_range: metres of depth beyond which pixels stay out of the map.
      free_space: rays that pass a cell at the agent's heights count against its obstacle
        points (``perception.free_space``).
      simulated: the simulated backends' rates (ignored under ``oracle``).
    """

    geometry: str = "simulated"
    segmentation: str = "simulated"
    oracle: bool = False
    # the agent's defaults (eval.agent.AgentSettings), which these set
    occupancy_stride: int = AgentSettings.occupancy_stride
    min_baseline: float = AgentSettings.min_baseline
    iou_threshold: float = AgentSettings.iou_threshold
    gssl_capacity: int = AgentSettings.gssl_capacity
    map_range: float = AgentSettings.map_range
    free_space: bool = AgentSettings.free_space
    simulated: SimulatedConfig = dataclasses.field(default_factory=SimulatedConfig)


@dataclasses.dataclass(frozen=True)
class ChatConfig:
    """An OpenAI-compatible chat endpoint (GPT-4o-mini, a local Ollama or vLLM server).

    Attributes:
      base_url: the API root, ``http(s)://...``.
      model: the model name sent with each request.
      api_key_env: the NAME of the environment variable holding the key (never the key).
      timeout: seconds per request; retries: attempts after the first failure.
      cache_path: a reply cache file, or None for no cache.
      judge_with_images: send the judge step's frames with the prompt.
      max_tokens: the most tokens a stage reply may take; None: sized to the reply's schema
        (``perception.reasoning.chat.reply_tokens``).
      concurrency: requests in flight together.
      response_format: "json_schema" (the reply's JSON Schema; where the server refuses it,
        "json_object+schema", then "json_object"), "json_object+schema" (llama-cpp-python's
        server's form) or "json_object" (JSON mode, no schema).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o-mini"
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 30.0
    retries: int = 2
    cache_path: str | None = None
    judge_with_images: bool = False
    max_tokens: int | None = None
    concurrency: int = 8
    response_format: str = "json_schema"


@dataclasses.dataclass(frozen=True)
class ReasoningConfig:
    """The high-level reasoning (the paper's VLM).

    Attributes:
      backend: one of ``REASONING_BACKENDS``.
      judge_accuracy: probability that an offline backend's judge step confirms or rejects a
        candidate correctly (1.0: an oracle judge).
      chat: the ``chat`` backend's endpoint.
    """

    backend: str = "cooccurrence"
    judge_accuracy: float = 0.9
    chat: ChatConfig = dataclasses.field(default_factory=ChatConfig)


_AGENT_TYPES = typing.get_type_hints(AgentSettings)
# AgentSettings fields set elsewhere: by the protocol and planner sections, by the perception
# section, and by the benchmark's reference loop
_NOT_AGENT = ("protocol", "params", "replan_every_step", "gssl_capacity", "occupancy_stride",
              "min_baseline", "iou_threshold", "map_range", "free_space")
AgentConfig = dataclasses.make_dataclass(
    "AgentConfig",
    [(f.name, _AGENT_TYPES[f.name], dataclasses.field(default=f.default))
     for f in dataclasses.fields(AgentSettings) if f.name not in _NOT_AGENT]
    + [("llm_rating", bool, dataclasses.field(default=True)),
       ("value_map_snapshots", int, dataclasses.field(default=4)),
       ("trajectory_samples", int, dataclasses.field(default=12))],
    frozen=True, namespace={
        "__module__": __name__,
        "__doc__": "The agent's stage logic (the fields of ``eval.agent.AgentSettings`` that "
                   "document them), ``llm_rating`` (off: the paper's w/o LLM rating ablation, "
                   "uniform scores), and what a run keeps for its report: ``value_map_snapshots`` "
                   "value maps and ``trajectory_samples`` trajectories."})


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What to evaluate and where the results go.

    Attributes:
      scenes: "procedural" or a folder of ProcTHOR house JSON files.
      asset_db: ProcTHOR's ``asset-database.json`` (needed for ProcTHOR houses), or None.
      num_scenes: houses; episodes: episodes in all; seed: the run's seed.
      episodes_file: a Habitat ObjectNav ``json.gz`` (or a folder of per-scene files) whose
        episodes run instead of ``episodes`` sampled ones; None: sample.
      batch_size: episodes simulated at once (slots of the continuous batch).
      out: the output folder; checkpoint_every: finished episodes between checkpoints.
      prefetch: convert the next house and sample its episodes on a background thread while
        the current episodes run.
      videos: after the run, replay this many episodes (failures first) as videos in
        ``out/videos/``, linked from the report (``mvpnav replay``); 0: none.
      ray: run on Ray (``eval.run.ray_executor``): ``local:N`` (a cluster of N workers on this
        machine), ``auto`` (the cluster ``RAY_ADDRESS`` or ``ray start`` names) or an address;
        None: in this process.
      ray_cpus_per_worker: CPUs of each Ray worker (None: the cores shared out on ``local:N``,
        one on a cluster).
      ray_ship_data: send ``scenes`` and ``asset_db`` to every Ray worker through the object
        store (``eval.run.ray_data``); without it they are sent only to the nodes that lack
        them.
      record_decisions: keep every stage decision of every episode in ``out/decisions/``
        (``eval.agent.decision_records``), what ``mvpnav tune`` learns from.
    """

    scenes: str = "procedural"
    asset_db: str | None = None
    num_scenes: int = 10
    episodes: int = 100
    episodes_file: str | None = None
    seed: int = 0
    batch_size: int = 8
    out: str = "runs/default"
    checkpoint_every: int = 10
    prefetch: bool = True
    videos: int = 0
    ray: str | None = None
    ray_cpus_per_worker: int | None = None
    ray_ship_data: bool = False
    record_decisions: bool = False


# run keys that change how a run is carried out or where it is written, not its records
# (left out of a run's fingerprint, so a resume may change them)
RUN_KEYS_BESIDE_RESULTS = ("out", "batch_size", "checkpoint_every", "prefetch", "videos", "ray",
                           "ray_cpus_per_worker", "ray_ship_data", "record_decisions")


def parse_ray(value: str) -> tuple[str, int | None]:
    """``("local", N)`` for ``local:N``, ``("auto", None)``, or ``(address, None)``.

    Raises:
      ValueError: none of these, with what is accepted.
    """
    if value.startswith("local:"):
        n = value[len("local:"):]
        if n.isdigit() and int(n) >= 1:
            return "local", int(n)
    elif value == "auto" or re.fullmatch(r"(ray://)?[A-Za-z0-9_.\-\[\]:]+:\d+", value):
        return value, None
    raise ValueError(f"{value!r} is not a Ray cluster: give local:N (N >= 1 workers on this "
                     "machine), auto (the cluster RAY_ADDRESS or `ray start` names) or an "
                     "address (HOST:PORT, ray://HOST:PORT)")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """A whole evaluation config: one field per section."""

    protocol: ProtocolConfig = dataclasses.field(default_factory=ProtocolConfig)
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    perception: PerceptionConfig = dataclasses.field(default_factory=PerceptionConfig)
    reasoning: ReasoningConfig = dataclasses.field(default_factory=ReasoningConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)


# ---------------------------------------------------------------------------------------------
# Types and coercion.

class _Mismatch(Exception):
    pass


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_section(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _optional_inner(tp):
    """``X`` for ``X | None`` (or ``Optional[X]``), else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _type_name(tp) -> str:
    inner = _optional_inner(tp)
    if inner is not None:
        return f"{_type_name(inner)} or null"
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        return f"a list of {len(args)} numbers" if set(args) == {float} else str(tp)
    return {bool: "bool (true or false)", int: "int (an integral number)",
            float: "float (a number)", str: "str"}.get(tp, getattr(tp, "__name__", str(tp)))


_SCIENTIFIC = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _convert(value, tp):
    """``value`` as the declared type ``tp``; raises ``_Mismatch`` where it is not one."""
    inner = _optional_inner(tp)
    if inner is not None:
        return None if value is None else _convert(value, inner)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise _Mismatch
        return tuple(_convert(v, a) for v, a in zip(value, args))
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and _SCIENTIFIC.fullmatch(value.strip()):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"config fields of type {tp!r} are not supported")
    raise _Mismatch


def _where(source: str | None) -> str:
    return f" (in {source})" if source else ""


def _coerce(value, tp, key: str, source: str | None):
    try:
        return _convert(value, tp)
    except _Mismatch:
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} "
                          f"({type(value).__name__}){_where(source)}") from None


# ---------------------------------------------------------------------------------------------
# Key checks and building a config from a mapping.

def _api_key_error(key: str, source: str | None) -> ConfigError:
    return ConfigError(f"{key}{_where(source)}: a config must never hold an API key; put the key "
                       "in an environment variable and name that variable in "
                       "reasoning.chat.api_key_env (default OPENAI_API_KEY)")


def _unknown_key_error(cls, prefix: str, name: str, source: str | None) -> ConfigError:
    key = f"{prefix}.{name}" if prefix else str(name)
    known = [f.name for f in dataclasses.fields(cls)]
    parts = [f"unknown config key {key!r}{_where(source)}"]
    close = difflib.get_close_matches(str(name), known, n=1)
    if close:
        parts.append(f"did you mean {(prefix + '.' if prefix else '') + close[0]!r}?")
    parts.append(f"known {f'keys of {prefix!r}' if prefix else 'sections'}: {', '.join(known)}")
    return ConfigError("; ".join(parts))


def _field_type(cls, prefix: str, name, source: str | None):
    """The declared type of ``cls``'s field ``name``; unknown names and ``api_key`` raise."""
    if name == "api_key":
        raise _api_key_error(f"{prefix}.{name}" if prefix else name, source)
    hints = _hints(cls)
    if name not in hints:
        raise _unknown_key_error(cls, prefix, name, source)
    return hints[name]


def _build(cls, tree, prefix: str, source: str | None):
    """An instance of section ``cls`` from a mapping (None: empty); unset fields keep defaults."""
    tree = {} if tree is None else tree
    if not isinstance(tree, dict):
        raise ConfigError(f"{prefix or 'the config'}{_where(source)}: expected a mapping of keys, "
                          f"got {tree!r}")
    kwargs = {}
    for name, value in tree.items():
        tp = _field_type(cls, prefix, name, source)
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = (_build(tp, value, key, source) if _is_section(tp)
                        else _coerce(value, tp, key, source))
    return cls(**kwargs)


def config_from_dict(tree: dict, source: str | None = None) -> EvalConfig:
    """A config from ``config_to_dict``'s form (a run's ``summary.json`` keeps it), validated;
    errors name ``source``."""
    return _validate(_build(EvalConfig, tree, "", source))


def config_to_dict(cfg) -> dict:
    """A config (or one section) as plain nested dicts of JSON types (tuples become lists).

    ``load_config`` of a YAML dump of the result gives back an equal config.
    """
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = config_to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


# ---------------------------------------------------------------------------------------------
# Validation of values.

def _check(ok: bool, key: str, value, must: str):
    if not ok:
        raise ConfigError(f"{key} = {value!r}: must be {must}")


_AT_LEAST_1 = ("run.num_scenes", "run.episodes", "run.batch_size", "run.checkpoint_every",
               "agent.stage_max_frames", "agent.stage_max_steps", "agent.judge_max_turns",
               "agent.judge_frames",
               "agent.stuck_steps", "agent.planner_entities", "perception.occupancy_stride",
               "perception.gssl_capacity", "reasoning.chat.concurrency")
_AT_LEAST_0 = ("agent.scan_turns", "agent.min_stage_steps", "agent.recovery_steps",
               "agent.blocked_steps",
               "agent.value_map_snapshots", "agent.trajectory_samples", "reasoning.chat.retries",
               "run.videos",
               "perception.min_baseline", "agent.collision_radius")
_POSITIVE = ("agent.judge_radius", "agent.stuck_distance",
             "perception.map_range", "reasoning.chat.timeout")
_UNIT = ("perception.iou_threshold", "reasoning.judge_accuracy", "planner.eta_explored")
# planner fields that may be zero; every other planner field must be positive and finite
_PLANNER_NONNEGATIVE = ("explore_weight",)
_PROTOCOL_NONNEGATIVE = ("view_point_radius", "min_geodesic")


def _get(cfg, key: str):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _validate(cfg: EvalConfig) -> EvalConfig:
    """``cfg`` if every value is in range; else a ``ConfigError`` naming the key and the value."""
    for key in _AT_LEAST_1:
        _check(_get(cfg, key) >= 1, key, _get(cfg, key), ">= 1")
    for key in _AT_LEAST_0:
        _check(_get(cfg, key) >= 0, key, _get(cfg, key), ">= 0")
    for key in _POSITIVE:
        _check(_get(cfg, key) > 0, key, _get(cfg, key), "> 0")
    for key in _UNIT:
        _check(0.0 <= _get(cfg, key) <= 1.0, key, _get(cfg, key), "in [0, 1]")
    for name, value in config_to_dict(cfg.planner).items():
        lo_ok = value >= 0 if name in _PLANNER_NONNEGATIVE else value > 0
        _check(lo_ok and math.isfinite(value), f"planner.{name}", value,
               "finite and >= 0" if name in _PLANNER_NONNEGATIVE else "finite and > 0")
    p = cfg.protocol
    _check(p.name in PRESETS, "protocol.name", p.name, f"one of {', '.join(PRESETS)}")
    resolved = protocol_of(cfg)
    for f in dataclasses.fields(Protocol):
        value = getattr(resolved, f.name)
        if f.name == "name":
            continue
        lo_ok = value >= 0 if f.name in _PROTOCOL_NONNEGATIVE else value > 0
        _check(lo_ok and math.isfinite(value), f"protocol.{f.name}", value,
               "finite and >= 0" if f.name in _PROTOCOL_NONNEGATIVE else "finite and > 0")
    _check(resolved.turn_angle_deg <= 180, "protocol.turn_angle_deg", resolved.turn_angle_deg,
           "<= 180")
    _check(resolved.min_geodesic <= resolved.max_geodesic, "protocol.min_geodesic",
           resolved.min_geodesic, f"<= protocol.max_geodesic ({resolved.max_geodesic})")
    per = cfg.perception
    _check(per.geometry in GEOMETRY_BACKENDS, "perception.geometry", per.geometry,
           f"one of {', '.join(GEOMETRY_BACKENDS)}")
    _check(per.segmentation in SEGMENTATION_BACKENDS, "perception.segmentation", per.segmentation,
           f"one of {', '.join(SEGMENTATION_BACKENDS)}")
    try:
        simulated_perception_config(dataclasses.replace(cfg, perception=dataclasses.replace(
            per, oracle=False)))
    except ValueError as e:
        raise ConfigError(f"perception.simulated: {e}") from None
    r = cfg.reasoning
    _check(r.backend in REASONING_BACKENDS, "reasoning.backend", r.backend,
           f"one of {', '.join(REASONING_BACKENDS)}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", r.chat.api_key_env):  # not echoed: a key?
        raise ConfigError("reasoning.chat.api_key_env must be the NAME of an environment variable "
                          "(letters, digits, _), never the key itself")
    _check(r.chat.base_url.startswith(("http://", "https://")), "reasoning.chat.base_url",
           r.chat.base_url, "an http:// or https:// URL")
    _check(r.chat.max_tokens is None or r.chat.max_tokens >= 1, "reasoning.chat.max_tokens",
           r.chat.max_tokens, "at least 1, or null (sized to the reply's schema)")
    _check(r.chat.response_format in CHAT_FORMATS, "reasoning.chat.response_format",
           r.chat.response_format, f"one of {', '.join(CHAT_FORMATS)}")
    _check(bool(cfg.run.out), "run.out", cfg.run.out, "a non-empty path")
    if cfg.run.ray is not None:
        try:
            parse_ray(cfg.run.ray)
        except ValueError as e:
            raise ConfigError(f"run.ray: {e}") from None
    _check(cfg.run.ray_cpus_per_worker is None or cfg.run.ray_cpus_per_worker >= 1,
           "run.ray_cpus_per_worker", cfg.run.ray_cpus_per_worker, "at least 1, or null")
    return cfg


# ---------------------------------------------------------------------------------------------
# Files, composition and overrides.

def read_yaml(path: Path, kind: str = "config file"):
    """The YAML document in ``path``; a ``ConfigError`` naming the ``kind`` of file when it is
    missing, or its line when it is not YAML."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(f"{kind} {str(path)!r} not found") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError(f"YAML syntax error in {kind} {path}{line}: {problem}") from None


def _read_yaml(path: Path) -> dict:
    data = read_yaml(path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must be a mapping of sections, got "
                          f"{type(data).__name__}")
    return data


def _merge(base: dict, top: dict) -> dict:
    """Deep merge: mappings merge key by key (None over a mapping is an empty section), anything
    else in ``top`` replaces."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(out.get(key), dict) and (value is None or isinstance(value, dict)):
            out[key] = _merge(out[key], value or {})
        else:
            out[key] = value
    return out


def _compose(path: Path, stack: tuple[Path, ...] = ()) -> dict:
    """The merged mapping of ``path`` and its ``defaults``, each file's keys checked on the way."""
    path = path.resolve()
    if path in stack:
        raise ConfigError(f"defaults cycle: {' -> '.join(str(p) for p in stack + (path,))}")
    raw = _read_yaml(path)
    defaults = raw.pop("defaults", [])
    if isinstance(defaults, str):
        defaults = [defaults]
    if not isinstance(defaults, list) or not all(isinstance(d, str) for d in defaults):
        raise ConfigError(f"{path}: defaults must be a list of file names, got {defaults!r}")
    _build(EvalConfig, raw, "", str(path))  # unknown keys and types, named with this file
    merged: dict = {}
    for name in defaults:
        parent = path.parent / name
        if not parent.exists():
            raise ConfigError(f"defaults file {name!r} of {path} not found (looked for {parent})")
        merged = _merge(merged, _compose(parent, stack + (path,)))
    return _merge(merged, raw)


def _override(tree: dict, text: str) -> None:
    """Apply one ``section.key=value`` to the plain ``tree`` of a config, checked and coerced."""
    key, sep, value_text = text.partition("=")
    key = key.strip()
    source = f"override {text!r}"
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"malformed override {text!r}: expected section.key=value, e.g. "
                          "run.batch_size=16")
    parts = key.split(".")
    if "api_key" in parts:  # named without the override's text: that would echo the secret
        raise _api_key_error(key, "an override")
    try:
        value = yaml.safe_load(value_text)
    except yaml.YAMLError as e:
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]  # PyYAML's is 5 lines
        raise ConfigError(f"{source}: the value {value_text!r} is not valid YAML ({problem})") \
            from None
    cls, node, prefix = EvalConfig, tree, ""
    for i, part in enumerate(parts):
        tp = _field_type(cls, prefix, part, source)
        prefix = f"{prefix}.{part}" if prefix else part
        last = i == len(parts) - 1
        if _is_section(tp) and last:
            raise ConfigError(f"{source}: {prefix!r} is a section; set one of its keys: "
                              f"{', '.join(f.name for f in dataclasses.fields(tp))}")
        if not _is_section(tp) and not last:
            raise ConfigError(f"{source}: {prefix!r} is a value ({_type_name(tp)}), not a section")
        if last:
            node[part] = _coerce(value, tp, prefix, source)
        else:
            cls, node = tp, node[part]


def apply_overrides(cfg: EvalConfig, overrides: Sequence[str]) -> EvalConfig:
    """``cfg`` with ``section.key=value`` overrides applied in order, then validated.

    Raises:
      ConfigError: a malformed override, an unknown key, a value of the wrong type or out of range.
    """
    if isinstance(overrides, str):
        raise ConfigError(f"overrides must be a sequence of 'key=value' strings, got the string "
                          f"{overrides!r}")
    tree = config_to_dict(cfg)
    for text in overrides:
        _override(tree, text)
    return _validate(_build(EvalConfig, tree, "", None))


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> EvalConfig:
    """The config of a YAML file (composed with its defaults) or the built-in defaults, overridden.

    Args:
      path: a YAML config file; None for the built-in defaults (what ``configs/default.yaml`` says).
      overrides: ``section.key=value`` strings, applied after the file.

    Raises:
      ConfigError: a missing file, a YAML syntax error, an unknown key, a wrong type, a bad value.
    """
    if path is None:
        cfg = EvalConfig()
    else:
        path = Path(path)
        cfg = _build(EvalConfig, _compose(path), "", str(path))
    return apply_overrides(cfg, overrides)


# ---------------------------------------------------------------------------------------------
# What the config builds.

def protocol_of(cfg: EvalConfig) -> Protocol:
    """The ``eval.world.protocol.Protocol``: the named preset with the non-null overrides applied."""
    overrides = {k: v for k, v in config_to_dict(cfg.protocol).items()
                 if k != "name" and v is not None}
    return protocol(cfg.protocol.name, **overrides)


def planner_params(cfg: EvalConfig) -> PlannerParams:
    """``PlannerParams`` of the config (degrees to radians; turn and step from the protocol)."""
    values = config_to_dict(cfg.planner)
    for radians_name, degrees_name in _IN_DEGREES.items():
        values[radians_name] = math.radians(values.pop(degrees_name))
    p = protocol_of(cfg)
    return PlannerParams(**values, turn_angle=math.radians(p.turn_angle_deg),
                         forward_step=p.forward_step)


def simulated_perception_config(cfg: EvalConfig) -> SimulatedPerceptionConfig:
    """The simulated backends' rates: ``SimulatedPerceptionConfig.oracle()`` under
    ``perception.oracle``, else the ``perception.simulated`` section."""
    if cfg.perception.oracle:
        return SimulatedPerceptionConfig.oracle()
    return SimulatedPerceptionConfig(**{f.name: getattr(cfg.perception.simulated, f.name)
                                        for f in dataclasses.fields(SimulatedConfig)})


def backend_specs(cfg: EvalConfig) -> dict:
    """The argument of ``perception.backends.make_backends``: ``{"geometry": spec,
    "segmentation": spec}``; both "oracle" under ``perception.oracle``, a simulated backend with
    the ``perception.simulated`` rates as its options, a real backend by its name."""
    per = cfg.perception
    if per.oracle:
        return {"geometry": "oracle", "segmentation": "oracle"}
    rates = dataclasses.asdict(simulated_perception_config(cfg))
    return {role: ({"name": "simulated", **rates} if name == "simulated" else name)
            for role, name in (("geometry", per.geometry), ("segmentation", per.segmentation))}


def load_ablations(path: str | Path | None = None) -> dict[str, list[str]]:
    """The named override lists of an ablation file (default ``configs/ablations.yaml``), in order.

    Each list is validated against ``EvalConfig``.

    Raises:
      ConfigError: the file is not a mapping of names to lists of strings, or an ablation's
        override is bad (the message names the ablation).
    """
    path = Path(path) if path is not None else CONFIG_DIR / "ablations.yaml"
    raw = _read_yaml(path)
    out = {}
    for name, overrides in raw.items():
        if overrides is None:
            overrides = []
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise ConfigError(f"ablation {name!r} in {path}: expected a list of 'key=value' "
                              f"strings, got {overrides!r}")
        try:
            apply_overrides(EvalConfig(), overrides)
        except ConfigError as e:
            raise ConfigError(f"ablation {name!r} in {path}: {e}") from None
        out[str(name)] = list(overrides)
    return out
