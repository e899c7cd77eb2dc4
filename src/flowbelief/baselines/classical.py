"""Classical filters (UKF, particle filter) behind the estimator contract.

They need no training: ``flowbelief train --model ukf`` (or ``pf``) records the vehicle
model (read from the dataset's metadata), the task and the filter's options in the run
directory, and ``evaluate`` scores them like any learned model.
"""

from __future__ import annotations

from torch import nn
from torch.distributions import Distribution

from flowbelief.config import ConfigError, ModelSpec
from flowbelief.dynamics import VehicleConfig
from flowbelief.tasks import Batch, Standardizer, TaskData

__all__ = ["ClassicalEstimator", "classical"]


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


def classical(kind: str, cls: type) -> tuple:
    """The ``(build, load_checkpoint)`` pair that registers filter class ``cls``."""

    def build(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None) -> ClassicalEstimator:
        if vehicle is None:
            raise ConfigError(f"model.kind = {kind!r} needs the true vehicle model, but the "
                              "dataset does not record one (not simulated by flowbelief)")
        try:
            return ClassicalEstimator(kind, cls(VehicleConfig.from_dict(vehicle),
                                                data.config, **spec.options))
        except TypeError as error:
            raise ConfigError(f"model.options for {kind}: {error}") from None

    def load_checkpoint(data: dict) -> ClassicalEstimator:
        return ClassicalEstimator(kind, cls.from_config(data["config"]))

    return build, load_checkpoint
