"""The history task (paper Table II): a later point, from the observations so far.

For kept points ``0..m-1`` of a trajectory and each ``j >= min_history``, context =
``(obs..., t)`` of kept points ``0..j-1`` (or the last ``window`` of them), target = the true
state of kept point ``j``; its time is unknown unless ``known_time`` is set, in which case
``query = t_j`` (the known-time task). With a ``horizon`` of ``h`` steps the target is point
``i + h`` for a context ending at point ``i``; with ``horizon_seconds = s`` it is the point
whose time is closest to ``t_i + s`` (within ``horizon_tolerance``; contexts with no such
point give no pair). The target may be observation columns too: the task then forecasts the
next observation, as for recorded data without true states.
"""

from __future__ import annotations

__all__ = ["HistoryTask"]

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.tasks.base import (
    TaskConfig,
    check_count,
    check_positive,
    check_tolerance,
    spacing_tolerance,
)
from flowbelief.tasks.pairs import Pairs, closest_points, context_ends, in_window


@dataclass(frozen=True)
class HistoryTask(TaskConfig):
    """The history task.

    Args:
        known_time: give the target's time as ``query``.
        horizon: predict the point this many kept points after the last context point (1:
            the next one, as published).
        horizon_seconds: instead, predict the point this long after the last context point
            (in the data's time unit, seconds for the vehicle data).
        horizon_tolerance: with ``horizon_seconds``: the largest accepted difference between
            a point's time and ``t_last + horizon_seconds`` (``None``: 0.1 % of the
            horizon, i.e. regular sampling; set it for irregularly sampled data).

    Example:
        >>> from flowbelief.tasks import TaskConfig
        >>> task = TaskConfig(kind="history", horizon=3)
        >>> task.min_points, task.time_unknown, task.seconds_ahead
        (8, True, None)
    """

    kind: str = "history"
    known_time: bool = False
    horizon: int = 1
    horizon_seconds: float | None = None
    horizon_tolerance: float | None = None

    scored_by_time_ahead: ClassVar[bool] = True

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("horizon", self.horizon, "steps")
        if self.horizon_seconds is not None:
            check_positive("horizon_seconds", self.horizon_seconds)
            if self.horizon != 1:
                raise ValueError("give the horizon in steps (horizon) or in seconds "
                                 "(horizon_seconds), not both")
        check_tolerance(self.horizon_seconds, self.horizon_tolerance)

    @property
    def min_points(self) -> int:
        """``min_history`` and the horizon's points (one, for a horizon in seconds)."""
        return self.min_history + (self.horizon if self.horizon_seconds is None else 1)

    @property
    def tolerance(self) -> float:
        """The accepted time difference of a ``horizon_seconds`` target (0 otherwise)."""
        return spacing_tolerance(self.horizon_seconds, self.horizon_tolerance)

    @property
    def seconds_ahead(self) -> float | None:
        """``horizon_seconds``."""
        return self.horizon_seconds

    @property
    def time_unknown(self) -> bool:
        """Without ``known_time`` and ``horizon_seconds``: the target is the point
        ``horizon`` kept points on, whenever it comes."""
        return not self.known_time and self.horizon_seconds is None

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        """Every context of at least ``min_history`` points with its point at the horizon
        (vectorized: trajectories are laid end to end on one increasing clock)."""
        if self.horizon_seconds is not None:
            traj_of_row, local, best = closest_points(dataset, self.horizon_seconds,
                                                      self.tolerance)
            rows = np.nonzero((best >= 0) & (local + 1 >= self.min_history))[0]
            traj = traj_of_row[rows]
            return in_window(dataset, traj, local[rows] + 1,
                             best[rows] - dataset.offsets[traj], self.window)
        traj, end = context_ends(dataset, self.min_history, self.horizon)
        return in_window(dataset, traj, end, end - 1 + self.horizon, self.window)

    def no_pairs_hint(self) -> str:
        """A point ``horizon_seconds`` after a context's last one."""
        if self.horizon_seconds is None:
            return ""
        return f" and a point {self.horizon_seconds} after a context's last one"

    def predicted(self, at: float | None = None) -> str:
        """``the next kept point after the last observation (its time unknown)``, ..."""
        if self.known_time:
            return f"at t = {at:g} s (given with --at)" if at is not None else \
                "at the requested time"
        if self.horizon_seconds is not None:
            return f"{self.horizon_seconds:g} s after the last observation"
        if self.horizon == 1:
            return "the next kept point after the last observation (its time unknown)"
        return f"{self.horizon} kept points after the last observation (its time unknown)"
