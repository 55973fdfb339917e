"""Configs: defaults, composition, overrides and their errors, presets, ablations."""

import dataclasses
import math

import pytest
import yaml

from eval.run.config import (CONFIG_DIR, ConfigError, EvalConfig, apply_overrides, backend_specs,
                         config_to_dict, load_ablations, load_config, planner_params, protocol_of,
                         simulated_perception_config)
from eval.world.protocol import PRESETS
from mvpnav_jax import PlannerParams
from perception.backends import SimulatedPerceptionConfig


def _write(path, text):
    path.write_text(text)
    return path


def _leaf_keys(tree, prefix=""):
    out = set()
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else k
        out |= _leaf_keys(v, key) if isinstance(v, dict) else {key}
    return out


def test_default_yaml_equals_builtin_defaults_and_writes_every_key():
    assert load_config(CONFIG_DIR / "default.yaml") == load_config() == EvalConfig()
    written = yaml.safe_load((CONFIG_DIR / "default.yaml").read_text())
    assert _leaf_keys(written) == _leaf_keys(config_to_dict(EvalConfig()))


def test_sections_mirror_their_dataclasses():
    cfg = EvalConfig()
    planner_keys = set(config_to_dict(cfg.planner))
    expected = {f.name for f in dataclasses.fields(PlannerParams)} - {"turn_angle", "forward_step",
                                                                      "sigma_theta"}
    assert planner_keys == expected | {"sigma_theta_deg"}
    assert cfg.planner.sigma_theta_deg == 30.0
    sim = config_to_dict(cfg.perception.simulated)
    assert set(sim) == {f.name for f in dataclasses.fields(SimulatedPerceptionConfig)}
    assert simulated_perception_config(cfg) == SimulatedPerceptionConfig()


@pytest.mark.parametrize("override, attr, expected", [
    ("run.batch_size=16", ("run", "batch_size"), 16),
    ("run.batch_size=4.0", ("run", "batch_size"), 4),
    ("planner.k_obstacle=2", ("planner", "k_obstacle"), 2.0),
    ("planner.sigma_min=1e-2", ("planner", "sigma_min"), 0.01),
    ("agent.llm_rating=false", ("agent", "llm_rating"), False),
    ("run.asset_db=/data/db.json", ("run", "asset_db"), "/data/db.json"),
    ("run.asset_db=null", ("run", "asset_db"), None),
    ("protocol.max_steps=250", ("protocol", "max_steps"), 250),
    ("perception.simulated.scale_range=[0.8, 1.25]", ("perception", "simulated", "scale_range"),
     (0.8, 1.25)),
    ("reasoning.chat.model=qwen2.5:0.5b", ("reasoning", "chat", "model"), "qwen2.5:0.5b"),
])
def test_good_overrides_are_coerced_to_the_declared_type(override, attr, expected):
    cfg = load_config(overrides=[override])
    value = cfg
    for a in attr:
        value = getattr(value, a)
    assert value == expected and type(value) is type(expected)


@pytest.mark.parametrize("override, expected_type", [
    ("run.batch_size=2.5", "int"),
    ("run.batch_size=true", "int"),
    ("run.batch_size=eight", "int"),
    ("planner.k_obstacle=fast", "float"),
    ("planner.k_obstacle=true", "float"),
    ("agent.llm_rating=1", "bool"),
    ("agent.llm_rating=yes please", "bool"),
    ("run.out=5", "str"),
    ("run.asset_db=[1]", "str or null"),
    ("perception.simulated.scale_range=[1, 2, 3]", "a list of 2 numbers"),
    ("perception.simulated.scale_range=0.5", "a list of 2 numbers"),
])
def test_wrong_types_name_key_value_and_expected_type(override, expected_type):
    key, _, value = override.partition("=")
    with pytest.raises(ConfigError) as e:
        load_config(overrides=[override])
    msg = str(e.value)
    assert key in msg and f"expected {expected_type}" in msg
    assert repr(yaml.safe_load(value)) in msg


@pytest.mark.parametrize("override, fragment", [
    ("run.batch_size=0", "run.batch_size = 0: must be >= 1"),
    ("run.episodes=-3", "run.episodes = -3: must be >= 1"),
    ("reasoning.judge_accuracy=1.5", "reasoning.judge_accuracy = 1.5: must be in [0, 1]"),
    ("perception.iou_threshold=-0.1", "perception.iou_threshold"),
    ("protocol.name=objectnav2099", "habitat, mvpnav_release"),
    ("reasoning.backend=gpt5", "cooccurrence, embedding, uniform, chat"),
    ("perception.geometry=grounded_sam", "perception.geometry"),
    ("perception.simulated.miss_rate=2.0", "perception.simulated"),
    ("planner.sigma_theta_deg=0", "planner.sigma_theta_deg"),
    ("protocol.min_geodesic=40", "protocol.max_geodesic"),
])
def test_out_of_range_values_are_rejected(override, fragment):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=[override])
    assert fragment in str(e.value)


