"""The index arithmetic of (context, target) pairs, shared by the task kinds.

A kind's ``pairs(dataset)`` returns ``Pairs``: for each pair, its trajectory, the rows of
its context (``starts``, ``lengths``: the context is rows ``starts .. starts + lengths - 1``
of the dataset) and the row of its target (``targets``: ``(P,)``, or ``(P, H)`` for a joint
target of ``H`` points). Every index here is vectorized over the whole dataset: the
trajectories are laid end to end.
"""

from __future__ import annotations

__all__ = ["Pairs", "closest_points", "context_ends", "in_window"]

from dataclasses import dataclass

import numpy as np

from flowbelief.data.trajectories import TrajectoryDataset


@dataclass(frozen=True)
class Pairs:
    """The pairs of a task on one dataset, as rows of the dataset.

    Attributes:
        trajectory: ``(P,)`` the trajectory of each pair.
        starts: ``(P,)`` the row of each context's first point.
        lengths: ``(P,)`` each context's number of points.
        targets: ``(P,)`` the row of each target point, or ``(P, H)`` of a joint target's
            points (step-major).
    """

    trajectory: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    targets: np.ndarray


def context_ends(dataset: TrajectoryDataset, first_end: int, lead: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Every context end ``end >= first_end`` (exclusive, within its trajectory) that
    leaves at least ``lead`` points after the context: ``(P,)`` trajectory and end of each.

    The context is the trajectory's points ``[0, end)``; its last point is ``end - 1``, so
    its target ``lead`` points on is point ``end - 1 + lead``.
    """
    counts = np.maximum(dataset.lengths - (first_end - 1 + lead), 0)
    traj = np.repeat(np.arange(len(dataset)), counts)
    rank = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return traj, first_end + rank


def in_window(dataset: TrajectoryDataset, traj: np.ndarray, end: np.ndarray,
              target: np.ndarray, window: int | None) -> Pairs:
    """The pairs of contexts ending at ``end`` (exclusive, ``(P,)`` within trajectory
    ``traj``), each cut to its last ``window`` points (None: the whole history), with
    targets ``target`` (``(P,)`` or ``(P, H)``, indices within the trajectory)."""
    offsets = dataset.offsets
    rows = (offsets[traj][:, None] if target.ndim == 2 else offsets[traj]) + target
    begin = end - window if window is not None else np.zeros_like(end)
    begin = np.maximum(begin, 0)
    return Pairs(traj, offsets[traj] + begin, end - begin, rows)


def closest_points(dataset: TrajectoryDataset, ahead: float, tol: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every point: its trajectory, its index within it, and the (global) row of the
    point of its trajectory closest in time to ``t + ahead`` within ``tol`` (-1 if none)."""
    lengths, offsets = dataset.lengths, dataset.offsets
    traj_of_row = dataset.trajectory_ids
    local = np.arange(dataset.num_points) - offsets[traj_of_row]
    start = dataset.times[offsets[:-1][lengths > 0]]
    first = np.zeros(len(dataset))
    first[lengths > 0] = start
    relative = dataset.times - first[traj_of_row]
    width = (relative.max() if relative.size else 0.0) + ahead + tol + 1.0
    clock = relative + traj_of_row * width
    goal = clock + ahead
    after = np.searchsorted(clock, goal, side="left")  # first point at or after the goal
    best = np.full(dataset.num_points, -1)
    best_gap = np.full(dataset.num_points, np.inf)
    for candidate in (after - 1, after):
        ok = (candidate >= 0) & (candidate < dataset.num_points)
        gap = np.full(dataset.num_points, np.inf)
        gap[ok] = np.abs(clock[candidate[ok]] - goal[ok])
        better = ok & (gap <= tol * (1 + 1e-9) + 1e-12 * width) & (gap < best_gap)
        best[better], best_gap[better] = candidate[better], gap[better]
    return traj_of_row, local, best
