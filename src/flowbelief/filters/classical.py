"""Classical filters (UKF, particle filter, constant-velocity Kalman) behind the estimator
contract, and how each family is built and loaded.

The model-based ones need no training: ``flowbelief train --model ukf`` (or ``pf``) records
the vehicle model (read from the dataset's metadata), the task and the filter's options in
the run directory (``build_model_based``). The model-free ``cv-kalman`` and ``cv`` fit their
few parameters on the training trajectories when they are built (``build_fitted``). Each
filter's module holds its kind's ``build_*`` and ``load_*`` (``flowbelief.registry``'s
table) on these; ``evaluate`` scores them like any learned model.
"""

from __future__ import annotations

__all__ = ["ClassicalFilter", "ClassicalEstimator", "ModelBasedFilter", "build_fitted",
           "build_model_based", "load_classical"]

import dataclasses
from collections.abc import Callable
from typing import Protocol

import torch
from torch import Tensor, nn
from torch.distributions import Distribution

from flowbelief.belief import Belief
from flowbelief.contract import InputSpec
from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.schema import ConfigError, from_dict
from flowbelief.vehicle.model import VehicleConfig


class ClassicalFilter(Protocol):
    """What a classical filter offers (``from_config(config())`` rebuilds it)."""

    def predict(self, batch: Batch) -> Distribution:
        """Beliefs for a ``Batch``: batch shape ``[B]``, physical units."""
        ...

    def config(self) -> dict:
        """Plain data that the filter class's ``from_config`` rebuilds it from."""
        ...

    def summary(self) -> dict:
        """What it reports in place of a training summary (fitted parameters, or nothing)."""
        ...


class ClassicalEstimator(nn.Module):
    """A classical filter as an ``Untrained`` estimator (``flowbelief.contract``): a module
    with no parameters, saved as its kind and the filter's ``config()``; it computes on the
    CPU.

    Args:
        kind: its kind in ``flowbelief.registry``.
        filter: the filter.
        standardizer: the training data's standardization (the run's
            ``standardizer.json``): the shapes it takes and the range of the contexts it
            accepts.
    """

    exact_log_prob = True
    learned = False

    def __init__(self, kind: str, filter: ClassicalFilter,  # noqa: A002 - the concept
                 standardizer: Standardizer) -> None:
        super().__init__()
        self.kind = kind
        self.filter = filter
        loc, scale = standardizer.context_loc, standardizer.context_scale
        self._spec = InputSpec(len(loc), len(standardizer.query_loc),
                               len(standardizer.target_loc),
                               (torch.as_tensor(loc), torch.as_tensor(scale)))

    @property
    def input_spec(self) -> InputSpec:
        """The shapes it takes and the range of the contexts it accepts."""
        return self._spec

    @property
    def device(self) -> torch.device:
        """The CPU: a classical filter computes in numpy (its beliefs move where asked)."""
        return torch.device("cpu")

    def predict(self, batch: Batch) -> Distribution:
        """The filter's beliefs for ``batch`` (batch ``[B]``, physical units)."""
        return self.filter.predict(batch)

    def belief(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
               single: bool = False, samples: int = 4096, seed: int = 0) -> Belief:
        """The checked ``Belief`` for raw contexts ``[B, T, F]`` (see the contract), on the
        CPU.

        Raises:
            InputError: what ``input_spec.check`` refuses.
        """
        self.input_spec.check(context, lengths, query)
        batch = Batch(context, lengths, query,
                      torch.zeros(context.shape[0], self.input_spec.target_dim))
        with torch.inference_mode():
            dist = self.predict(batch)
        return Belief(dist, single=single, samples=samples, seed=seed)

    def checkpoint(self) -> dict:
        """The kind and the filter's configuration (no weights)."""
        return {"format": "flowbelief-model", "kind": self.kind, "version": 1,
                "config": self.filter.config()}

    def summary(self) -> dict:
        """The training summary: nothing trained, plus what a fitted filter reports."""
        return {"iterations": 0, "trained": False, "parameters": 0, **self.filter.summary()}


