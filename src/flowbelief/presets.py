"""Named training recipes (``configs/presets.toml``): ``train --preset NAME``.

A preset is a partial run configuration (task, model, training) with a one-line
description; a configuration file, flags and ``--set`` override it.
"""

from __future__ import annotations

__all__ = ["preset", "presets"]

import tomllib
from importlib import resources

from flowbelief.schema import ConfigError


def presets() -> dict[str, dict]:
    """Every preset: ``{name: {"description": str, "config": dict}}``, in file order."""
    text = resources.files("flowbelief").joinpath("configs/presets.toml").read_text()
    return tomllib.loads(text)


def preset(name: str) -> dict:
    """The run configuration values of preset ``name``.

    Raises:
        ConfigError: no preset of that name (the message lists the known ones).
    """
    known = presets()
    if name not in known:
        raise ConfigError(f"unknown preset {name!r}; known presets: {', '.join(known)} "
                          "(flowbelief train --list-presets describes them)")
    return known[name]["config"]
