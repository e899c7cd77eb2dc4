"""From a preset, a file and overrides to a RunConfig: the layers' order, the task's
defaults, the parsers' errors, and the same configuration from the command line."""

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import RunConfig
from flowbelief.data.inputs import InputConfig
from flowbelief.runs import settings
from flowbelief.runs.settings import (
    horizon_key,
    inputs_table,
    parse_setting,
    parse_value,
    run_config,
    run_values,
    set_path,
    split_names,
)
from flowbelief.schema import ConfigError


@pytest.mark.parametrize(("task", "conditioner"), [
    ("temporal", "identity"), ("history", "lstm"), ("filter", "lstm"), ("trajectory", "lstm"),
    (None, "lstm"),
])
def test_the_conditioner_defaults_to_the_tasks(task, conditioner):
    config = run_config(overrides={"task.kind": task})
    assert config.model.conditioner.kind == conditioner


def test_a_conditioner_given_is_kept():
    assert run_config(overrides={"task.kind": "temporal", "model.conditioner.kind": "mlp"}
                      ).model.conditioner.kind == "mlp"
    assert run_config("temporal-best").model.conditioner.kind == "identity"
    assert run_config("filter-best").model.conditioner.hidden == 16


def test_each_layer_overrides_the_ones_before(tmp_path):
    file = tmp_path / "c.toml"
    file.write_text("[train]\niterations = 7\nlr = 0.01\nbatch_size = 99\n"
                    "[task]\ntarget = ['x']\n")
    config = run_config("filter-best", file)  # the file over the preset
    assert (config.train.iterations, config.train.lr, config.train.batch_size) == (7, 0.01, 99)
    assert config.model.flow.transforms == 10  # the preset's, not overridden
    config = run_config("filter-best", file, overrides={"train.lr": 0.5, "train.seed": None},
                        target="x, y", settings=["train.lr=0.25", "train.seed=4"])
    assert config.train.lr == 0.25  # settings over overrides
    assert config.train.seed == 4 and config.train.iterations == 7
    assert config.task.target == ("x", "y")  # target over the file
    assert run_config("history-best", horizon="2").task.horizon == 2


def test_none_overrides_are_skipped_and_given_values_are_not_changed():
    table = {"kind": "gru"}
    values = run_values(overrides={"model.conditioner": table, "train.lr": None})
    assert "lr" not in values.get("train", {})
    values["model"]["conditioner"]["kind"] = "rnn"
    assert table == {"kind": "gru"}


def test_the_same_defaults_as_a_default_run_config():
    assert run_config(overrides={"task.kind": "history"}) == RunConfig.from_dict(
        {"task": {"kind": "history"}, "model": {"conditioner": {"kind": "lstm"}}})


@pytest.mark.parametrize(("text", "value"), [
    ("5", 5), ("1e-3", 1e-3), ("true", True), ("[1, 2]", [1, 2]), ('"5"', "5"),
    ("hello", "hello"), ("a b", "a b"),
])
def test_values_are_toml_or_text(text, value):
    assert parse_value(text) == value


def test_settings_and_paths():
    assert parse_setting(" train.lr = 1e-3 ") == ("train.lr", 1e-3)
    for bad in ("train.lr", "=5"):
        with pytest.raises(ConfigError, match="--set takes KEY=VALUE"):
            parse_setting(bad)
    values: dict = {}
    set_path(values, "model.flow.transforms", 3)
    assert values == {"model": {"flow": {"transforms": 3}}}
    with pytest.raises(ConfigError, match=r"--set model.flow.transforms.x: transforms is not "
                                          "a table"):
        set_path(values, "model.flow.transforms.x", 1)
    with pytest.raises(ConfigError, match="not a table"):
        run_config(settings=["train=1", "train.lr=2"])


def test_horizons_in_points_or_seconds():
    assert horizon_key(" 3 ") == ("task.horizon", 3)
    assert horizon_key("2.5s") == ("task.horizon_seconds", 2.5)
    for bad in ("0", "-1", "0s", "infs", "nans", "s", "1.5", "three"):
        with pytest.raises(ConfigError, match=f"--horizon takes .* got '{bad}'"):
            horizon_key(bad)


def test_names_and_inputs():
    assert split_names(None, "--x") == ()
    assert split_names(" a, b ", "--x") == ("a", "b")
    with pytest.raises(ConfigError, match="--target takes comma-separated column names, got "
                                          "'x,,y'"):
        run_config(target="x,,y")
    assert run_values(target="")["model"] == {"conditioner": {"kind": "lstm"}}  # "" skipped
    assert inputs_table("derived") == InputConfig().to_dict()
    assert inputs_table("published") == InputConfig.published().to_dict()
    assert settings.INPUTS == ("derived", "published")
    with pytest.raises(ConfigError, match="model inputs are one of derived, published"):
        inputs_table("raw")


def test_the_command_line_trains_the_config_run_config_makes(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr("flowbelief.runs.pipeline.train_run",
                        lambda config, out, **_: seen.append(config) or {"iterations": 0})
    args = ["train", "--preset", "filter-best", "--data", "b.h5", "--task", "history",
            "--conditioner", "mlp", "--inputs", "published", "--target", "x,y", "--lr", "0.5",
            "--set", "train.eval_every=3", "--out", str(tmp_path / "r")]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert seen == [run_config("filter-best", overrides={
        "data.path": "b.h5", "task.kind": "history", "model.conditioner.kind": "mlp",
        "model.inputs": inputs_table("published"), "train.lr": 0.5}, target="x,y",
        settings=["train.eval_every=3"])]
    result = CliRunner().invoke(main, ["train", "--data", "b.h5", "--task", "temporal",
                                       "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    assert seen[1] == run_config(overrides={"data.path": "b.h5", "task.kind": "temporal"})
    assert seen[1].model.conditioner.kind == "identity"
