"""Old module paths, kept importable for one release (each warns once when imported).

Before 0.2, flowbelief was one flat package; its modules now live in subpackages (see the
README's module table and ``CHANGELOG.md``). ``import flowbelief.model`` still works: an
import hook serves the module under its new name (the same module object, so attributes
set on one are seen through the other) and emits a ``DeprecationWarning`` naming it.
"""

from __future__ import annotations

__all__ = ["MOVED", "install", "moved_names"]

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from collections.abc import Callable
from types import ModuleType

MOVED: dict[str, str] = {
    "flowbelief.baselines.classical": "flowbelief.filters.classical",
    "flowbelief.baselines.cv_kalman": "flowbelief.filters.cv_kalman",
    "flowbelief.baselines.cvae": "flowbelief.models.cvae",
    "flowbelief.baselines.mdn": "flowbelief.models.mdn",
    "flowbelief.baselines.particle": "flowbelief.filters.particle",
    "flowbelief.baselines.ukf": "flowbelief.filters.ukf",
    "flowbelief.conditioners": "flowbelief.models.conditioners",
    "flowbelief.datasets": "flowbelief.data.hdf5",
    "flowbelief.dynamics": "flowbelief.vehicle.simulator",
    "flowbelief.distributed": "flowbelief.runs.distributed",
    "flowbelief.estimators": "flowbelief.runs.estimator",
    "flowbelief.flows": "flowbelief.models.flows",
    "flowbelief.fused": "flowbelief.models.fused",
    "flowbelief.importers": "flowbelief.data.importers",
    "flowbelief.metrics": "flowbelief.evaluation.metrics",
    "flowbelief.model": "flowbelief.models.base",
    "flowbelief.native": "flowbelief.models.native",
    "flowbelief.pipeline": "flowbelief.runs.pipeline",
    "flowbelief.plots": "flowbelief.evaluation.plots",
    "flowbelief.streaming": "flowbelief.data.blocks",
    "flowbelief.tables": "flowbelief.data.tables",
    "flowbelief.training": "flowbelief.runs.training",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old names of ``MOVED`` and loads them as their new modules."""

    def __init__(self) -> None:
        self.specs: dict[str, importlib.machinery.ModuleSpec] = {}

    def find_spec(self, fullname: str, path: object = None, target: object = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        """The module under its new name (imported now), after a deprecation warning."""
        new = MOVED[spec.name]
        module = importlib.import_module(new)
        self.specs[new] = module.__spec__
        warnings.warn(f"{spec.name} is deprecated and will be removed in flowbelief 0.3; "
                      f"import {new}", DeprecationWarning, stacklevel=2)
        return module

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run; the import system set the old name's spec, so give the module
        its own back."""
        module.__spec__ = self.specs[module.__name__]


def install() -> None:
    """Put the alias finder in front of ``sys.meta_path`` (once)."""
    if not any(isinstance(finder, _Alias) for finder in sys.meta_path):
        sys.meta_path.insert(0, _Alias())


def moved_names(module: str, names: dict[str, str]) -> Callable[[str], object]:
    """A module ``__getattr__`` serving names that moved out of ``module``.

    Args:
        module: the module's ``__name__``.
        names: ``old name -> "new.module"`` (the same name there) or
            ``"new.module:new_name"``.
    """

    def __getattr__(name: str) -> object:
        if name not in names:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        where, _, new = names[name].partition(":")
        new = new or name
        warnings.warn(f"{module}.{name} is deprecated and will be removed in flowbelief 0.3; "
                      f"use {where}.{new}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(where), new)

    return __getattr__
