"""Constant velocity: extrapolate the last observed velocity (the trajectory-forecasting
baseline that is famously hard to beat).

The point forecast is the field's: ``z_last + tau * (z_last - z_prev) / (t_last - t_prev)``
for a target ``tau`` seconds after the last observation (velocity 0 from a one-point
history). It is deterministic; to be scored like every other estimator (log-likelihood,
HPD regions) it carries a Gaussian spread per target value, fitted by maximum likelihood on
the training pairs (the mean squared residual of each value: each coordinate, and each
step of a trajectory), independent across values. ADE / FDE of its mean path are the
deterministic baseline's; its best-of-K draws are from that Gaussian.

Tasks: ``trajectory`` (steps ``k * step``, the ``step`` being ``step_seconds`` or the
training data's median time step), ``history`` with ``horizon_seconds`` or ``known_time``,
and ``filter`` (``tau = 0``: the last observation). The unknown-time history task has no
single ``tau``: use ``cv-kalman``, which mixes over the time gaps.
"""

from __future__ import annotations

__all__ = ["CVOptions", "ConstantVelocityFilter", "build_cv", "load_cv"]

from dataclasses import dataclass

import numpy as np
import torch
from torch.distributions import Distribution, Independent, Normal

from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.filters.classical import ClassicalEstimator, build_fitted, load_classical
from flowbelief.filters.cv_kalman import target_dims
from flowbelief.registry import Spec


@dataclass(frozen=True)
class CVOptions:
    """Constant velocity's ``[model.options]``: none (its spread is fitted)."""


