"""Configuration dataclasses from plain data, with checked keys and types.

``from_dict(cls, values, section)`` builds any (nested) frozen dataclass of flowbelief from
a dict (TOML, JSON), refusing unknown keys and wrong types with a message naming the key.
A dataclass states the ranges of its integer settings in a ``RANGES`` class attribute
(``{name: (low, high)}``; checked here, by key, and by ``check_ranges`` in its
``__post_init__``); every other integer setting must fit in a signed 64-bit integer (what
torch, numpy and HDF5 take).
"""

from __future__ import annotations

__all__ = ["INT64_MAX", "INT64_MIN", "ConfigError", "check_ranges", "dotted", "from_dict"]

import dataclasses
import types
import typing
from collections.abc import Iterator, Mapping

INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)


class ConfigError(ValueError):
    """A configuration that cannot be used, naming the key and the problem."""


def dotted(values: dict, prefix: str = "") -> dict[str, object]:
    """Nested tables as dotted keys: ``{"model": {"kind": "pf"}}`` -> ``{"model.kind": "pf"}``
    (an empty table stays a value)."""
    flat: dict[str, object] = {}
    for key, value in values.items():
        if isinstance(value, dict) and value:
            flat.update(dotted(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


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


def _takes_int(annotation: object) -> bool:
    """Whether ``annotation`` admits integers (``int``, ``int | None``, ``tuple[int, ...]``)."""
    if annotation is int:
        return True
    return any(_takes_int(a) for a in typing.get_args(annotation))


def _ints(value: object) -> Iterator[int]:
    """The integers in a setting's value (itself, or the items of a list)."""
    if isinstance(value, int) and not isinstance(value, bool):
        yield value
    elif isinstance(value, list | tuple):
        for item in value:
            yield from _ints(item)


def _range_error(key: str, value: int, low: int | None, high: int | None) -> str | None:
    """The message for ``value`` outside ``[low, high]`` (None: inside)."""
    if low is not None and value < low:
        return f"{key} must be " + ("non-negative" if low == 0 else f"at least {low:,}") + \
            f", got {value:,}"
    if high is not None and value > high:
        return f"{key} must be at most {high:,}, got {value:,}"
    return None


def check_ranges(config: object, section: str,
                 ranges: Mapping[str, tuple[int | None, int | None]]) -> None:
    """Check each integer field ``name`` of ``config`` against ``ranges[name] = (low,
    high)`` (None: unbounded on that side; a field that is None is not checked).

    Raises:
        ConfigError: naming ``section.name``, the bound and the value.
    """
    for name, (low, high) in ranges.items():
        value = getattr(config, name)
        message = None if value is None else _range_error(f"{section}.{name}", value, low, high)
        if message:
            raise ConfigError(message)


def _check_int_setting(key: str, value: object, annotation: object,
                       bounds: tuple[int | None, int | None] | None) -> None:
    """Hold an integer setting to its stated range (``bounds``), or to 64 bits."""
    if not _takes_int(annotation):
        return
    low, high = bounds if bounds is not None else (INT64_MIN, INT64_MAX)
    for number in _ints(value):
        message = _range_error(key, number, low, high)
        if message:
            raise ConfigError(message + ("" if bounds is not None else " (a 64-bit integer)"))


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
            hint = " (an integer is written in digits, e.g. 100000)" if _takes_int(
                annotation) and isinstance(value, float | str) else ""
            raise ConfigError(f"{key} must be of type {_type_name(annotation)}, got "
                              f"{value!r} ({type(value).__name__}){hint}")
        _check_int_setting(key, value, annotation, getattr(cls, "RANGES", {}).get(name))
        if annotation is float or annotation == (float | None):
            value = float(value) if value is not None else None
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{where}: {error}") from None
