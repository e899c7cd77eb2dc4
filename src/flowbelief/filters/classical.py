"""Classical filters (UKF, particle filter, constant-velocity Kalman) behind the estimator
contract.

The model-based ones need no training: ``flowbelief train --model ukf`` (or ``pf``) records
the vehicle model (read from the dataset's metadata), the task and the filter's options in
the run directory. The model-free ``cv-kalman`` fits its few parameters on the training
trajectories when it is built (``fitted``). ``evaluate`` scores all of them like any learned
model.
"""

from __future__ import annotations

from torch import nn
from torch.distributions import Distribution

from flowbelief.config import ConfigError, ModelSpec
from flowbelief.data.hdf5 import TrajectoryDataset
from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.vehicle.simulator import VehicleConfig

__all__ = ["ClassicalEstimator", "classical", "fitted"]


class ClassicalEstimator(nn.Module):
    """Wrap a model-based filter (``predict(batch)``, ``config()``, ``from_config``) as an
    estimator module with no trainable parameters."""

    exact_log_prob = True

    def __init__(self, kind: str, filter: object) -> None:  # noqa: A002 - the concept
        super().__init__()
        self.kind = kind
        self.filter = filter

    def predict(self, batch: Batch) -> Distribution:
        return self.filter.predict(batch)

    def checkpoint(self) -> dict:
        return {"format": "flowbelief-model", "kind": self.kind, "version": 1,
                "config": self.filter.config()}

    def summary(self) -> dict:
        """The training summary: nothing trained, plus what a fitted filter reports."""
        extra = self.filter.summary() if hasattr(self.filter, "summary") else {}
        return {"iterations": 0, "trained": False, "parameters": 0, **extra}


def classical(kind: str, cls: type) -> tuple:
    """The ``(build, load_checkpoint)`` pair that registers filter class ``cls``."""

    def build(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None, dataset: TrajectoryDataset | None = None
              ) -> ClassicalEstimator:
        if vehicle is None:
            raise ConfigError(f"model.kind = {kind!r} needs the true vehicle model, but the "
                              "dataset does not record one (not simulated by flowbelief); "
                              "cv-kalman is the classical baseline for any data")
        try:
            return ClassicalEstimator(kind, cls(VehicleConfig.from_dict(vehicle),
                                                data.config, **spec.options))
        except TypeError as error:
            raise ConfigError(f"model.options for {kind}: {error}") from None

    def load_checkpoint(data: dict) -> ClassicalEstimator:
        return ClassicalEstimator(kind, cls.from_config(data["config"]))

    return build, load_checkpoint


def fitted(kind: str, cls: type) -> tuple:
    """The ``(build, load_checkpoint)`` pair of a filter fitted on the training data:
    ``cls.fit(dataset, task_data, **options)``, saved by ``config()``, rebuilt by
    ``from_config``."""

    def build(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None, dataset: TrajectoryDataset | None = None
              ) -> ClassicalEstimator:
        if dataset is None:
            raise ConfigError(f"model.kind = {kind!r} is fitted on the training trajectories "
                              "in memory; build it with the dataset (streamed training data, "
                              "data.streaming = true, cannot fit it)")
        try:
            return ClassicalEstimator(kind, cls.fit(dataset, data, **spec.options))
        except TypeError as error:
            raise ConfigError(f"model.options for {kind}: {error}") from None
        except ValueError as error:
            raise ConfigError(f"model.kind = {kind!r}: {error}") from None

    def load_checkpoint(data: dict) -> ClassicalEstimator:
        return ClassicalEstimator(kind, cls.from_config(data["config"]))

    return build, load_checkpoint
