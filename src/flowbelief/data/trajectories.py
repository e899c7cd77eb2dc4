"""Ragged trajectory datasets: the in-memory container and splits by trajectory.

A dataset holds ``N`` kept points of ``M`` trajectories, concatenated trajectory by
trajectory, time increasing within each. Trajectory ``m`` occupies rows
``offsets[m]:offsets[m + 1]``. Files: ``flowbelief.data.hdf5`` (the flowbelief layout) and
``flowbelief.data.published`` (the published one).
"""

from __future__ import annotations

__all__ = ["BLOCK_TRAJECTORIES", "DatasetError", "Trajectory", "TrajectoryDataset",
           "concatenate", "split_cuts"]

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

BLOCK_TRAJECTORIES = 10_000  # trajectories per block: of simulation, of files, of streaming


def split_cuts(count: int, fractions: Sequence[float]) -> np.ndarray:
    """Where ``count`` trajectories in a seeded order are cut into parts of ``fractions``.

    Example:
        >>> split_cuts(10, (0.8, 0.1, 0.1)).tolist()
        [8, 9]
    """
    return np.round(np.cumsum(np.asarray(fractions, float))[:-1] * count).astype(int)


class DatasetError(ValueError):
    """A dataset file or array that cannot be used, with the reason."""


@dataclass(frozen=True)
class Trajectory:
    """One trajectory: times ``(L,)``, states ``(L, S)``, observations ``(L, O)``."""

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray


