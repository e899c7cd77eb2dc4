"""Configuration dataclasses from plain data, with checked keys and types.

``from_dict(cls, values, section)`` builds any (nested) frozen dataclass of flowbelief from
a dict (TOML, JSON), refusing unknown keys and wrong types with a message naming the key.
"""

from __future__ import annotations

__all__ = ["ConfigError", "from_dict"]

import dataclasses
import types
import typing


class ConfigError(ValueError):
    """A configuration that cannot be used, naming the key and the problem."""


def _type_ok(value: object, annotation: object) -> bool:
    origin = typing.get_origin(annotation)
    if annotation is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation in (bool, str):
        return isinstance(value, annotation)
    if origin is tuple:
        inner = typing.get_args(annotation)[0]
        return isinstance(value, list | tuple) and all(_type_ok(v, inner) for v in value)
    if annotation is dict or origin is dict:
        return isinstance(value, dict)
    return True


def _type_name(annotation: object) -> str:
    return getattr(annotation, "__name__", str(annotation))


def from_dict(cls: type, values: object, section: str = "") -> object:
    """Build dataclass ``cls`` from ``values``, checking keys and types recursively.

    Raises:
        ConfigError: unknown keys, wrong types or impossible values, naming the key.
    """
    where = section or "the configuration"
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a table, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ConfigError(f"unknown key(s) in {where}: {unknown}; known keys: {sorted(fields)}")
    kwargs = {}
    for name, value in values.items():
        key = f"{section}.{name}" if section else name
        annotation = hints[name]
        if dataclasses.is_dataclass(annotation):
            kwargs[name] = from_dict(annotation, value, key)
            continue
        if not _type_ok(value, annotation):
            raise ConfigError(f"{key} must be of type {_type_name(annotation)}, got "
                              f"{value!r} ({type(value).__name__})")
        if annotation is float or annotation == (float | None):
            value = float(value) if value is not None else None
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{where}: {error}") from None
