"""Classical filters (UKF, particle filter, constant-velocity Kalman) behind the estimator
contract.

The model-based ones need no training: ``flowbelief train --model ukf`` (or ``pf``) records
the vehicle model (read from the dataset's metadata), the task and the filter's options in
the run directory. The model-free ``cv-kalman`` fits its few parameters on the training
trajectories when it is built. ``flowbelief.registry`` builds and loads all of them;
``evaluate`` scores them like any learned model.
"""

from __future__ import annotations

__all__ = ["ClassicalFilter", "ClassicalModel", "ModelBasedBaseline"]

from typing import Protocol

from torch import nn
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.vehicle.simulator import VehicleConfig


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


class ClassicalModel(nn.Module):
    """A classical filter as an ``Untrained`` estimator (``flowbelief.contract``): a module
    with no parameters, saved as its kind and the filter's ``config()``."""

    exact_log_prob = True

    def __init__(self, kind: str, filter: ClassicalFilter) -> None:  # noqa: A002 - the concept
        super().__init__()
        self.kind = kind
        self.filter = filter

    def predict(self, batch: Batch) -> Distribution:
        """The filter's beliefs for ``batch`` (batch ``[B]``, physical units)."""
        return self.filter.predict(batch)

    def checkpoint(self) -> dict:
        """The kind and the filter's configuration (no weights)."""
        return {"format": "flowbelief-model", "kind": self.kind, "version": 1,
                "config": self.filter.config()}

    def summary(self) -> dict:
        """The training summary: nothing trained, plus what a fitted filter reports."""
        return {"iterations": 0, "trained": False, "parameters": 0, **self.filter.summary()}


class ModelBasedBaseline:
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
    def from_config(cls, data: dict) -> ModelBasedBaseline:
        """Rebuild a baseline from ``config()`` output."""
        if data.get("baseline", cls.name) != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(VehicleConfig.from_dict(data["vehicle"]), TaskConfig.from_dict(data["task"]),
                   **data.get("options", {}))
