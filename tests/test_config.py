import pytest

from flowbelief.config import ConfigError, RunConfig, load_config, save_config


def test_round_trip(tmp_path):
    config = RunConfig.from_dict({"data": {"path": "x.h5"}, "task": {"kind": "history",
                                  "window": 5}, "model": {"conditioner": {"kind": "gru"},
                                  "flow": {"hidden": [8, 8]}}, "train": {"iterations": 7}})
    path = save_config(config, tmp_path / "c.toml")
    assert load_config(path) == config
    assert config.model.flow.hidden == (8, 8) and config.task.window == 5


@pytest.mark.parametrize("values, message", [
    ({"trian": {}}, "unknown key.*trian"),
    ({"train": {"iterations": "many"}}, "train.iterations must be of type int"),
    ({"train": {"iterations": 0}}, "train.iterations must be at least 1"),
    ({"train": {"lr": -1.0}}, "train.lr"),
    ({"train": {"schedule": "linear"}}, "train.schedule"),
    ({"task": {"kind": "future"}}, "unknown task"),
    ({"model": {"kind": "gp"}}, "model.kind"),
    ({"model": {"conditioner": {"kind": "lstm", "hiden": 3}}}, "hiden"),
    ({"model": {"flow": {"family": "realnvp"}}}, "unknown flow family"),
    ({"model": {"flow": {"hidden": [4, "x"]}}}, "model.flow.hidden"),
    ({"model": {"flow": {"residual_blocks": -1}}}, "residual_blocks"),
    ({"model": {"flow": {"residual_blocks": 2, "hidden": [4, 4]}}}, "one width"),
    ({"data": {"split": [0.5, 0.6, 0.1]}}, "data.split"),
    ({"train": {"seed": True}}, "train.seed must be of type int"),
])
def test_bad_configurations_name_the_key(values, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig.from_dict(values)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\niterations = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_saved_config_lists_only_the_keys_its_model_uses(tmp_path):
    import tomllib

    from flowbelief.config import RunConfig, load_config, save_config

    cases = {
        "lstm-flow": ({"kind": "flow", "conditioner": {"kind": "lstm"}},
                      {"conditioner": {"kind", "embedding", "hidden", "layers"}}),
        "ukf": ({"kind": "ukf"}, {}),
        "step-encoder": ({"kind": "flow", "conditioner": {"kind": "gru", "step_encoder": "ring",
                                                         "ring_size": 36}},
                         {"conditioner": {"kind", "embedding", "hidden", "layers",
                                          "step_encoder", "ring_size"}}),
        "set-on-purpose": ({"kind": "flow", "conditioner": {"kind": "lstm", "d_model": 16,
                                                           "heads": 4}},
                           {"conditioner": {"kind", "embedding", "hidden", "layers",
                                            "d_model", "heads"}}),
    }
    for name, (model, sections) in cases.items():
        config = RunConfig.from_dict({"model": model})
        path = save_config(config, tmp_path / f"{name}.toml")
        written = tomllib.loads(path.read_text())["model"]
        for section, keys in sections.items():
            assert set(written[section]) == keys, (name, written[section])
        if model["kind"] == "ukf":
            assert set(written) == {"kind"}
        else:
            assert "d_model" not in written.get("flow", {}) and "bins" not in written["flow"]
        assert load_config(path) == config  # reads back equal


def test_model_options_keep_their_table_and_are_checked_by_their_kind(tmp_path):
    """``[model.options]`` is written as given (defaults left out) and read back equal; a
    wrong key or type is a ConfigError naming it, before any work."""
    import tomllib

    config = RunConfig.from_dict({"model": {"kind": "pf", "options": {"particles": 64}}})
    path = save_config(config, tmp_path / "pf.toml")
    assert tomllib.loads(path.read_text())["model"]["options"] == {"particles": 64}
    assert load_config(path) == config
    for options, message in [({"particle": 64}, r"unknown key\(s\) in model.options"),
                             ({"particles": 6.4}, "model.options.particles must be of type int")]:
        with pytest.raises(ConfigError, match=message):
            RunConfig.from_dict({"model": {"kind": "pf", "options": options}})


def test_the_model_section_is_the_models_spec():
    """``[model]`` is ``flowbelief.models.base.ModelSpec`` (config composes the layers'
    sections); config and the registry do not import each other both ways."""
    import ast
    import inspect

    from flowbelief import config, registry
    from flowbelief.models.base import ModelSpec

    assert config.ModelSpec is ModelSpec and RunConfig().model == ModelSpec()
    imported = {node.module for node in ast.walk(ast.parse(inspect.getsource(registry)))
                if isinstance(node, ast.ImportFrom)}
    assert not {m for m in imported if m and m.startswith("flowbelief.config")}
