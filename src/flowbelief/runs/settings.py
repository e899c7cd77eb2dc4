"""From a preset, a configuration file and overrides to a ``RunConfig``: what
``flowbelief train`` does with its flags, with the same defaults for a Python user.

The layers, each over the one before: a preset (``flowbelief.presets``), a TOML file
(``config.read_values``), ``overrides`` (dotted keys such as ``"train.lr"``), ``target``
(``"x,y"``), ``settings`` (``"KEY=VALUE"`` strings, the value read as TOML, else as text)
and ``horizon`` (``"3"`` points or ``"2.5s"``); then the task's defaults for what none of
them set (the conditioner: ``identity`` for the temporal task, ``lstm`` otherwise).

Example:
    >>> config = run_config("known-time-best", overrides={"data.path": "b.h5"},
    ...                     settings=["train.iterations=10"], horizon="2.5s")
    >>> config.train.iterations, config.task.horizon_seconds, config.model.conditioner.kind
    (10, 2.5, 'lstm')
    >>> run_config(overrides={"task.kind": "temporal"}).model.conditioner.kind
    'identity'
"""

from __future__ import annotations

__all__ = [
    "INPUTS",
    "horizon_key",
    "inputs_table",
    "parse_setting",
    "parse_value",
    "run_config",
    "run_values",
    "set_path",
    "split_names",
]

import copy
import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path

from flowbelief import tasks
from flowbelief.config import RunConfig, merge, read_values
from flowbelief.data.inputs import InputConfig
from flowbelief.presets import preset as preset_values
from flowbelief.schema import ConfigError

INPUTS = ("derived", "published")  # train --inputs: InputConfig() or InputConfig.published()


def run_config(preset: str | None = None, config: str | Path | None = None, *,
               overrides: Mapping[str, object] | None = None, target: str | None = None,
               settings: Iterable[str] = (), horizon: str | None = None) -> RunConfig:
    """The run configuration of these layers (see the module's docstring), checked.

    Raises:
        ConfigError: an unknown preset, a bad file, a malformed setting, or values the
            configuration refuses (the message names the key).
    """
    return RunConfig.from_dict(run_values(preset, config, overrides=overrides, target=target,
                                          settings=settings, horizon=horizon))


def run_values(preset: str | None = None, config: str | Path | None = None, *,
               overrides: Mapping[str, object] | None = None, target: str | None = None,
               settings: Iterable[str] = (), horizon: str | None = None) -> dict:
    """The configuration table of ``run_config``, not yet checked (``RunConfig.from_dict``
    reads it); ``overrides`` whose value is ``None`` are skipped."""
    values: dict = {} if preset is None else preset_values(preset)
    if config is not None:
        values = merge(values, read_values(config))
    flags: dict = {}
    for key, value in (overrides or {}).items():
        if value is not None:
            set_path(flags, key, copy.deepcopy(value))
    if target:
        set_path(flags, "task.target", list(split_names(target, "--target")))
    for item in settings:
        set_path(flags, *parse_setting(item))
    if horizon is not None:
        set_path(flags, *horizon_key(horizon))
    values = merge(values, flags)
    kind = values.get("task", {}).get("kind", "history")
    conditioner_table = values.setdefault("model", {}).setdefault("conditioner", {})
    if kind in tasks.names():  # an unknown kind is refused by RunConfig, naming it
        conditioner_table.setdefault("kind", tasks.kind(kind).default_conditioner)
    return values


def parse_value(text: str) -> object:
    """``text`` as a TOML value (``5``, ``1e-3``, ``true``, ``[1, 2]``, ``"a"``), else as
    the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_setting(item: str) -> tuple[str, object]:
    """``"KEY=VALUE"`` (``--set``) as ``(key, value)``, the value by ``parse_value``."""
    key, sep, text = item.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set takes KEY=VALUE, got {item!r}")
    return key.strip(), parse_value(text.strip())


def set_path(values: dict, dotted: str, value: object) -> None:
    """Set ``values[a][b][c] = value`` for ``dotted = "a.b.c"``, making the tables on the
    way."""
    *parents, last = dotted.split(".")
    node = values
    for key in parents:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {dotted}: {key} is not a table")
    node[last] = value


def horizon_key(text: str) -> tuple[str, object]:
    """``--horizon 3`` (steps) or ``--horizon 2.5s`` (seconds) as a configuration key."""
    text = text.strip()
    try:
        if text.endswith("s"):
            seconds = float(text[:-1])
            if not (math.isfinite(seconds) and seconds > 0):
                raise ValueError
            return "task.horizon_seconds", seconds
        steps = int(text)
        if steps < 1:
            raise ValueError
        return "task.horizon", steps
    except ValueError:
        raise ConfigError(f"--horizon takes a positive number of points (e.g. 3) or "
                          f"of seconds (e.g. 2.5s), got {text!r}") from None


def split_names(text: str | None, option: str) -> tuple[str, ...]:
    """Comma-separated names (``"x, y"``) as a tuple, each stripped; ``()`` for ``None``.

    Raises:
        ConfigError: an empty name (``"x,,y"``), naming ``option``.
    """
    if text is None:
        return ()
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise ConfigError(f"{option} takes comma-separated column names, got {text!r}")
    return names


def inputs_table(name: str) -> dict:
    """``--inputs``: ``derived`` (the default inputs) or ``published`` (the paper's) as a
    ``model.inputs`` table."""
    if name not in INPUTS:
        raise ConfigError(f"model inputs are one of {', '.join(INPUTS)}, got {name!r}")
    return (InputConfig() if name == "derived" else InputConfig.published()).to_dict()
