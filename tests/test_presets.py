"""Presets: every one is a valid run configuration; the CLI lists, applies and refuses them."""

from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import RunConfig, load_config
from flowbelief.data import hdf5 as datasets
from flowbelief.data.inputs import InputConfig
from flowbelief.presets import preset, presets
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

NAMES = ("history-best", "known-time-best", "filter-best", "temporal-best", "trajectory-best",
         "full-state-best", "localization-best")


def test_every_preset_is_a_valid_configuration():
    assert tuple(presets()) == NAMES
    for name in NAMES:
        config = RunConfig.from_dict(preset(name))
        assert config.task.kind == {"temporal-best": "temporal", "filter-best": "filter",
                                    "trajectory-best": "trajectory",
                                    "full-state-best": "filter",
                                    "localization-best": "filter"}.get(name, "history")
        assert config.task.known_time == (name == "known-time-best")
        # the pedestrian preset sees the steps alone (scenes differ in coordinate frames)
        assert config.model.inputs == InputConfig(absolute=name != "trajectory-best")
        assert presets()[name]["description"]


def test_list_presets_needs_no_other_option():
    result = CliRunner().invoke(main, ["train", "--list-presets"])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(NAMES)


def test_unknown_preset_is_named(tmp_path):
    result = CliRunner().invoke(main, ["train", "--preset", "history-bets", "--data",
                                       str(tmp_path / "x.h5"), "--out", str(tmp_path / "r")])
    assert result.exit_code != 0
    assert "unknown preset 'history-bets'" in result.output and "history-best" in \
        result.output
    assert not (tmp_path / "r").exists()


def test_preset_applies_and_flags_override(tmp_path):
    data = tmp_path / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=2), data)
    run = tmp_path / "run"
    result = CliRunner().invoke(main, [
        "train", "--preset", "filter-best", "--data", str(data), "--iterations", "3",
        "--set", "train.eval_every=3", "--set", "train.batch_size=64", "--out", str(run),
        "-q"])
    assert result.exit_code == 0, result.output
    config = load_config(run / "config.toml")
    assert config.task.kind == "filter" and config.train.iterations == 3
    assert config.model.flow.transforms == 10 and config.model.conditioner.hidden == 16
    assert config.train.schedule == "cosine" and config.train.batch_size == 64


def test_reproduce_shows_the_presets_at_a_short_budget():
    """The quick profile's best runs are the presets' models and tasks, trained shorter."""
    from flowbelief.experiments.profiles import load_profile

    quick = load_profile("quick")
    for name in ("history-best", "known-time-best", "filter-best"):
        values = preset(name)
        run = quick.run(name).config
        assert run["task"] == values["task"] and run["model"].items() <= values["model"].items()
        assert run["train"]["iterations"] < values["train"]["iterations"]


def test_inputs_flag_chooses_the_published_view(tmp_path):
    data = tmp_path / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=2), data)
    for choice, expected in (("published", InputConfig.published()),
                             ("derived", InputConfig())):
        run = tmp_path / choice
        result = CliRunner().invoke(main, [
            "train", "--data", str(data), "--conditioner", "gru", "--inputs", choice,
            "--iterations", "2", "--batch-size", "32", "--set", "train.eval_every=2",
            "--out", str(run), "-q"])
        assert result.exit_code == 0, result.output
        assert load_config(run / "config.toml").model.inputs == expected
    bad = CliRunner().invoke(main, ["train", "--data", str(data), "--inputs", "raw",
                                    "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0 and "raw" in bad.output