def test_unknown_override_key_names_it_and_suggests():
    with pytest.raises(ConfigError) as e:
        load_config(overrides=["run.batch_sise=4"])
    msg = str(e.value)
    assert "'run.batch_sise'" in msg and "did you mean 'run.batch_size'" in msg
    assert "checkpoint_every" in msg  # the section's known keys
    with pytest.raises(ConfigError, match="'rum'.*known sections: protocol, planner"):
        load_config(overrides=["rum.seed=1"])
    with pytest.raises(ConfigError, match="'perception.simulated.mis_rate'.*miss_rate"):
        load_config(overrides=["perception.simulated.mis_rate=0.1"])


def test_malformed_and_structural_overrides():
    for bad in ("run.batch_size", "=3", "run..seed=1"):
        with pytest.raises(ConfigError, match="malformed override") as e:
            load_config(overrides=[bad])
        assert repr(bad) in str(e.value)
    with pytest.raises(ConfigError, match="'perception' is a section"):
        load_config(overrides=["perception=3"])
    with pytest.raises(ConfigError, match="'run.seed' is a value"):
        load_config(overrides=["run.seed.low=3"])
    with pytest.raises(ConfigError, match="sequence of 'key=value' strings"):
        load_config(overrides="run.seed=3")


def test_unknown_key_in_file_names_key_and_file(tmp_path):
    path = _write(tmp_path / "bad.yaml", "run:\n  episodes: 5\nagent:\n  scan_turnz: 3\n")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    msg = str(e.value)
    assert "'agent.scan_turnz'" in msg and str(path) in msg and "agent.scan_turns" in msg


def test_unknown_key_in_a_defaults_file_names_that_file(tmp_path):
    base = _write(tmp_path / "base.yaml", "planner:\n  k_obstcle: 2.0\n")
    child = _write(tmp_path / "child.yaml", "defaults: [base.yaml]\nrun: {seed: 1}\n")
    with pytest.raises(ConfigError) as e:
        load_config(child)
    assert "'planner.k_obstcle'" in str(e.value) and str(base) in str(e.value)


def test_wrong_type_in_file_names_file(tmp_path):
    path = _write(tmp_path / "t.yaml", "run:\n  batch_size: many\n")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    msg = str(e.value)
    assert "run.batch_size" in msg and "'many'" in msg and str(path) in msg


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = _write(tmp_path / "broken.yaml", "run:\n  seed: 1\n  out: [runs\nagent: {}\n")
    with pytest.raises(ConfigError) as e:
        load_config(path)
    msg = str(e.value)
    assert str(path) in msg and "YAML syntax error" in msg and "line " in msg


def test_missing_files_are_named(tmp_path):
    with pytest.raises(ConfigError, match="nowhere.yaml"):
        load_config(tmp_path / "nowhere.yaml")
    child = _write(tmp_path / "child.yaml", "defaults: [absent_base.yaml]\n")
    with pytest.raises(ConfigError, match="absent_base.yaml"):
        load_config(child)


def test_defaults_compose_in_order_with_deep_merge(tmp_path):
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "sub" / "base.yaml",
           "run: {episodes: 7, seed: 3}\n"
           "perception:\n  simulated: {miss_rate: 0.3, drop_rate: 0.0}\n")
    _write(tmp_path / "sub" / "second.yaml", "run: {episodes: 9}\n")
    child = _write(tmp_path / "sub" / "child.yaml",
                   "defaults: [base.yaml, second.yaml]\n"
                   "perception:\n  simulated: {miss_rate: 0.5}\n")
    cfg = load_config(child, overrides=["run.seed=11"])
    assert cfg.run.episodes == 9  # second default over the first
    assert cfg.run.seed == 11  # override over the files
    assert cfg.perception.simulated.miss_rate == 0.5  # the file over its defaults
    assert cfg.perception.simulated.drop_rate == 0.0  # kept from base by the deep merge
    assert cfg.run.batch_size == EvalConfig().run.batch_size  # untouched keys keep the defaults


def test_empty_section_keeps_the_defaults_and_null_replaces_a_value(tmp_path):
    _write(tmp_path / "base.yaml", "run: {asset_db: /db.json, seed: 4}\n")
    child = _write(tmp_path / "child.yaml", "defaults: [base.yaml]\nagent:\nrun:\n"
                                            "  asset_db: null\n")
    cfg = load_config(child)
    assert cfg.run.asset_db is None and cfg.run.seed == 4 and cfg.agent == EvalConfig().agent


def test_defaults_cycle_is_an_error(tmp_path):
    _write(tmp_path / "a.yaml", "defaults: [b.yaml]\n")
    _write(tmp_path / "b.yaml", "defaults: [a.yaml]\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")


