"""From a ``Batch`` to the steps of the vehicle model's time grid, for the model-based filters.

A ``TimeGrid`` says which observation each history has at which step and where its target
lies; ``gap_log_probs`` weighs the unknown gap to the next kept point of the history task.
"""

from __future__ import annotations

__all__ = ["TIME_TOLERANCE", "TimeGrid", "gap_log_probs"]

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.special import logsumexp

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.vehicle.model import VehicleConfig

if TYPE_CHECKING:
    from flowbelief.systems.simulate import Schedule

TIME_TOLERANCE = 1e-3  # in steps: context times must lie this close to a multiple of dt


@dataclass
class TimeGrid:
    """Which observation each history has at which step, and where its target lies.

    Attributes:
        steps: the last step of the time grid (``150``); steps are ``0..steps``.
        obs_step: ``[B, L]`` int64 step of each context observation, ``-1`` beyond lengths.
        obs: ``[B, L, M]`` observations (m), zeros beyond lengths.
        lengths: ``[B]`` number of observations per history (0 allowed when the target step
            is known, e.g. the temporal task).
        target: ``[B]`` the target's step, or ``-1`` when it is the next kept point after the
            last observation at an unknown gap (the history task).
    """

    steps: int
    obs_step: np.ndarray
    obs: np.ndarray
    lengths: np.ndarray
    target: np.ndarray

    def __post_init__(self) -> None:
        self.obs_step = np.asarray(self.obs_step, dtype=np.int64)
        self.obs = np.asarray(self.obs, dtype=np.float64)
        self.lengths = np.asarray(self.lengths, dtype=np.int64)
        self.target = np.asarray(self.target, dtype=np.int64)
        b = self.lengths.shape[0]
        if self.obs_step.ndim != 2 or self.obs_step.shape[0] != b:
            raise ValueError(f"obs_step must have shape [{b}, L], got {self.obs_step.shape}")
        if self.obs.ndim != 3 or self.obs.shape[:2] != self.obs_step.shape:
            raise ValueError(f"obs must have shape {self.obs_step.shape + ('M',)}, "
                             f"got {self.obs.shape}")
        if self.target.shape != (b,):
            raise ValueError(f"target must have shape [{b}], got {self.target.shape}")
        if b == 0:
            raise ValueError("the batch is empty")
        width = self.obs_step.shape[1]
        if np.any(self.lengths < 0) or np.any(self.lengths > width):
            raise ValueError(f"lengths must lie in [0, {width}], got {self.lengths.tolist()}")
        valid = np.arange(width) < self.lengths[:, None]
        steps = np.where(valid, self.obs_step, 0)
        if np.any((steps < 0) | (steps > self.steps)):
            raise ValueError(f"observation steps must lie in [0, {self.steps}]")
        if np.any(np.diff(steps, axis=1)[valid[:, 1:]] <= 0):
            raise ValueError("observation times must increase strictly within a history")
        self.obs_step = np.where(valid, self.obs_step, -1)
        last = self.last
        unknown = self.target < 0
        if np.any(unknown & (self.lengths == 0)):
            raise ValueError("a history with an unknown target time needs an observation")
        if np.any(unknown & (last >= self.steps)):
            raise ValueError("the last observation is at the end of the trajectory: there is "
                             "no next kept point to predict")
        known = ~unknown
        if np.any(known & ((self.target < last) | (self.target > self.steps))):
            raise ValueError(f"target steps must lie between the last observation and "
                             f"{self.steps}")

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def last(self) -> np.ndarray:
        """``[B]`` step of the last observation (``-1`` where there is none)."""
        idx = np.maximum(self.lengths - 1, 0)
        last = self.obs_step[np.arange(len(self)), idx]
        return np.where(self.lengths > 0, last, -1)

    @property
    def end(self) -> np.ndarray:
        """``[B]`` the last step a filter must reach (the target, or the grid's end)."""
        return np.where(self.target >= 0, self.target, self.steps)

    @property
    def obs_at(self) -> np.ndarray:
        """``[B, steps + 1]`` index into ``obs`` of the observation at each step, or -1."""
        table = np.full((len(self), self.steps + 1), -1, dtype=np.int64)
        rows, cols = np.nonzero(self.obs_step >= 0)
        table[rows, self.obs_step[rows, cols]] = cols
        return table

    def take(self, rows: np.ndarray) -> TimeGrid:
        """The schedule of the histories ``rows``."""
        return TimeGrid(self.steps, self.obs_step[rows], self.obs[rows], self.lengths[rows],
                        self.target[rows])

    @classmethod
    def from_batch(cls, batch: Batch, vehicle: VehicleConfig | Schedule, task: TaskConfig,
                   observation_dim: int = 2) -> TimeGrid:
        """Read a task ``Batch`` (physical units) into steps of the vehicle's time grid (or
        a system's ``Schedule``: anything with ``dt``, ``steps`` and ``horizon``), its
        contexts holding ``observation_dim`` observations and the time.

        Raises:
            ValueError: the batch does not fit the task (shapes, times off the grid, ...).
        """
        context = torch.as_tensor(batch.context).detach().double().cpu().numpy()
        lengths = torch.as_tensor(batch.lengths).detach().cpu().numpy().astype(np.int64)
        if context.ndim != 3 or lengths.shape != (context.shape[0],):
            raise ValueError(f"expected context [B, T, F] and lengths [B], got "
                             f"{context.shape} and {lengths.shape}")
        b, width, features = context.shape
        if not task.sequence:  # the context is the target's time
            if features != 1 or width < 1:
                raise ValueError(f"the temporal task needs a context [B, 1, 1] holding the "
                                 f"time, got {context.shape}")
            target = _to_steps(context[:, 0, 0], vehicle, "context time")
            return cls(vehicle.steps, np.full((b, 1), -1), np.zeros((b, 1, observation_dim)),
                       np.zeros(b, dtype=np.int64), target)
        if features != observation_dim + 1:
            raise ValueError(f"the {task.kind} task needs context features (the "
                             f"{observation_dim} observations, t), got {features} features")
        if np.any(lengths < 1) or np.any(lengths > width):
            raise ValueError(f"lengths must lie in [1, {width}], got {lengths.tolist()}")
        valid = np.arange(width) < lengths[:, None]
        times = np.where(valid, context[..., observation_dim], 0.0)
        steps = np.where(valid, _to_steps(times, vehicle, "context time"), -1)
        obs = np.where(valid[..., None], context[..., :observation_dim], 0.0)
        last = steps[np.arange(b), lengths - 1]
        if task.target_at_last_observation:
            target = last
        elif task.known_time:
            if batch.query is None:
                raise ValueError("known_time: the batch needs query [B, 1] holding the "
                                 "target time")
            query = torch.as_tensor(batch.query).detach().double().cpu().numpy()
            if query.shape != (b, 1):
                raise ValueError(f"query must have shape [{b}, 1], got {query.shape}")
            target = _to_steps(query[:, 0], vehicle, "target time")
            if np.any(target <= last):
                raise ValueError("the target time must come after the last observation")
        else:
            target = np.full(b, -1)
        return cls(vehicle.steps, steps, obs, lengths, target)


