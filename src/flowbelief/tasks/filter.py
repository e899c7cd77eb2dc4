"""The filter task: the state at the last observation.

Context = kept points ``0..j`` (``j + 1 >= min_history``, or the last ``window`` of them),
target = the true state at the context's last observation.
"""

from __future__ import annotations

__all__ = ["FilterTask"]

from dataclasses import dataclass
from typing import ClassVar

from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.tasks.base import TaskConfig
from flowbelief.tasks.pairs import Pairs, context_ends, in_window

_FIXED = "its target is the state at the last observation"


@dataclass(frozen=True)
class FilterTask(TaskConfig):
    """The filter task (options: ``window``, ``min_history``, ``target``).

    Example:
        >>> from flowbelief.tasks import TaskConfig
        >>> task = TaskConfig(kind="filter", min_history=2)
        >>> task.target_at_last_observation, task.min_points
        (True, 2)
    """

    kind: str = "filter"

    target_at_last_observation: ClassVar[bool] = True
    HINTS: ClassVar[dict[str, str]] = {"horizon": _FIXED, "horizon_seconds": _FIXED}

    def check_target(self, dataset: TrajectoryDataset, target: tuple[str, ...]) -> None:
        """Refuse observation columns: they are part of the context."""
        observed = [n for n in target if n in dataset.observation_names]
        if observed:
            raise DatasetError(
                f"the filter task predicts the state at the last observation; {observed} are "
                "observation columns, already in its context (forecast them with the history "
                "task, or import true states with --state-cols)")

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        """Every context of at least ``min_history`` points, with its own last point."""
        traj, end = context_ends(dataset, self.min_history, 0)
        return in_window(dataset, traj, end, end - 1, self.window)

    def predicted(self, at: float | None = None) -> str:
        """``the state at the last observation``."""
        return "the state at the last observation"
