"""Config validation: unknown keys, bad values, presets, method overlays, YAML, diff."""

from __future__ import annotations

import pytest

from s2hwm.config import (
    METHODS,
    PRESETS,
    ConfigError,
    diff,
    from_dict,
    load_yaml,
    make_config,
    parse_set,
    save_yaml,
    to_dict,
)


def test_defaults_build_and_validate():
    cfg = make_config()
    assert cfg.method == "gas_dreamerv3" and cfg.preset == "cpu"
    assert cfg.train.batch_size == 16 and cfg.train.batch_length == 64


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_and_preset_combination_is_valid(method, preset):
    cfg = make_config(method, preset)
    assert cfg.method == method and cfg.preset == preset


def test_presets_and_methods_overlay_defaults():
    assert make_config(preset="cpu").train.train_ratio == 64.0
    assert make_config(preset="paper").train.train_ratio == 512.0
    assert make_config(preset="debug").world_model.deter == 64
    s2 = make_config("s2hwm")
    assert s2.world_model.context and s2.etm.enabled and s2.hierarchy.enabled
    assert make_config("s2hwm_fixed_k").events.fixed_k == 15
    assert make_config("s2hwm_no_etm").etm.omega == 0.0
    assert not make_config("gas_dreamerv3").world_model.context
    v2 = make_config("dreamerv2")
    assert v2.env.obs == "rgb" and v2.world_model.kl_balance == 0.8
    assert not v2.world_model.twohot


def test_overrides_apply_after_method():
    cfg = make_config("dreamerv2", "cpu", {"env": {"obs": "dsa4"}, "seed": 3})
    assert cfg.env.obs == "dsa4" and cfg.seed == 3


def test_unknown_key_names_the_key_and_allowed_fields():
    with pytest.raises(ConfigError, match=r"unknown config key 'train.stepz'.*steps"):
        make_config(overrides={"train": {"stepz": 1}})
    with pytest.raises(ConfigError, match=r"unknown config key 'nosuch'"):
        make_config(overrides={"nosuch": 1})


def test_unknown_preset_and_method():
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config(preset="huge")
    with pytest.raises(ConfigError, match="unknown method"):
        make_config(method="dreamerv9")


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"train": {"steps": "many"}}, "train.steps"),
        ({"train": {"steps": 1.5}}, "train.steps"),
        ({"train": {"train_ratio": True}}, "train.train_ratio"),
        ({"env": {"parallel": "yes"}}, "env.parallel"),
        ({"env": {"obs": "lidar"}}, "env.obs"),
        ({"train": {"precision": "fp8"}}, "train.precision"),
        ({"train": {"batch_size": 0}}, "train.batch_size"),
        ({"etm": {"omega": 1.5}}, "etm.omega"),
        ({"hierarchy": {"worker_entropy_target": 1.0}}, "hierarchy.worker_entropy_target"),
        ({"hierarchy": {"manager_entropy_target": -0.5}}, "hierarchy.manager_entropy_target"),
        ({"train": {"oracle_fraction": 1.5}}, "train.oracle_fraction"),
        ({"train": {"prefill_oracle_eps": -0.1}}, "train.prefill_oracle_eps"),
        ({"actor_critic": {"imag_starts": -1}}, "actor_critic.imag_starts"),
        ({"actor_critic": {"repval": -0.3}}, "actor_critic.repval"),
        ({"hierarchy": {"goal_states": "some"}}, "hierarchy.goal_states"),
        ({"actor_critic": {"gamma": 0.0}}, "actor_critic.gamma"),
        ({"world_model": {"deter": 100, "gru_blocks": 8}}, "world_model.deter"),
        ({"world_model": 5}, "world_model"),
        ({"env": {"kwargs": [1]}}, "env.kwargs"),
    ],
)
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        make_config(overrides=overrides)


def test_ints_are_accepted_for_floats_and_integral_floats_for_ints():
    cfg = make_config(overrides={"train": {"train_ratio": 32, "steps": 1000.0}})
    assert cfg.train.train_ratio == 32.0 and isinstance(cfg.train.train_ratio, float)
    assert cfg.train.steps == 1000 and isinstance(cfg.train.steps, int)


def test_parse_set_nests_keys_and_parses_yaml_values():
    out = parse_set(["world_model.deter=512", "seed=1", "env.parallel=true", "env.name=a:b"])
    assert out == {
        "world_model": {"deter": 512},
        "seed": 1,
        "env": {"parallel": True, "name": "a:b"},
    }
    with pytest.raises(ConfigError, match="key=value"):
        parse_set(["seed"])


def test_yaml_round_trip(tmp_path):
    cfg = make_config("s2hwm", "debug", {"env": {"kwargs": {"size": 5}}, "seed": 4})
    save_yaml(cfg, tmp_path / "c.yaml")
    again = load_yaml(tmp_path / "c.yaml")
    assert diff(cfg, again) == {}
    assert from_dict(to_dict(cfg)) == cfg


def test_yaml_with_unknown_key_is_an_error(tmp_path):
    (tmp_path / "c.yaml").write_text("train:\n  nope: 1\n")
    with pytest.raises(ConfigError, match="train.nope"):
        load_yaml(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("- 1\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_yaml(tmp_path / "d.yaml")


def test_diff_names_changed_keys_with_both_values():
    a = make_config("gas_dreamerv3", "debug")
    b = make_config("gas_dreamerv3", "debug", {"train": {"steps": 5}, "env": {"kwargs": {"x": 1}}})
    assert diff(a, b) == {"train.steps": (a.train.steps, 5), "env.kwargs": ({}, {"x": 1})}
    assert set(diff(make_config("s2hwm"), make_config("gas_dreamerv3"))) >= {
        "method",
        "world_model.context",
        "etm.enabled",
        "hierarchy.enabled",
    }


def test_exponent_without_dot_is_a_float():
    # YAML 1.1 parses "1e-3" as a string; --set world_model.lr=1e-3 must still work.
    cfg = make_config("gas_dreamerv3", "cpu", parse_set(["world_model.lr=1e-3"]))
    assert cfg.world_model.lr == 1e-3
    with pytest.raises(ConfigError, match="world_model.lr"):
        make_config("gas_dreamerv3", "cpu", parse_set(["world_model.lr=fast"]))


def test_merge_overrides_is_nested_and_does_not_modify_inputs():
    from s2hwm.config import merge_overrides

    base = {"env": {"obs": "dsa4", "setting": "single"}, "seed": 0}
    extra = {"env": {"obs": "state"}, "seed": 2}
    merged = merge_overrides(base, extra)
    assert merged == {"env": {"obs": "state", "setting": "single"}, "seed": 2}
    assert base == {"env": {"obs": "dsa4", "setting": "single"}, "seed": 0}


def test_saved_configs_with_a_removed_key_load_at_its_no_op_value_only():
    saved = to_dict(make_config("s2hwm", "debug"))
    saved["world_model"]["coarse_effect"] = 0.0  # a run directory written before the removal
    assert from_dict(saved) == make_config("s2hwm", "debug")
    saved["world_model"]["coarse_effect"] = 1.0
    with pytest.raises(ConfigError, match="coarse_effect.*removed after commit adbc8fd"):
        from_dict(saved)