class ConstantVelocityFilter:
    """The constant-velocity forecast with a fitted Gaussian spread.

    Args:
        task: the resolved task.
        observation_names: the observation columns, in context order.
        offsets: ``(H,)`` seconds ahead of the last observation of each target step (the
            trajectory task), or ``()`` where the batch gives it (``known_time``) or it is
            ``horizon_seconds`` / 0.
        scale: ``(D,)`` the Gaussian spread of each target value (physical units).
    """

    name = "cv"

    def __init__(self, task: TaskConfig, observation_names: tuple[str, ...] | list[str],
                 offsets: tuple[float, ...] | list[float] = (),
                 scale: tuple[float, ...] | list[float] = ()) -> None:
        if not isinstance(task, TaskConfig):
            raise ValueError(f"task must be a TaskConfig, got {type(task).__name__}")
        if not (task.target_at_last_observation or task.known_time or
                task.seconds_ahead is not None or task.joint_steps is not None):
            raise ValueError("constant velocity needs a known time ahead: the trajectory "
                             "task, the filter task, or a history task with known_time or "
                             "horizon_seconds (cv-kalman covers an unknown target time)")
        self.task = task
        self.observation_names = tuple(observation_names)
        self.dims, self.noisy = target_dims(task, self.observation_names)
        self.offsets = tuple(float(o) for o in offsets)
        if task.joint_steps is not None and len(self.offsets) != task.joint_steps:
            raise ValueError(f"the trajectory task needs {task.joint_steps} offsets, got "
                             f"{len(self.offsets)}")
        self.scale = tuple(float(s) for s in scale)
        if self.scale and (len(self.scale) != task.target_dim or
                           not all(np.isfinite(self.scale)) or min(self.scale) <= 0):
            raise ValueError(f"scale must hold {task.target_dim} positive numbers")

    @classmethod
    def fit(cls, dataset: TrajectoryDataset, data: TaskData) -> ConstantVelocityFilter:
        """The step offsets from the task (or the training data's median step) and the
        spread from the training pairs' residuals."""
        offsets: tuple[float, ...] = ()
        task = data.config
        if task.joint_steps is not None:
            step = task.step_spacing(dataset)
            if step is None:
                raise ValueError("the training trajectories have no time steps")
            offsets = tuple(step * k for k in range(1, task.joint_steps + 1))
        unscaled = cls(task, data.feature_names[:data.observation_dim], offsets)
        batch = data.batch(torch.arange(len(data)))
        residual = batch.target.double() - unscaled.point(batch)
        scale = residual.pow(2).mean(dim=0).sqrt().clamp_min(1e-9)
        return cls(task, unscaled.observation_names, offsets, scale.tolist())

    def point(self, batch: Batch) -> torch.Tensor:
        """``[B, D]`` the constant-velocity forecast of each target value."""
        context = torch.as_tensor(batch.context).detach().double().cpu()
        lengths = torch.as_tensor(batch.lengths).detach().cpu().long()
        o = len(self.observation_names)
        if context.ndim != 3 or context.shape[-1] != o + 1:
            raise ValueError(f"expected context [B, T, {o + 1}] (observations "
                             f"{list(self.observation_names)}, then t), got "
                             f"{tuple(context.shape)}")
        rows = torch.arange(context.shape[0])
        last = context[rows, lengths - 1]
        before = context[rows, (lengths - 2).clamp_min(0)]
        dt = last[:, -1] - before[:, -1]
        velocity = torch.where((lengths >= 2)[:, None] & (dt > 0)[:, None],
                               (last[:, :-1] - before[:, :-1]) / dt.clamp_min(1e-12)[:, None],
                               torch.zeros_like(last[:, :-1]))
        if self.task.joint_steps is not None:
            tau = torch.tensor(self.offsets, dtype=torch.float64)[None, :, None]  # [1, H, 1]
            path = last[:, None, :-1] + tau * velocity[:, None]  # [B, H, O]
            return path[..., self.dims].reshape(len(rows), -1)
        if self.task.target_at_last_observation:
            tau = torch.zeros(len(rows), dtype=torch.float64)
        elif self.task.known_time:
            if batch.query is None:
                raise ValueError("known_time: the batch needs the target time as its query")
            tau = torch.as_tensor(batch.query).double()[:, 0] - last[:, -1]
        else:
            tau = torch.full((len(rows),), float(self.task.seconds_ahead),
                             dtype=torch.float64)
        return (last[:, :-1] + tau[:, None] * velocity)[:, self.dims]

    # --- the contract ----------------------------------------------------------------------
    def predict(self, batch: Batch) -> Distribution:
        """``Independent(Normal)`` around the forecast (batch ``[B]``, event ``[D]``)."""
        if not self.scale:
            raise ValueError("the spread is not fitted (use fit())")
        mean = self.point(batch)
        return Independent(Normal(mean, torch.tensor(self.scale, dtype=torch.float64)
                                  .expand_as(mean)), 1)

    def config(self) -> dict:
        """Plain data that ``from_config`` rebuilds this baseline from."""
        return {"baseline": self.name, "task": self.task.to_dict(),
                "observation_names": list(self.observation_names),
                "offsets": list(self.offsets), "scale": list(self.scale)}

    @classmethod
    def from_config(cls, data: dict) -> ConstantVelocityFilter:
        """Rebuild a baseline from ``config()`` output."""
        if data.get("baseline") != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(TaskConfig.from_dict(data["task"]), data["observation_names"],
                   data.get("offsets", ()), data.get("scale", ()))

    def summary(self) -> dict:
        """What training reports: the fitted spread."""
        return {"fitted": "spread by maximum likelihood", "scale": list(self.scale),
                "offsets_s": list(self.offsets)}


def build_cv(spec: Spec, data: TaskData, standardizer: Standardizer,
             vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
             ) -> ClassicalEstimator:
    """Constant velocity with its spread fitted on the training trajectories ``dataset``
    (the registry's builder; ``spec.options`` read as ``CVOptions``: none)."""
    return build_fitted("cv", ConstantVelocityFilter.fit, CVOptions, spec.options, data,
                        standardizer, dataset)


def load_cv(checkpoint: dict, standardizer: Standardizer | None = None) -> ClassicalEstimator:
    """Constant velocity saved as ``checkpoint`` (the registry's loader)."""
    return load_classical("cv", ConstantVelocityFilter.from_config, checkpoint, standardizer)
