"""Finding a system by name or file, making it with its parameters, and recording it.

A system is named by one of:

- a shipped system's name (``pendulum``, ``bearing-only``, ``linear-gaussian``,
  ``linear-controlled``, ``localization``);
- an installed plugin's name, under the entry-point group ``flowbelief.systems`` (a
  package declares ``[project.entry-points."flowbelief.systems"] my-robot =
  "my_package.module:MyRobot"``);
- ``PATH.py:CLASS``, a class in a Python file (imported by its path, also in worker
  processes, so it needs no package and does not have to pickle).

Every file and run records the system as ``{"source", "class", "parameters"}`` (plus the
file's SHA-256 for a file, and the system's own ``fingerprints()`` of what else it reads,
such as a map), so ``from_record`` makes the same system again, and warns where a file it
reads has changed since.
"""

from __future__ import annotations

__all__ = ["ENTRY_POINT_GROUP", "SHIPPED", "fingerprints", "from_record", "make_system",
           "names", "record", "resolve_class"]

import dataclasses
import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
import warnings
from pathlib import Path

from flowbelief.schema import ConfigError, from_dict
from flowbelief.systems.checks import CheckedSystem, SystemModelError

ENTRY_POINT_GROUP = "flowbelief.systems"
SHIPPED = {
    "pendulum": "flowbelief.systems.pendulum:Pendulum",
    "bearing-only": "flowbelief.systems.bearing:BearingOnly",
    "linear-gaussian": "flowbelief.systems.linear:LinearGaussian",
    "linear-controlled": "flowbelief.systems.linear:ControlledLinear",
    "localization": "flowbelief.systems.localization:Localization",
}


def names() -> tuple[str, ...]:
    """The shipped systems' names and the installed plugins'."""
    plugins = tuple(e.name for e in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))
    return tuple(SHIPPED) + tuple(sorted(set(plugins) - set(SHIPPED)))


def _file_module(path: Path) -> object:
    """The module of the Python file ``path``, imported once per process under a name made
    from its resolved path (so dataclasses and type hints resolve)."""
    resolved = path.resolve()
    name = "flowbelief_system_" + hashlib.sha256(str(resolved).encode()).hexdigest()[:16]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, resolved)
    if spec is None or spec.loader is None:
        raise SystemModelError(f"{path}: not a Python file that can be imported")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as error:
        del sys.modules[name]
        raise SystemModelError(f"{path} failed to import: {type(error).__name__}: "
                               f"{error}") from error
    return module


def resolve_class(source: str) -> type:
    """The system class ``source`` names (see the module docstring).

    Raises:
        SystemModelError: an unknown name, a missing file or class, a file that fails to
            import, or a name that is not a class.
    """
    if not isinstance(source, str) or not source.strip():
        raise SystemModelError(f"a system is named by a name or PATH.py:CLASS, got {source!r}")
    path_text, sep, attribute = source.rpartition(":")
    if sep and path_text.endswith(".py"):
        path = Path(path_text)
        if not path.is_file():
            raise SystemModelError(f"{path}: no such file (--system {source})")
        module = _file_module(path)
        where = str(path)
    else:
        if source in SHIPPED:
            target = SHIPPED[source]
        else:
            found = [e for e in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
                     if e.name == source]
            if not found:
                raise SystemModelError(f"unknown system {source!r}; expected one of "
                                       f"{names()} or PATH.py:CLASS")
            target = found[0].value
        module_name, _, attribute = target.partition(":")
        module = importlib.import_module(module_name)
        where = module_name
    cls = getattr(module, attribute, None)
    if cls is None:
        raise SystemModelError(f"{where} has no {attribute!r} (--system {source})")
    if not isinstance(cls, type) or not dataclasses.is_dataclass(cls):
        raise SystemModelError(f"{where}:{attribute} must be a dataclass (its fields are the "
                               "system's parameters)")
    return cls


def make_system(source: str, parameters: dict | None = None) -> CheckedSystem:
    """The system ``source`` with ``parameters`` (``--set system.KEY=VALUE``) over its
    defaults, checked.

    Raises:
        SystemModelError: see ``resolve_class``; ``ConfigError``: an unknown parameter or
            one of the wrong type (named ``system.KEY``).
    """
    cls = resolve_class(source)
    try:
        system = from_dict(cls, dict(parameters or {}), "system")
    except ConfigError:
        raise
    except (TypeError, ValueError) as error:
        raise ConfigError(f"system parameters of {cls.__name__}: {error}") from error
    return CheckedSystem(system)


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def record(source: str, system: CheckedSystem) -> dict:
    """Plain data naming ``system`` (made from ``source``), that ``from_record`` reads."""
    path_text, sep, attribute = source.rpartition(":")
    entry: dict = {"class": type(system.system).__name__,
                   "parameters": system.parameters()}
    if sep and path_text.endswith(".py"):
        path = Path(path_text).resolve()
        entry["source"] = f"{path}:{attribute}"
        entry["sha256"] = _file_hash(path)
    else:
        entry["source"] = source
    given = fingerprints(system)
    if given:
        entry["fingerprints"] = given
    return entry


def fingerprints(system: CheckedSystem) -> dict[str, str]:
    """The content hashes of what the system reads besides its parameters (its optional
    ``fingerprints() -> {name: sha256}``: a map file, say), checked to be strings."""
    method = getattr(system.system, "fingerprints", None)
    if not callable(method):
        return {}
    given = method()
    if not isinstance(given, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                              for k, v in given.items()):
        raise SystemModelError(f"{system.name}.fingerprints() must return a dict of str to "
                               f"str, got {given!r}")
    return dict(given)


def from_record(entry: dict) -> CheckedSystem:
    """The system a file or a run recorded (``record``).

    A file whose contents changed since is used with a warning (the filters then model
    what the file says now).

    Raises:
        SystemModelError: the record is incomplete, or its source cannot be found.
    """
    if not isinstance(entry, dict) or "source" not in entry:
        raise SystemModelError(f"not a system record: {entry!r}")
    source = entry["source"]
    path_text, sep, _ = source.rpartition(":")
    if sep and path_text.endswith(".py") and "sha256" in entry:
        path = Path(path_text)
        if path.is_file() and _file_hash(path) != entry["sha256"]:
            warnings.warn(f"{path} changed since the data was made; using it as it is now",
                          stacklevel=2)
    system = make_system(source, entry.get("parameters", {}))
    recorded = entry.get("fingerprints", {})
    if recorded:
        now = fingerprints(system)
        changed = sorted(k for k, v in recorded.items() if now.get(k) != v)
        if changed:
            warnings.warn(f"{system.name}: {', '.join(changed)} changed since the data was "
                          "made; using what it is now", stacklevel=2)
    return system
