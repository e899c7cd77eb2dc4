"""The estimator kinds: the one list that the configuration, the command line and the run
loader read.

Each kind names its estimator class and how it is made:

- ``learned``: a conditioning network and a head sized from the task data, trained by
  ``flowbelief.runs.training.fit`` (``flow``, ``gap-flow``, ``mdn``, ``cvae``);
- ``model-based``: a classical filter with the true vehicle model from the dataset's
  metadata, nothing to train (``ukf``, ``pf``);
- ``fitted``: a classical filter whose few parameters are fitted on the training
  trajectories when it is built (``cv-kalman``, and ``cv``, constant velocity).

The estimator modules are imported only when a kind is built or loaded, so listing the kinds
is cheap (the command line's options), and an estimator module that fails to import raises
its own error. Other kinds can be added with ``register``.

Example:
    >>> from flowbelief import registry
    >>> registry.names()
    ('flow', 'gap-flow', 'mdn', 'cvae', 'ukf', 'pf', 'cv-kalman', 'cv')
    >>> registry.kind("pf").learned
    False
"""

from __future__ import annotations

__all__ = ["FITTED", "LEARNED", "MODEL_BASED", "Kind", "UnknownKind", "build",
           "from_checkpoint", "kind", "names", "register"]

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from flowbelief.schema import ConfigError

if TYPE_CHECKING:
    from flowbelief.config import ModelSpec
    from flowbelief.contract import Predictor
    from flowbelief.data.tasks import Standardizer, TaskData
    from flowbelief.data.trajectories import TrajectoryDataset


LEARNED, MODEL_BASED, FITTED = "learned", "model-based", "fitted"

Builder = Callable[..., "Predictor"]
Loader = Callable[[dict], "Predictor"]


class UnknownKind(ValueError):
    """A checkpoint of a kind that is not registered."""


@dataclass(frozen=True)
class Kind:
    """One estimator kind.

    Args:
        name: the ``model.kind`` value.
        target: ``"module:Class"``, the estimator class (imported on first use).
        how: ``LEARNED``, ``MODEL_BASED`` or ``FITTED`` (see the module's docstring).
        builder, loader: for kinds added by ``register`` with their own functions.
    """

    name: str
    target: str = ""
    how: str = LEARNED
    builder: Builder | None = None
    loader: Loader | None = None

    @property
    def learned(self) -> bool:
        """Whether the estimator is trained by gradient (has a conditioning network)."""
        return self.how == LEARNED

    def estimator_class(self) -> type:
        """The estimator class (its module imported now; import errors surface as such)."""
        module, _, attribute = self.target.partition(":")
        return getattr(importlib.import_module(module), attribute)

    def build(self, spec: ModelSpec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
              ) -> Predictor:
        """A fresh estimator sized for ``data`` (``dataset``: the training trajectories, for
        fitted kinds; ``vehicle``: the dataset's vehicle model, for model-based ones)."""
        if self.builder is not None:
            return self.builder(spec, data, standardizer, vehicle, dataset=dataset)
        cls = self.estimator_class()
        if self.how == LEARNED:
            from flowbelief.data.inputs import InputConfig, reference_columns
            from flowbelief.models.base import ModelConfig

            sequence = data.config.sequence
            config = ModelConfig(
                data.feature_dim, data.target_dim, data.query_dim, spec.conditioner,
                spec.flow, dict(spec.options),
                inputs=spec.inputs if sequence else InputConfig.published(),
                reference=reference_columns(data.config.target_columns,
                                            data.feature_names[:data.observation_dim])
                if sequence else ())
            return cls(config, standardizer)
        from flowbelief.filters.classical import ClassicalModel

        if self.how == MODEL_BASED:
            from flowbelief.vehicle.simulator import VehicleConfig

            if vehicle is None:
                raise ConfigError(f"model.kind = {self.name!r} needs the true vehicle model, "
                                  "but the dataset does not record one (not simulated by "
                                  "flowbelief); cv-kalman is the classical baseline for any "
                                  "data")
            try:
                return ClassicalModel(self.name, cls(VehicleConfig.from_dict(vehicle),
                                                     data.config, **spec.options))
            except TypeError as error:
                raise ConfigError(f"model.options for {self.name}: {error}") from None
        if dataset is None:
            raise ConfigError(f"model.kind = {self.name!r} is fitted on the training "
                              "trajectories in memory; build it with the dataset (streamed "
                              "training data, data.streaming = true, cannot fit it)")
        try:
            return ClassicalModel(self.name, cls.fit(dataset, data, **spec.options))
        except TypeError as error:
            raise ConfigError(f"model.options for {self.name}: {error}") from None
        except ValueError as error:
            raise ConfigError(f"model.kind = {self.name!r}: {error}") from None

    def load(self, checkpoint: dict) -> Predictor:
        """The estimator saved as ``checkpoint`` (from its ``checkpoint()``)."""
        if self.loader is not None:
            return self.loader(checkpoint)
        cls = self.estimator_class()
        if self.how == LEARNED:
            return cls.from_checkpoint(checkpoint)
        from flowbelief.filters.classical import ClassicalModel

        return ClassicalModel(self.name, cls.from_config(checkpoint["config"]))


_KINDS: dict[str, Kind] = {}


def _add(entry: Kind) -> None:
    _KINDS[entry.name] = entry


def _gap_flow(*args: object, **kwargs: object) -> Predictor:
    """``gap-flow``'s builder: it fits its gap law (``flowbelief.models.gap_flow``)."""
    from flowbelief.models.gap_flow import build_gap_flow

    return build_gap_flow(*args, **kwargs)


_add(Kind("flow", "flowbelief.models.base:BeliefModel", LEARNED))
_add(Kind("gap-flow", "flowbelief.models.gap_flow:GapFlow", LEARNED, builder=_gap_flow))
_add(Kind("mdn", "flowbelief.models.mdn:MixtureDensityNetwork", LEARNED))
_add(Kind("cvae", "flowbelief.models.cvae:ConditionalVAE", LEARNED))
_add(Kind("ukf", "flowbelief.filters.ukf:UKFBaseline", MODEL_BASED))
_add(Kind("pf", "flowbelief.filters.particle:ParticleFilterBaseline", MODEL_BASED))
_add(Kind("cv-kalman", "flowbelief.filters.cv_kalman:CVKalmanBaseline", FITTED))
_add(Kind("cv", "flowbelief.filters.constant_velocity:ConstantVelocityBaseline", FITTED))


def register(name: str, build: Builder, load_checkpoint: Loader, learned: bool = True
             ) -> None:
    """Add (or replace) a kind with its own functions: ``build(spec, task_data,
    standardizer, vehicle, dataset=None)`` and ``load_checkpoint(data)``."""
    _add(Kind(name, how=LEARNED if learned else FITTED, builder=build,
              loader=load_checkpoint))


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


def build(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
          vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
          ) -> Predictor:
    """A fresh estimator of ``spec.kind`` (see ``Kind.build``)."""
    return kind(spec.kind).build(spec, data, standardizer, vehicle, dataset)


def from_checkpoint(checkpoint: dict) -> Predictor:
    """Rebuild an estimator from its checkpoint data, dispatching on its ``kind``.

    Raises:
        UnknownKind: no known kind in the checkpoint.
    """
    name = checkpoint.get("kind", "flow") if isinstance(checkpoint, dict) else None
    if name not in _KINDS:
        raise UnknownKind(f"unknown estimator kind {name!r} in checkpoint")
    return _KINDS[name].load(checkpoint)
