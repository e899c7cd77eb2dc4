"""Classical filters (UKF, particle filter, constant-velocity Kalman) behind the estimator
contract.

The model-based ones need no training: ``flowbelief train --model ukf`` (or ``pf``) records
the vehicle model (read from the dataset's metadata), the task and the filter's options in
the run directory. The model-free ``cv-kalman`` fits its few parameters on the training
trajectories when it is built. ``flowbelief.registry`` builds and loads all of them;
``evaluate`` scores them like any learned model.
"""

from __future__ import annotations

from torch import nn
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch

__all__ = ["ClassicalEstimator"]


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
