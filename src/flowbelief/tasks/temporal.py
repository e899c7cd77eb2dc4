"""The temporal task: the state at a time, from the time alone.

Context = the time ``t`` (``F = 1``, ``T = 1``); target = the true state at ``t``. Time
stamps below ``min_time`` (default 0.25 s) are left out: the deterministic start makes
``t = 0`` and ``t = 0.1`` exact point masses and ``t = 0.2`` a line (``y = 0`` exactly), so
their likelihood is unbounded and training on them is unstable.
"""

from __future__ import annotations

__all__ = ["KL_TIME", "TemporalTask"]

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.tasks.base import TaskConfig
from flowbelief.tasks.pairs import Pairs

KL_TIME = 13.0  # seconds: the time at which evaluation estimates the belief's KL divergence

_FIXED = "its context is the target's time"


@dataclass(frozen=True)
class TemporalTask(TaskConfig):
    """The temporal task (``window`` and ``min_history`` are unused).

    Args:
        min_time: leave out time stamps below this (seconds).

    Example:
        >>> from flowbelief.tasks import TaskConfig
        >>> task = TaskConfig(kind="temporal", min_time=0.5)
        >>> type(task).__name__, task.sequence, task.min_points
        ('TemporalTask', False, 1)
    """

    kind: str = "temporal"
    min_time: float = 0.25

    sequence: ClassVar[bool] = False
    kl_time: ClassVar[float | None] = KL_TIME
    default_conditioner: ClassVar[str] = "identity"
    HINTS: ClassVar[dict[str, str]] = {"horizon": _FIXED, "horizon_seconds": _FIXED}

    @classmethod
    def options(cls) -> tuple[str, ...]:
        """``target`` and ``min_time`` (the context is no history)."""
        return ("target", "min_time")

    @property
    def min_points(self) -> int:
        """One: every point at or after ``min_time`` is a pair."""
        return 1

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        """Every point at or after ``min_time``: its own context and target."""
        rows = np.nonzero(dataset.times >= self.min_time)[0]
        return Pairs(dataset.trajectory_ids[rows], rows, np.ones_like(rows), rows)

    def context(self, dataset: TrajectoryDataset) -> tuple[np.ndarray, tuple[str, ...]]:
        """``(N, 1)`` the time of every point."""
        return dataset.times[:, None], ("t",)

    def kl_context(self) -> np.ndarray:
        """``(1, 1)`` the context at ``kl_time``: that time."""
        return np.array([[self.kl_time]])

    def predicted(self, at: float | None = None) -> str:
        """``the position at t = 1.5 s``."""
        return f"the position at t = {at:g} s" if at is not None else \
            "the position at the requested time"