class ModelBasedFilter:
    """Config round trip shared by the model-based baselines: ``options()`` lists the
    keyword options; ``config()`` and ``from_config`` serialize and rebuild."""

    name = "baseline"
    vehicle: VehicleConfig
    task: TaskConfig

    def options(self) -> dict:  # pragma: no cover - every baseline defines it
        """The keyword options the filter was made with (saved by ``config()``)."""
        raise NotImplementedError

    def summary(self) -> dict:
        """What the run reports in place of a training summary: nothing for a model-based
        filter."""
        return {}

    def config(self) -> dict:
        """Plain data that ``from_config`` rebuilds this baseline from."""
        return {"baseline": self.name, "vehicle": self.vehicle.to_dict(),
                "task": self.task.to_dict(), "options": self.options()}

    @classmethod
    def from_config(cls, data: dict) -> ModelBasedFilter:
        """Rebuild a baseline from ``config()`` output."""
        if data.get("baseline", cls.name) != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(VehicleConfig.from_dict(data["vehicle"]), TaskConfig.from_dict(data["task"]),
                   **data.get("options", {}))


def build_model_based(kind: str, make: Callable[..., ClassicalFilter], options: type,
                      spec_options: dict, data: TaskData, standardizer: Standardizer,
                      vehicle: dict | None) -> ClassicalEstimator:
    """A model-based filter ``make(vehicle, task, **options)`` of kind ``kind`` with the
    dataset's true vehicle model, its ``[model.options]`` read as the dataclass
    ``options``.

    Raises:
        ConfigError: no vehicle model (data not simulated by flowbelief), or options that
            ``options`` refuses.
    """
    if vehicle is None:
        raise ConfigError(f"model.kind = {kind!r} needs the true vehicle model, but the "
                          "dataset does not record one (not simulated by flowbelief); "
                          "cv-kalman is the classical baseline for any data")
    values = dataclasses.asdict(from_dict(options, spec_options, "model.options"))
    return ClassicalEstimator(kind, make(VehicleConfig.from_dict(vehicle), data.config, **values),
                          standardizer)


def build_fitted(kind: str, fit: Callable[..., ClassicalFilter], options: type,
                 spec_options: dict, data: TaskData, standardizer: Standardizer,
                 dataset: TrajectoryDataset | None) -> ClassicalEstimator:
    """A filter of kind ``kind`` fitted on the training trajectories ``dataset`` (whose task
    data is ``data``): ``fit(dataset, data, **options)``, its ``[model.options]`` read as
    the dataclass ``options``.

    Raises:
        ConfigError: no trajectories in memory, options that ``options`` refuses, or a fit
            that fails (the task or the data does not suit the filter).
    """
    if dataset is None:
        raise ConfigError(f"model.kind = {kind!r} is fitted on the training trajectories in "
                          "memory; build it with the dataset (streamed training data, "
                          "data.streaming = true, cannot fit it)")
    values = dataclasses.asdict(from_dict(options, spec_options, "model.options"))
    try:
        return ClassicalEstimator(kind, fit(dataset, data, **values), standardizer)
    except ValueError as error:
        raise ConfigError(f"model.kind = {kind!r}: {error}") from None


def load_classical(kind: str, from_config: Callable[[dict], ClassicalFilter],
                   checkpoint: dict, standardizer: Standardizer | None) -> ClassicalEstimator:
    """The filter of kind ``kind`` saved as ``checkpoint`` (``ClassicalEstimator.checkpoint``),
    checking its inputs against the run's ``standardizer``.

    Raises:
        ValueError: no standardizer given.
    """
    if standardizer is None:
        raise ValueError(f"a {kind!r} filter loads with its run's standardizer "
                         "(standardizer.json): it checks its inputs against it")
    return ClassicalEstimator(kind, from_config(checkpoint["config"]), standardizer)

