"""The registry of estimator kinds is the one list config, CLI and loader read."""

import pytest
from click.testing import CliRunner

from flowbelief import registry
from flowbelief.cli import main
from flowbelief.config import ConfigError, ModelSpec


def test_kinds_and_how_they_are_made():
    assert registry.names() == ("flow", "gap-flow", "mdn", "cvae", "ukf", "pf", "cv-kalman",
                                "cv")
    learned = [name for name in registry.names() if registry.kind(name).learned]
    assert learned == ["flow", "gap-flow", "mdn", "cvae"]
    for name in registry.names():
        assert registry.kind(name).estimator_class().__name__  # every target imports


def test_config_and_cli_take_their_choices_from_the_registry():
    with pytest.raises(ConfigError, match="model.kind must be one of .*cv-kalman"):
        ModelSpec(kind="nope")
    text = CliRunner().invoke(main, ["train", "--help"]).output
    assert "flow|gap-flow|mdn|cvae|ukf|pf|cv-kalman|cv" in text.replace("\n", "").replace(" ", "")


def test_an_import_error_surfaces_as_itself(monkeypatch):
    monkeypatch.setitem(registry._KINDS, "broken",
                        registry.Kind("broken", "flowbelief.no_such_module:Model"))
    with pytest.raises(ModuleNotFoundError, match="flowbelief.no_such_module"):
        registry.kind("broken").estimator_class()


def test_unknown_checkpoint_kind():
    with pytest.raises(registry.UnknownKind, match="'nope'"):
        registry.from_checkpoint({"kind": "nope"})
