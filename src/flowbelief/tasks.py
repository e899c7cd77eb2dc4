"""From trajectories to (context, target) pairs, batched as padded tensors with lengths.

Conventions (used throughout flowbelief): batch first; a context is a padded sequence
``[B, T, F]`` with ``lengths [B]`` (padding is zeros and never read), an optional
``query [B, Q]`` (e.g. the requested target time), and a target ``[B, D]``. Everything is
in physical units; standardization happens inside the models (see ``Standardizer``).

Tasks:

- ``temporal``: context = the time ``t`` (``F = 1``, ``T = 1``); target = the true position.
  Time stamps below ``min_time`` (default 0.25 s) are left out: the deterministic start
  makes ``t = 0`` and ``t = 0.1`` exact point masses and ``t = 0.2`` a line (``y = 0``
  exactly), so their likelihood is unbounded and training on them is unstable.
- ``history`` (paper Table II): for kept points ``0..m-1`` of a trajectory and each
  ``j >= min_history``, context = ``(obs..., t)`` of kept points ``0..j-1`` (or the last
  ``window`` of them), target = the true position of kept point ``j``; its time is unknown
  unless ``known_time`` is set, in which case ``query = t_j``.
- ``filter``: context = kept points ``0..j`` (``j + 1 >= min_history``), target = the true
  position at the last observation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from flowbelief.datasets import DatasetError, TrajectoryDataset
from flowbelief.schema import from_dict

__all__ = [
    "Batch",
    "Standardizer",
    "TaskConfig",
    "TaskData",
    "build_task",
    "slow_pairs",
    "standardizer_from_moments",
]

KINDS = ("temporal", "history", "filter")


@dataclass(frozen=True)
class TaskConfig:
    """What to predict from what.

    Args:
        kind: ``temporal``, ``history`` or ``filter``.
        window: keep only the last ``window`` context points (``None``: the whole history;
            5 reproduces the published transformer's view).
        known_time: history task only: give the target's time as ``query``.
        min_history: the smallest context length (published: 5).
        target: state columns to predict.
        min_time: temporal task only: leave out time stamps below this (seconds).
    """

    kind: str = "history"
    window: int | None = None
    known_time: bool = False
    min_history: int = 5
    target: tuple[str, ...] = ("x", "y")
    min_time: float = 0.25

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown task {self.kind!r}; expected one of {KINDS}")
        if self.window is not None and (not isinstance(self.window, int) or self.window < 1):
            raise ValueError(f"window must be a positive integer or None, got {self.window!r}")
        if not isinstance(self.min_history, int) or self.min_history < 1:
            raise ValueError(f"min_history must be a positive integer, got {self.min_history!r}")
        if self.known_time and self.kind != "history":
            raise ValueError("known_time applies to the history task only")
        object.__setattr__(self, "target", tuple(self.target))
        if not self.target:
            raise ValueError("target needs at least one state column")

    @property
    def sequence(self) -> bool:
        """Whether the context is an observation sequence (history, filter)."""
        return self.kind != "temporal"

    def to_dict(self) -> dict:
        values = dataclasses.asdict(self)
        values["target"] = list(self.target)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> TaskConfig:
        return from_dict(cls, values, "task options")


@dataclass
class Batch:
    """A padded mini-batch: context ``[B, T, F]``, lengths ``[B]``, query ``[B, Q]`` or None,
    target ``[B, D]``."""

    context: torch.Tensor
    lengths: torch.Tensor
    query: torch.Tensor | None
    target: torch.Tensor

    def __len__(self) -> int:
        return self.target.shape[0]

    def to(self, device: torch.device | str) -> Batch:
        """The same batch on ``device`` (itself when already there)."""
        device = torch.device(device)
        if self.target.device == device:
            return self
        return Batch(*(None if t is None else t.to(device)
                       for t in (self.context, self.lengths, self.query, self.target)))


@dataclass
class Standardizer:
    """Affine maps ``(value - loc) / scale`` for the target and the context features.

    The published recipe: positions and observations standardized by the observations'
    mean and std, time left as it is. Temporal task: the target by its own mean and std,
    and the time context by the training times' mean and std.
    Arrays: ``target_loc``/``target_scale`` ``(D,)``, ``context_loc``/``context_scale``
    ``(F,)``, ``query_loc``/``query_scale`` ``(Q,)``.
    """

    target_loc: np.ndarray
    target_scale: np.ndarray
    context_loc: np.ndarray
    context_scale: np.ndarray
    query_loc: np.ndarray
    query_scale: np.ndarray

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> Standardizer:
        return cls(**{k: np.asarray(v, dtype=np.float64) for k, v in values.items()})

    def log_scale(self) -> float:
        """``sum(log target_scale)``: physical log-density = standardized - this."""
        return float(np.log(self.target_scale).sum())


@dataclass
class TaskData:
    """All (context, target) pairs of a task on one dataset, as contiguous tensors.

    Attributes:
        config: the task.
        features: ``(N, F)`` per-point context features (float32, physical units).
        starts, lengths: ``(P,)`` the context of pair ``p`` is ``features[starts[p]:
            starts[p] + lengths[p]]``.
        targets: ``(P, D)`` float32 targets.
        query: ``(P, Q)`` or None.
        trajectory: ``(P,)`` trajectory index of each pair; ``target_time``: ``(P,)``.
        feature_names, observation_dim.
    """

    config: TaskConfig
    features: torch.Tensor
    starts: torch.Tensor
    lengths: torch.Tensor
    targets: torch.Tensor
    query: torch.Tensor | None
    trajectory: np.ndarray
    target_time: np.ndarray
    target_index: np.ndarray
    feature_names: tuple[str, ...]
    observation_dim: int

    def __len__(self) -> int:
        return int(self.targets.shape[0])

    @property
    def target_dim(self) -> int:
        return int(self.targets.shape[1])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def query_dim(self) -> int:
        return 0 if self.query is None else int(self.query.shape[1])

    def batch(self, index: torch.Tensor | np.ndarray | None = None) -> Batch:
        """Gather pairs ``index`` (default: all) into a padded ``Batch`` (vectorized)."""
        if index is None:
            index = torch.arange(len(self))
        index = torch.as_tensor(index, dtype=torch.long)
        lengths = self.lengths[index]
        width = int(lengths.max()) if index.numel() else 1
        steps = torch.arange(width)
        rows = self.starts[index, None] + steps
        mask = steps < lengths[:, None]
        rows = torch.where(mask, rows, torch.zeros_like(rows))
        context = self.features[rows] * mask[..., None]
        query = None if self.query is None else self.query[index]
        return Batch(context, lengths, query, self.targets[index])

    def subset(self, index: np.ndarray | torch.Tensor) -> TaskData:
        """The pairs ``index`` only (same features; contexts are shared, not copied)."""
        index = torch.as_tensor(np.asarray(index), dtype=torch.long)
        picked = index.numpy()
        return TaskData(
            config=self.config, features=self.features, starts=self.starts[index],
            lengths=self.lengths[index], targets=self.targets[index],
            query=None if self.query is None else self.query[index],
            trajectory=self.trajectory[picked], target_time=self.target_time[picked],
            target_index=self.target_index[picked], feature_names=self.feature_names,
            observation_dim=self.observation_dim)

    def iterate(self, batch_size: int) -> list[torch.Tensor]:
        """Consecutive index chunks covering every pair once (for evaluation)."""
        return list(torch.arange(len(self)).split(batch_size))

    def fit_standardizer(self, dataset: TrajectoryDataset) -> Standardizer:
        """The published standardization, fitted on this (training) data."""
        targets = self.targets.double().numpy()
        if self.config.sequence:  # column by column (the summation order of version 0.1)
            moments = (np.array([c.mean() for c in targets.T]),
                       np.array([c.std() for c in targets.T]))
        else:
            moments = (targets.mean(axis=0), targets.std(axis=0))
        return standardizer_from_moments(
            self.config, self.feature_dim, self.query_dim, dataset.observation_names,
            observations=(dataset.observations.mean(axis=0), dataset.observations.std(axis=0)),
            targets=moments,
            target_time=(self.target_time.mean(), self.target_time.std()))


def standardizer_from_moments(
    config: TaskConfig, feature_dim: int, query_dim: int, observation_names: Sequence[str],
    observations: tuple[np.ndarray, np.ndarray], targets: tuple[np.ndarray, np.ndarray],
    target_time: tuple[float, float],
) -> Standardizer:
    """The published standardization from the training data's means and (population) stds.

    Args:
        observations: mean and std ``(O,)`` of the observations of every training point.
        targets: mean and std ``(D,)`` of the task's targets.
        target_time: mean and std of the targets' times (the temporal task's context).
    """
    f, q = feature_dim, query_dim
    context_loc, context_scale = np.zeros(f), np.ones(f)
    if config.sequence:
        loc, scale = observations
        o = len(loc)
        context_loc[:o], context_scale[:o] = loc, scale
        names = list(observation_names)
        target_loc, target_scale = [], []
        for i, column in enumerate(config.target):
            # a state column observed directly shares the observation's scaling
            match = f"obs_{column}"
            k = names.index(match) if match in names else None
            target_loc.append(loc[k] if k is not None else targets[0][i])
            target_scale.append(scale[k] if k is not None else targets[1][i])
        target_loc, target_scale = np.array(target_loc), np.array(target_scale)
    else:
        target_loc, target_scale = np.asarray(targets[0]), np.asarray(targets[1])
        # the time context is standardized too, so the network never sees raw t = 15
        context_loc[0], context_scale[0] = target_time
    target_scale = np.where(target_scale > 0, target_scale, 1.0)
    context_scale = np.where(context_scale > 0, context_scale, 1.0)
    return Standardizer(target_loc, target_scale, context_loc, context_scale,
                        np.zeros(q), np.ones(q))


def build_task(dataset: TrajectoryDataset, config: TaskConfig) -> TaskData:
    """All (context, target) pairs of ``config`` on ``dataset``, built with vectorized indexing.

    Raises:
        DatasetError: the dataset lacks the target columns or yields no pair.
    """
    target_cols = dataset.state_index(*config.target)
    lengths = dataset.lengths
    offsets = dataset.offsets
    if config.kind == "temporal":
        rows = np.nonzero(dataset.times >= config.min_time)[0]
        features = dataset.times[:, None]
        starts, ctx_len, target_rows = rows, np.ones_like(rows), rows
        names: tuple[str, ...] = ("t",)
    else:
        first_j = config.min_history if config.kind == "history" else config.min_history - 1
        counts = np.maximum(lengths - first_j, 0)
        traj = np.repeat(np.arange(len(dataset)), counts)
        rank = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        j = first_j + rank  # index within the trajectory of the target point
        target_rows = offsets[traj] + j
        end = j if config.kind == "history" else j + 1  # context = points [begin, end)
        begin = end - config.window if config.window is not None else np.zeros_like(end)
        begin = np.maximum(begin, 0)
        starts = offsets[traj] + begin
        ctx_len = end - begin
        features = np.concatenate([dataset.observations, dataset.times[:, None]], axis=1)
        names = tuple(dataset.observation_names) + ("t",)
    if len(target_rows) == 0:
        raise DatasetError(
            f"the {config.kind} task yields no (context, target) pair on this dataset "
            f"({dataset.summary()}); trajectories need at least {config.min_history + 1} points"
        )
    query = None
    if config.known_time:
        query = torch.as_tensor(dataset.times[target_rows, None], dtype=torch.float32)
    return TaskData(
        config=config,
        features=torch.as_tensor(features, dtype=torch.float32).contiguous(),
        starts=torch.as_tensor(starts, dtype=torch.long),
        lengths=torch.as_tensor(ctx_len, dtype=torch.long),
        targets=torch.as_tensor(dataset.states[target_rows][:, target_cols],
                                dtype=torch.float32).contiguous(),
        query=query,
        trajectory=dataset.trajectory_ids[target_rows],
        target_time=dataset.times[target_rows],
        target_index=np.asarray(target_rows),
        feature_names=names,
        observation_dim=0 if config.kind == "temporal" else dataset.observations.shape[1],
    )


def slow_pairs(dataset: TrajectoryDataset, config: TaskConfig) -> list[tuple]:
    """A per-trajectory loop that builds the same pairs as ``build_task`` (for tests).

    Returns:
        A list of ``(context (L, F), target (D,), query or None)`` in ``build_task``'s order.
    """
    cols = dataset.state_index(*config.target)
    out = []
    for m in range(len(dataset)):
        traj = dataset[m]
        if config.kind == "temporal":
            for i, t in enumerate(traj.times):
                if t >= config.min_time:
                    out.append((np.array([[t]]), traj.states[i, cols], None))
            continue
        for j in range(len(traj.times)):
            if config.kind == "history":
                if j < config.min_history:
                    continue
                hist = slice(0, j)
            else:
                if j + 1 < config.min_history:
                    continue
                hist = slice(0, j + 1)
            ctx = np.concatenate([traj.observations[hist], traj.times[hist, None]], axis=1)
            if config.window is not None:
                ctx = ctx[-config.window:]
            query = np.array([traj.times[j]]) if config.known_time else None
            out.append((ctx, traj.states[j, cols], query))
    return out