@dataclass
class TrajectoryDataset:
    """Ragged trajectories stored as flat arrays with offsets.

    Args:
        times: ``(N,)`` time of each kept point, increasing within a trajectory.
        states: ``(N, S)`` true state at each kept point (``S = 0`` when unknown).
        observations: ``(N, O)`` noisy observation at each kept point.
        offsets: ``(M + 1,)`` start row of each trajectory, ``offsets[0] = 0``,
            ``offsets[-1] = N``, non-decreasing.
        state_names: the state columns' names.
        observation_names: the observation columns' names.
        metadata: how the data was made (stored in files as JSON).
        trajectory_names: ``(M,)`` optional name of each trajectory (e.g. the id it had in
            an imported file); empty when the trajectories are just numbered.
    """

    times: np.ndarray
    states: np.ndarray
    observations: np.ndarray
    offsets: np.ndarray
    state_names: Sequence[str] = ()
    observation_names: Sequence[str] = ()
    metadata: dict = field(default_factory=dict)
    trajectory_names: Sequence[str] = ()

    def __post_init__(self) -> None:
        for name in ("times", "states", "observations", "offsets"):
            setattr(self, name, _numeric(getattr(self, name), name, integer=name == "offsets"))
        for name in ("state_names", "observation_names"):
            names = getattr(self, name)
            if isinstance(names, str) or not hasattr(names, "__iter__") or \
                    not all(isinstance(n, str) for n in names):
                raise DatasetError(f"{name} must be a sequence of strings, got {names!r}")
            setattr(self, name, tuple(names))
        if not isinstance(self.metadata, dict):
            raise DatasetError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        self.trajectory_names = tuple(str(n) for n in self.trajectory_names)
        self.validate()

    def validate(self) -> None:
        """Check shapes, finiteness and ordering; raise ``DatasetError`` naming the problem."""
        n = self.times.shape[0] if self.times.ndim == 1 else -1
        if self.times.ndim != 1:
            raise DatasetError(f"times must have shape (N,), got {self.times.shape}")
        if self.states.ndim != 2 or self.states.shape[0] != n:
            raise DatasetError(f"states must have shape ({n}, S), got {self.states.shape}")
        if self.observations.ndim != 2 or self.observations.shape[0] != n:
            raise DatasetError(
                f"observations must have shape ({n}, O), got {self.observations.shape}"
            )
        if self.observations.shape[1] < 1:
            raise DatasetError("observations need at least one column")
        o = self.offsets
        if o.ndim != 1 or o.shape[0] < 1 or o[0] != 0 or o[-1] != n or np.any(np.diff(o) < 0):
            raise DatasetError(
                f"offsets must start at 0, end at N = {n} and never decrease; got shape "
                f"{o.shape}" + (f", first {o[0]}, last {o[-1]}" if o.size else "")
            )
        for name in ("times", "states", "observations"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DatasetError(f"{name} contains NaN or infinite values")
        if len(self.state_names) not in (0, self.states.shape[1]):
            raise DatasetError(
                f"{len(self.state_names)} state names for {self.states.shape[1]} state columns"
            )
        if len(self.observation_names) not in (0, self.observations.shape[1]):
            raise DatasetError(
                f"{len(self.observation_names)} observation names for "
                f"{self.observations.shape[1]} observation columns"
            )
        if len(self.trajectory_names) not in (0, o.shape[0] - 1):
            raise DatasetError(f"{len(self.trajectory_names)} trajectory names for "
                               f"{o.shape[0] - 1} trajectories")
        names = list(self.state_names) + list(self.observation_names)
        repeated = sorted({c for c in names if names.count(c) > 1})
        if repeated:
            raise DatasetError(f"column names must be unique across states and observations; "
                               f"{repeated} appear more than once")
        step = np.diff(self.times)
        starts = np.zeros(n, dtype=bool)
        starts[o[:-1][o[:-1] < n]] = True
        if n > 1 and np.any(step[~starts[1:]] <= 0):
            bad = int(np.nonzero((step <= 0) & ~starts[1:])[0][0]) + 1
            traj = int(np.searchsorted(o, bad, side="right") - 1)
            raise DatasetError(
                f"times must increase strictly within a trajectory; trajectory {traj} "
                f"repeats or reverses time at row {bad} (t = {self.times[bad]})"
            )

    # --- sizes and access ---------------------------------------------------------------
    def __len__(self) -> int:
        return self.offsets.shape[0] - 1

    @property
    def num_points(self) -> int:
        """``N``, the kept points of all trajectories."""
        return int(self.times.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """``(M,)`` number of kept points per trajectory."""
        return np.diff(self.offsets)

    @property
    def trajectory_ids(self) -> np.ndarray:
        """``(N,)`` the trajectory index of every point."""
        return np.repeat(np.arange(len(self)), self.lengths)

    def time_steps(self) -> np.ndarray:
        """``(K,)`` the time steps between consecutive points of each trajectory."""
        return np.diff(self.times)[np.diff(self.trajectory_ids) == 0]

    def __getitem__(self, m: int) -> Trajectory:
        if not -len(self) <= m < len(self):
            raise IndexError(f"trajectory {m} out of range for {len(self)} trajectories")
        m = m % len(self)
        a, b = self.offsets[m], self.offsets[m + 1]
        return Trajectory(self.times[a:b], self.states[a:b], self.observations[a:b])

    def __iter__(self) -> Iterator[Trajectory]:
        for m in range(len(self)):
            yield self[m]

    def positions(self) -> np.ndarray:
        """``(N, 2)`` true positions (the ``x``, ``y`` state columns)."""
        return self.states[:, self.state_index("x", "y")]

    def state_index(self, *names: str) -> list[int]:
        """The columns of the states ``names``; a ``DatasetError`` names missing ones."""
        missing = [n for n in names if n not in self.state_names]
        if missing:
            raise DatasetError(
                f"state columns {missing} not in this dataset (has {list(self.state_names)})"
            )
        return [self.state_names.index(n) for n in names]

    def columns(self, *names: str) -> np.ndarray:
        """``(N, len(names))`` the named columns, each a state or an observation column."""
        missing = [n for n in names
                   if n not in self.state_names and n not in self.observation_names]
        if missing:
            raise DatasetError(
                f"columns {missing} not in this dataset (states {list(self.state_names)}, "
                f"observations {list(self.observation_names)})"
            )
        return np.stack([self.states[:, self.state_names.index(n)] if n in self.state_names
                         else self.observations[:, self.observation_names.index(n)]
                         for n in names], axis=1).reshape(self.num_points, len(names))

    def default_target(self) -> tuple[str, ...]:
        """What a task predicts unless told otherwise.

        The maker's choice (``metadata["default_target"]``, set by ``flowbelief.data.importers``)
        if recorded; else the position ``("x", "y")`` if the states have it (the vehicle
        data); else every state column; else, for data without states, the observations
        themselves (forecasting).
        """
        chosen = self.metadata.get("default_target")
        if chosen:
            return tuple(chosen)
        if {"x", "y"} <= set(self.state_names):
            return ("x", "y")
        if self.states.shape[1]:
            if not self.state_names:
                raise DatasetError("the dataset's states have no names: name a target")
            return tuple(self.state_names)
        if not self.observation_names:
            raise DatasetError("the dataset's observations have no names: name a target")
        return tuple(self.observation_names)

    @property
    def angles(self) -> tuple[str, ...]:
        """The columns that are angles in radians, on the circle (``metadata["angles"]``;
        none without it): a target on them is circular (``flowbelief.angles``).

        Raises:
            DatasetError: ``metadata["angles"]`` is not a list of this dataset's column
                names.
        """
        angles = self.metadata.get("angles", ())
        if isinstance(angles, str) or not isinstance(angles, list | tuple) or \
                not all(isinstance(a, str) for a in angles):
            raise DatasetError(f'metadata["angles"] must be a list of column names, got '
                               f"{angles!r}")
        unknown = sorted(set(angles) - set(self.state_names) - set(self.observation_names))
        if unknown:
            raise DatasetError(f'metadata["angles"] names {unknown}, not columns of this '
                               f"dataset (states {list(self.state_names)}, observations "
                               f"{list(self.observation_names)})")
        return tuple(angles)

    def subset(self, trajectories: np.ndarray | Sequence[int]) -> TrajectoryDataset:
        """The dataset restricted to the given trajectory indices (in the given order)."""
        idx = np.asarray(trajectories, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"trajectory indices out of range for {len(self)} trajectories")
        lengths = self.lengths[idx]
        starts = self.offsets[idx]
        rows = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        rows = rows + np.arange(lengths.sum())
        return TrajectoryDataset(
            times=self.times[rows],
            states=self.states[rows],
            observations=self.observations[rows],
            offsets=np.concatenate([[0], np.cumsum(lengths)]),
            state_names=self.state_names,
            observation_names=self.observation_names,
            metadata=dict(self.metadata),
            trajectory_names=(tuple(self.trajectory_names[i] for i in idx)
                              if self.trajectory_names else ()),
        )

    def split(
        self, fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0
    ) -> tuple[TrajectoryDataset, ...]:
        """Split by trajectory (never by point) into parts of the given fractions, seeded."""
        fractions = np.asarray(fractions, dtype=float)
        if np.any(fractions < 0) or not np.isclose(fractions.sum(), 1.0):
            raise ValueError(f"split fractions must be non-negative and sum to 1, got {fractions}")
        order = np.random.default_rng(seed).permutation(len(self))
        return tuple(self.subset(np.sort(part))
                     for part in np.split(order, split_cuts(len(self), fractions)))

    def summary(self) -> str:
        """One line: trajectories, points and lengths."""
        lengths = self.lengths
        return (
            f"{len(self)} trajectories, {self.num_points} points "
            f"(per trajectory: mean {lengths.mean():.1f}, min {lengths.min()}, "
            f"max {lengths.max()}), states {list(self.state_names)}, "
            f"observations {list(self.observation_names)}"
        )


def _numeric(value: object, name: str, integer: bool = False) -> np.ndarray:
    """``value`` as a float64 (or, for offsets, int64) array; DatasetError for non-numbers."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:
        raise DatasetError(f"{name} must be an array of numbers ({error})") from None
    if array.dtype.kind not in "biuf":
        raise DatasetError(f"{name} must be real numbers, got {array.dtype} values")
    if integer:
        if array.dtype.kind == "f" and not np.all(np.isfinite(array) & (array == np.round(array))):
            raise DatasetError(f"{name} must be integers, got {array}")
        return array.astype(np.int64)
    return array.astype(np.float64)


def concatenate(parts: Sequence[TrajectoryDataset], metadata: dict | None = None
                ) -> TrajectoryDataset:
    """The trajectories of ``parts`` one after the other (same columns in every part).

    Trajectory names are kept when every part has them (none when no part has any).

    Args:
        metadata: the result's metadata (default: the first part's).

    Raises:
        DatasetError: no parts, parts with different columns, or some parts with
            trajectory names and others without.
    """
    if not parts:
        raise DatasetError("nothing to concatenate")
    first = parts[0]
    for part in parts[1:]:
        if (part.state_names, part.observation_names) != (first.state_names,
                                                          first.observation_names):
            raise DatasetError("datasets with different columns cannot be concatenated")
    named = [bool(p.trajectory_names) for p in parts if len(p)]
    if any(named) and not all(named):
        raise DatasetError("some datasets have trajectory names and others not; they cannot "
                           "be concatenated")
    shifts = np.cumsum([0] + [p.num_points for p in parts[:-1]])
    offsets = np.concatenate([[0]] + [p.offsets[1:] + s for p, s in zip(parts, shifts,
                                                                       strict=True)])
    return TrajectoryDataset(
        times=np.concatenate([p.times for p in parts]),
        states=np.concatenate([p.states for p in parts]),
        observations=np.concatenate([p.observations for p in parts]),
        offsets=offsets.astype(np.int64), state_names=first.state_names,
        observation_names=first.observation_names,
        metadata=dict(first.metadata if metadata is None else metadata),
        trajectory_names=[n for p in parts for n in p.trajectory_names])
