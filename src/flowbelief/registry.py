"""The estimator kinds: the one table that the configuration, the command line and the run
loader read.

Each kind names, as ``"module:attribute"`` beside its model, how it is built and loaded,
whether it is learned, and the frozen dataclass of its options (``[model.options]``):

- ``build(spec, data, standardizer, vehicle=None, dataset=None)``: a fresh estimator of the
  ``ModelSpec`` ``spec`` for the task data ``data`` (``flowbelief.data.tasks.TaskData``)
  with its ``Standardizer``; model-based filters take the dataset's true vehicle model
  (``vehicle``, its ``VehicleConfig.to_dict()``), fitted ones the training trajectories
  (``dataset``);
- ``load(checkpoint, standardizer=None)``: the estimator saved as ``checkpoint`` (its
  ``checkpoint()``), with the run's standardizer (which a classical filter checks its
  inputs against; a learned model holds its own);
- ``learned``: trained by gradient (``flow``, ``gap-flow``, ``mdn``, ``cvae``), or a
  classical filter (``ukf``, ``pf``: the true vehicle or system model; ``ekf``: a
  system's; ``cv-kalman``, ``cv``: fitted on the training trajectories when built);
- ``circular``: whether its beliefs live on the circle for a target with angles
  (``TaskData.circular``; ``flow`` and ``gap-flow``, and a system's ``ukf``, ``pf`` and
  ``ekf``, which wrap angles): building another kind for such a target is refused (its
  densities would be over the line, not the circle).

The modules are imported when a kind is built, loaded or its options read, so listing the
kinds is cheap (the command line's ``--help``), and a module that fails to import raises
its own error. ``register`` adds a kind.

Example:
    >>> from flowbelief import registry
    >>> registry.names()
    ('flow', 'gap-flow', 'mdn', 'cvae', 'ukf', 'pf', 'ekf', 'cv-kalman', 'cv')
    >>> registry.kind("pf").learned
    False
"""

from __future__ import annotations

__all__ = ["Kind", "Spec", "UnknownKind", "build", "from_checkpoint", "kind", "names", "register"]

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from flowbelief.schema import ConfigError, from_dict

if TYPE_CHECKING:
    from flowbelief.contract import Estimator
    from flowbelief.data.tasks import Standardizer, TaskData
    from flowbelief.data.trajectories import TrajectoryDataset

Builder = Callable[..., "Estimator"]
Loader = Callable[..., "Estimator"]


class Spec(Protocol):
    """What the registry reads of a ``flowbelief.models.base.ModelSpec``."""

    kind: str
    options: dict


class UnknownKind(ValueError):
    """A checkpoint of a kind that is not registered."""


def _resolve(target: object) -> object:
    """``target`` itself, or the attribute a ``"module:attribute"`` string names (its
    module imported now: an import error surfaces as itself)."""
    if not isinstance(target, str):
        return target
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class Kind:
    """One estimator kind.

    Args:
        name: the ``model.kind`` value.
        builder: its build function, or ``"module:function"`` (see the module's docstring).
        loader: its load function, or ``"module:function"``.
        learned: whether it is trained by gradient.
        options: the frozen dataclass of its ``[model.options]``, or ``"module:Class"``
            (None: the options go to the builder unchecked).
        circular: whether it models circular target dimensions (angles) as such.
    """

    name: str
    builder: str | Builder
    loader: str | Loader
    learned: bool = True
    options: str | type | None = None
    circular: bool = False

    def read_options(self, values: dict) -> object:
        """``values`` (a ``[model.options]`` table) as the kind's options dataclass, its
        defaults filled in (``values`` itself for a kind without one).

        Raises:
            ConfigError: an unknown key, a wrong type or an impossible value, named
                (``model.options.KEY``).
        """
        if self.options is None:
            return values
        return from_dict(_resolve(self.options), values, "model.options")

    def build(self, spec: Spec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
              ) -> Estimator:
        """A fresh estimator (see the module's docstring).

        Raises:
            ConfigError: the target has circular dimensions and this kind does not model
                them (``circular``).
        """
        angles = tuple(data.circular)
        if angles and not self.circular:
            raise ConfigError(
                f"model.kind = {self.name!r} has no beliefs on the circle, and the target's "
                f"dimensions {list(angles)} are angles (the data's metadata['angles']); use "
                "model.kind = 'flow' or 'gap-flow'")
        return _resolve(self.builder)(spec, data, standardizer, vehicle, dataset=dataset)

    def load(self, checkpoint: dict, standardizer: Standardizer | None = None) -> Estimator:
        """The estimator saved as ``checkpoint``."""
        return _resolve(self.loader)(checkpoint, standardizer)


