"""The trajectory task: the next ``H`` points jointly.

Context as for the history task; target = the next ``steps`` points (``H``) jointly, one
event of ``H * D`` values, step-major (``x_1, y_1, x_2, y_2, ...``; ``event_shape = (H,
D)``). On regularly sampled data the steps are the next ``H`` kept points; with
``step_seconds = s`` they are the points closest in time to ``t_last + k s``, ``k = 1..H``
(within ``horizon_tolerance``; a context lacking one gives no pair).
"""

from __future__ import annotations

__all__ = ["TrajectoryTask"]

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

_FIXED = "its target times are fixed; give the trajectory's length as steps"


@dataclass(frozen=True)
class TrajectoryTask(TaskConfig):
    """The trajectory task.

    Args:
        horizon_tolerance: with ``step_seconds``: the largest accepted difference between
            a point's time and each target time ``t_last + k step_seconds`` (``None``: 0.1 %
            of the step).
        steps: how many future points ``H`` the joint target holds.
        step_seconds: the target times' spacing (irregularly sampled data); ``None``: the
            next ``steps`` kept points.

    Example:
        >>> from flowbelief.tasks import TaskConfig
        >>> task = TaskConfig(kind="trajectory", steps=3, target=("x", "y"))
        >>> task.event_shape, task.target_columns, task.joint_steps
        ((3, 2), ('x', 'y', 'x', 'y', 'x', 'y'), 3)
    """

    kind: str = "trajectory"
    horizon_tolerance: float | None = None
    steps: int = 12
    step_seconds: float | None = None

    HINTS: ClassVar[dict[str, str]] = {"horizon": _FIXED, "horizon_seconds": _FIXED}

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("steps", self.steps, "points")
        if self.step_seconds is not None:
            check_positive("step_seconds", self.step_seconds)
        check_tolerance(self.step_seconds, self.horizon_tolerance)

    @property
    def min_points(self) -> int:
        """``min_history`` and the ``steps`` target points."""
        return self.min_history + self.steps

    @property
    def target_columns(self) -> tuple[str, ...]:
        """``target`` repeated for each of the ``steps`` points."""
        return self.target * self.steps

    @property
    def event_shape(self) -> tuple[int, ...]:
        """``(H, D)``."""
        return (self.steps, len(self.target))

    @property
    def tolerance(self) -> float:
        """The accepted time difference of each ``step_seconds`` target (0 otherwise)."""
        return spacing_tolerance(self.step_seconds, self.horizon_tolerance)

    @property
    def joint_steps(self) -> int | None:
        """``steps``."""
        return self.steps

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        """Every context of at least ``min_history`` points with its ``(H,)`` target points:
        the next ``H``, or the points closest to ``t_last + k step_seconds``."""
        steps = self.steps
        if self.step_seconds is None:
            traj, end = context_ends(dataset, self.min_history, steps)
            return in_window(dataset, traj, end, end[:, None] + np.arange(steps)[None],
                             self.window)
        found = []
        for k in range(1, steps + 1):
            traj_of_row, local, best = closest_points(dataset, k * self.step_seconds,
                                                      self.tolerance)
            found.append(best)
        best = np.stack(found, axis=1)  # [rows, H] global rows, -1 where missing
        ok = np.all(best >= 0, axis=1) & (local + 1 >= self.min_history)
        ok &= np.all(np.diff(best, axis=1) > 0, axis=1) if steps > 1 else True
        rows = np.nonzero(ok)[0]
        traj = traj_of_row[rows]
        return in_window(dataset, traj, local[rows] + 1,
                         best[rows] - dataset.offsets[traj][:, None], self.window)

    def no_pairs_hint(self) -> str:
        """Points ``k * step_seconds`` after a context's last one."""
        if self.step_seconds is None:
            return ""
        return (f" and points k * {self.step_seconds} after a context's last one (k = 1"
                f"..{self.steps}, each within {self.tolerance:g})")

    def step_spacing(self, dataset: TrajectoryDataset) -> float | None:
        """``step_seconds``, or for regular sampling ``dataset``'s median time step (None
        when it has no step)."""
        if self.step_seconds is not None:
            return self.step_seconds
        spacing = dataset.time_steps()
        return float(np.median(spacing)) if spacing.size else None

    def predicted(self, at: float | None = None) -> str:
        """``the next 12 kept points after the last observation, jointly``, ..."""
        if self.step_seconds is None:
            return f"the next {self.steps} kept points after the last observation, jointly"
        return (f"the points {self.step_seconds:g} s apart after the last observation "
                f"({self.steps} of them), jointly")