def test_release_and_oracle_configs():
    release = load_config(CONFIG_DIR / "mvpnav_release.yaml")
    assert protocol_of(release) == PRESETS["mvpnav_release"]
    assert protocol_of(release).success_distance == 1.0
    assert release.perception == EvalConfig().perception
    oracle = load_config(CONFIG_DIR / "oracle.yaml")
    assert oracle.perception.oracle and oracle.reasoning.judge_accuracy == 1.0
    assert protocol_of(oracle) == PRESETS["habitat"]
    assert simulated_perception_config(oracle) == SimulatedPerceptionConfig.oracle()
    assert backend_specs(oracle) == {"geometry": "oracle", "segmentation": "oracle"}


def test_backend_specs_carry_the_simulated_rates():
    specs = backend_specs(load_config(overrides=["perception.simulated.miss_rate=0.25",
                                                 "perception.segmentation=grounded_sam"]))
    assert specs["geometry"]["name"] == "simulated" and specs["geometry"]["miss_rate"] == 0.25
    assert specs["segmentation"] == "grounded_sam"


def test_protocol_overrides_replace_preset_fields():
    cfg = load_config(overrides=["protocol.name=mvpnav_release", "protocol.max_steps=300"])
    p = protocol_of(cfg)
    assert p.max_steps == 300 and p.turn_angle_deg == 10.0 and p.name == "mvpnav_release"


@pytest.mark.parametrize("where", ["file", "override"])
def test_api_key_is_rejected(tmp_path, where):
    if where == "file":
        path = _write(tmp_path / "k.yaml", "reasoning:\n  chat:\n    api_key: sk-secret\n")
        args = dict(path=path)
    else:
        args = dict(overrides=["reasoning.chat.api_key=sk-secret"])
    with pytest.raises(ConfigError) as e:
        load_config(**args)
    msg = str(e.value)
    assert "reasoning.chat.api_key" in msg and "never hold an API key" in msg
    assert "api_key_env" in msg and "sk-secret" not in msg


def test_api_key_env_must_be_a_variable_name():
    assert load_config(overrides=["reasoning.chat.api_key_env=MY_KEY"]).reasoning.chat.api_key_env \
        == "MY_KEY"
    with pytest.raises(ConfigError, match="api_key_env") as e:
        load_config(overrides=["reasoning.chat.api_key_env=sk-abc123-xyz"])
    assert "sk-abc123-xyz" not in str(e.value)  # a key pasted in the wrong place is not echoed


def test_round_trip_through_yaml(tmp_path):
    cfg = load_config(CONFIG_DIR / "mvpnav_release.yaml", overrides=[
        "perception.simulated.scale_range=[0.7, 1.5]", "run.asset_db=/x/db.json",
        "planner.sigma_theta_deg=12.5", "protocol.max_steps=320", "agent.llm_rating=false",
        "reasoning.chat.cache_path=cache.jsonl"])
    d = config_to_dict(cfg)
    path = _write(tmp_path / "dump.yaml", yaml.safe_dump(d))
    assert load_config(path) == cfg
    assert d["perception"]["simulated"]["scale_range"] == [0.7, 1.5]  # plain list, not a tuple


def test_planner_params_use_protocol_and_radians():
    release = planner_params(load_config(CONFIG_DIR / "mvpnav_release.yaml"))
    assert release.turn_angle == pytest.approx(math.radians(10.0))
    assert release.forward_step == 0.25
    assert release.sigma_theta == pytest.approx(math.radians(30.0))
    assert planner_params(load_config()).turn_angle == pytest.approx(math.radians(30.0))
    cfg = load_config(overrides=["planner.sigma_theta_deg=45", "protocol.forward_step=0.5",
                                 "planner.k_unknown=0.75"])
    p = planner_params(cfg)
    assert p.sigma_theta == pytest.approx(math.pi / 4) and p.forward_step == 0.5
    assert p.k_unknown == 0.75


def test_ablations_load_in_paper_order_and_validate():
    ablations = load_ablations()
    assert list(ablations) == ["no_sem_reproj", "no_explore_memory", "no_llm_rating", "full",
                               "oracle_perception"]
    assert ablations["full"] == []
    configs = {name: load_config(overrides=ov) for name, ov in ablations.items()}
    assert not configs["no_sem_reproj"].agent.semantic_reprojection
    assert not configs["no_explore_memory"].agent.exploration_memory
    assert not configs["no_llm_rating"].agent.llm_rating
    assert configs["full"] == EvalConfig()
    assert configs["oracle_perception"].perception.oracle


def test_bad_ablation_is_named(tmp_path):
    path = _write(tmp_path / "abl.yaml", "good: [run.seed=2]\nbroken: [agent.llm_ratin=false]\n")
    with pytest.raises(ConfigError) as e:
        load_ablations(path)
    assert "ablation 'broken'" in str(e.value) and "agent.llm_ratin" in str(e.value)
    _write(path, "notalist: agent.llm_rating=false\n")
    with pytest.raises(ConfigError, match="ablation 'notalist'"):
        load_ablations(path)


def test_apply_overrides_keeps_the_input_and_validates():
    base = EvalConfig()
    changed = apply_overrides(base, ["run.seed=5"])
    assert base.run.seed == 0 and changed.run.seed == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        changed.run.seed = 3