# name, build and load ("module:function", beside the model), learned, options ("module:Class")
_KINDS: dict[str, Kind] = {entry.name: entry for entry in (
    Kind("flow",
         "flowbelief.models.base:build_flow",
         "flowbelief.models.base:load_flow",
         True, "flowbelief.models.base:FlowOptions", circular=True),
    Kind("gap-flow",
         "flowbelief.models.gap_flow:build_gap_flow",
         "flowbelief.models.gap_flow:load_gap_flow",
         True, "flowbelief.models.gap_flow:GapFlowOptions", circular=True),
    Kind("mdn",
         "flowbelief.models.mdn:build_mdn",
         "flowbelief.models.mdn:load_mdn",
         True, "flowbelief.models.mdn:MDNOptions"),
    Kind("cvae",
         "flowbelief.models.cvae:build_cvae",
         "flowbelief.models.cvae:load_cvae",
         True, "flowbelief.models.cvae:CVAEOptions"),
    Kind("ukf",
         "flowbelief.filters.ukf:build_ukf",
         "flowbelief.filters.ukf:load_ukf",
         False, "flowbelief.filters.ukf:UKFOptions", circular=True),
    Kind("pf",
         "flowbelief.filters.particle:build_pf",
         "flowbelief.filters.particle:load_pf",
         False, "flowbelief.filters.particle:PFOptions", circular=True),
    Kind("ekf",
         "flowbelief.filters.ekf:build_ekf",
         "flowbelief.filters.ekf:load_ekf",
         False, "flowbelief.filters.ekf:EKFOptions", circular=True),
    Kind("cv-kalman",
         "flowbelief.filters.cv_kalman:build_cv_kalman",
         "flowbelief.filters.cv_kalman:load_cv_kalman",
         False, "flowbelief.filters.cv_kalman:CVKalmanOptions"),
    Kind("cv",
         "flowbelief.filters.constant_velocity:build_cv",
         "flowbelief.filters.constant_velocity:load_cv",
         False, "flowbelief.filters.constant_velocity:CVOptions"),
)}


def register(name: str, build: Builder, load: Loader, learned: bool = True,
             options: type | None = None, circular: bool = False) -> None:
    """Add (or replace) the kind ``name``: ``build(spec, data, standardizer, vehicle,
    dataset=None)``, ``load(checkpoint, standardizer)``, whether it is ``learned``, the
    frozen dataclass of its ``[model.options]`` (None: unchecked), and whether it models
    circular target dimensions (``Kind.circular``)."""
    _KINDS[name] = Kind(name, build, load, learned, options, circular)


def names() -> tuple[str, ...]:
    """Every kind's name, built-in ones first."""
    return tuple(_KINDS)


def kind(name: str) -> Kind:
    """The kind called ``name``.

    Raises:
        ConfigError: no such kind (the known ones are named).
    """
    if name not in _KINDS:
        raise ConfigError(f"model.kind must be one of {names()}, got {name!r}")
    return _KINDS[name]


def build(spec: Spec, data: TaskData, standardizer: Standardizer, vehicle: dict | None = None,
          dataset: TrajectoryDataset | None = None) -> Estimator:
    """A fresh estimator of ``spec.kind`` (see the module's docstring)."""
    return kind(spec.kind).build(spec, data, standardizer, vehicle, dataset)


def from_checkpoint(checkpoint: dict, standardizer: Standardizer | None = None) -> Estimator:
    """Rebuild an estimator from its checkpoint data, dispatching on its ``kind``.

    Raises:
        UnknownKind: no known kind in the checkpoint.
    """
    name = checkpoint.get("kind", "flow") if isinstance(checkpoint, dict) else None
    if name not in _KINDS:
        raise UnknownKind(f"unknown estimator kind {name!r} in checkpoint")
    return _KINDS[name].load(checkpoint, standardizer)