def _to_steps(times: np.ndarray, vehicle: VehicleConfig, what: str) -> np.ndarray:
    ratio = np.asarray(times, dtype=np.float64) / vehicle.dt
    steps = np.round(ratio)
    # float32 times carry ~1e-7 relative error: allow that beside the grid tolerance
    if not np.all(np.isfinite(ratio)) or np.any(np.abs(ratio - steps) > TIME_TOLERANCE):
        raise ValueError(f"every {what} must be a multiple of dt = {vehicle.dt} s")
    if np.any(steps < 0) or np.any(steps > vehicle.steps):
        raise ValueError(f"every {what} must lie in [0, {vehicle.horizon}] s")
    return steps.astype(np.int64)


def gap_log_probs(last: np.ndarray, steps: int, keep_prob: float) -> np.ndarray:
    """Log-probabilities of the gap to the next kept point, truncated at the grid's end.

    Each state is kept independently with probability ``q = keep_prob``, so given that a next
    kept point exists, its gap ``g >= 1`` after the last observation at step ``n`` has
    probability ``q (1 - q)^(g - 1)`` normalized over ``g = 1 .. steps - n``.

    Args:
        last: ``[B]`` step of the last observation (``< steps``).
        steps: the last step of the grid.
        keep_prob: ``q`` in ``(0, 1]``.

    Returns:
        ``[B, G]`` with ``G = steps - min(last)``; column ``g - 1`` is gap ``g``; ``-inf``
        beyond each history's end. Each row's probabilities sum to one.
    """
    last = np.asarray(last, dtype=np.int64)
    if not 0.0 < keep_prob <= 1.0:
        raise ValueError(f"keep_prob must lie in (0, 1], got {keep_prob}")
    if np.any(last < 0) or np.any(last >= steps):
        raise ValueError(f"last observation steps must lie in [0, {steps - 1}]")
    gaps = np.arange(1, steps - int(last.min()) + 1)
    if keep_prob < 1.0:
        logp = math.log(keep_prob) + (gaps - 1) * math.log1p(-keep_prob)
    else:
        logp = np.where(gaps == 1, 0.0, -np.inf)
    logp = np.where(gaps[None, :] <= (steps - last)[:, None], logp[None, :], -np.inf)
    return logp - logsumexp(logp, axis=1, keepdims=True)
