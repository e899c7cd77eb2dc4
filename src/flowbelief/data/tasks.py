"""From trajectories to (context, target) pairs, batched as padded tensors with lengths.

Conventions (used throughout flowbelief): batch first; a context is a padded sequence
``[B, T, F]`` with ``lengths [B]`` (padding is zeros and never read), an optional
``query [B, Q]`` (e.g. the requested target time), and a target ``[B, D]``. Everything is
in physical units; standardization happens inside the models (see ``Standardizer``).

What a pair is depends on the task's kind (``flowbelief.tasks``: ``temporal``, ``history``,
with or without a known target time, ``filter``, ``trajectory``, or one registered with
``flowbelief.tasks.register``): ``build_task`` asks the kind for its pairs, as rows of the
dataset, and gathers them into tensors.

The target is a list of column names (``target``): state columns, or for the history and
temporal tasks observation columns too (the history task then forecasts the next
observation, as for recorded data without true states). Left empty, it is the dataset's
``default_target()``: the position ``("x", "y")`` of the vehicle data, the imported states,
or the observations themselves when there are no states.
"""

from __future__ import annotations

__all__ = [
    "Batch",
    "NoPairsError",
    "Standardizer",
    "TaskConfig",
    "TaskData",
    "build_task",
    "fit_inputs",
    "standardizer_from_moments",
]

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from flowbelief.angles import checked_dims, wrap_array, wrap_dims
from flowbelief.data.inputs import InputConfig, input_values, reference_columns
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.tasks import TaskConfig


class NoPairsError(DatasetError):
    """The task yields no (context, target) pair on the dataset (its trajectories are too
    short, or have no point at the horizon)."""


@dataclass
class Batch:
    """A padded mini-batch: context ``[B, T, F]``, lengths ``[B]``, query ``[B, Q]`` or None,
    target ``[B, D]``.

    ``sequence`` (``[B]`` or None) says which contexts are prefixes of one sequence: rows
    with the same id are identical on their common steps (pairs of one trajectory, whose
    histories nest). A causal conditioner may then run once per sequence instead of once
    per row (``Conditioner.forward_prefixes``); None promises nothing.

    ``target_time`` (``[B]`` float64 or None) is the target's time stamp, part of the label
    like ``target``: a model that mixes over an unknown target time (``gap-flow``) trains
    on it; no model's prediction may read it.
    """

    context: torch.Tensor
    lengths: torch.Tensor
    query: torch.Tensor | None
    target: torch.Tensor
    sequence: torch.Tensor | None = None
    target_time: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.target.shape[0]

    def to(self, device: torch.device | str) -> Batch:
        """The same batch on ``device`` (itself when already there)."""
        device = torch.device(device)
        if self.target.device == device:
            return self
        return Batch(*(None if t is None else t.to(device)
                       for t in (self.context, self.lengths, self.query, self.target,
                                 self.sequence, self.target_time)))


@dataclass
class Standardizer:
    """Affine maps ``(value - loc) / scale`` for the target and the context features.

    The published recipe: positions and observations standardized by the observations'
    mean and std, time left as it is. Temporal task: the target by its own mean and std,
    and the time context by the training times' mean and std.
    Arrays: ``target_loc``/``target_scale`` ``(D,)``, ``context_loc``/``context_scale``
    ``(F,)``, ``query_loc``/``query_scale`` ``(Q,)``. The standardized log-likelihood is
    reported in ``target_scale``'s units.

    The inputs a model derives (``flowbelief.data.inputs``) have their own maps: ``delta_loc``/
    ``delta_scale`` ``(F,)`` for the step differences, ``head_loc``/``head_scale`` ``(D,)``
    for the target relative to its reference (what the model's head sees), ``ahead_loc``/
    ``ahead_scale`` ``(Q,)`` for the time ahead of the last observation. Left out, they are
    the identity, ``target_*`` and ``query_*`` (the published models' view).

    ``circular``: the target's circular dimensions (angles, ``flowbelief.angles``). They are
    never standardized: whatever is given, their ``target_*`` and ``head_*`` maps are the
    identity (location 0, scale 1), so a belief over them stays on ``[-pi, pi)``. Saved
    only where there are some (files without it load with none).
    """

    target_loc: np.ndarray
    target_scale: np.ndarray
    context_loc: np.ndarray
    context_scale: np.ndarray
    query_loc: np.ndarray
    query_scale: np.ndarray
    delta_loc: np.ndarray | None = None
    delta_scale: np.ndarray | None = None
    head_loc: np.ndarray | None = None
    head_scale: np.ndarray | None = None
    ahead_loc: np.ndarray | None = None
    ahead_scale: np.ndarray | None = None
    circular: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.circular = checked_dims(self.circular, np.shape(self.target_loc)[0])
        self.target_loc, self.target_scale = _identity_on(self.target_loc, self.target_scale,
                                                          self.circular)
        f = np.shape(self.context_loc)[0]
        defaults = {"delta_loc": np.zeros(f), "delta_scale": np.ones(f),
                    "head_loc": self.target_loc, "head_scale": self.target_scale,
                    "ahead_loc": self.query_loc, "ahead_scale": self.query_scale}
        for name, value in defaults.items():
            if getattr(self, name) is None:
                setattr(self, name, np.array(value, dtype=np.float64))
        self.head_loc, self.head_scale = _identity_on(self.head_loc, self.head_scale,
                                                      self.circular)

    @classmethod
    def arrays(cls) -> tuple[str, ...]:
        """The names of its arrays (every field but ``circular``)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name != "circular")

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        values = {k: np.asarray(getattr(self, k)).tolist() for k in self.arrays()}
        if self.circular:  # without: the file as before circular targets
            values["circular"] = list(self.circular)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> Standardizer:
        """The inverse of ``to_dict`` (checked)."""
        values = dict(values)
        circular = tuple(int(c) for c in values.pop("circular", ()))
        return cls(**{k: np.asarray(v, dtype=np.float64) for k, v in values.items()},
                   circular=circular)

    def log_scale(self) -> float:
        """``sum(log target_scale)``: physical log-density = standardized - this."""
        return float(np.log(self.target_scale).sum())


def _identity_on(loc: np.ndarray, scale: np.ndarray, dims: tuple[int, ...]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``loc`` and ``scale`` with location 0 and scale 1 on ``dims`` (new arrays when
    changed; ``loc`` and ``scale`` themselves without ``dims``)."""
    if not dims:
        return loc, scale
    loc, scale = np.array(loc, np.float64), np.array(scale, np.float64)
    loc[list(dims)], scale[list(dims)] = 0.0, 1.0
    return loc, scale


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
        skipped: how many trajectories of the dataset gave no pair (too short for the
            task, or no point at the horizon).
        dataset: the trajectories the pairs were built from (for ``fit_standardizer``).
        circular: the target's circular dimensions (indices into its ``D`` values: the
            columns the dataset's ``metadata["angles"]`` names), whose targets are wrapped
            to ``[-pi, pi)``.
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
    skipped: int = 0
    dataset: TrajectoryDataset | None = dataclasses.field(default=None, repr=False)
    circular: tuple[int, ...] = ()

    def __len__(self) -> int:
        return int(self.targets.shape[0])

    @property
    def target_dim(self) -> int:
        """``D``, the target's length."""
        return int(self.targets.shape[1])

    @property
    def feature_dim(self) -> int:
        """``F``, the features per context point."""
        return int(self.features.shape[1])

    @property
    def query_dim(self) -> int:
        """``Q``, the query's length (0: none)."""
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
        # contexts are slices from their start row: equal starts nest as prefixes
        return Batch(context, lengths, query, self.targets[index], self.starts[index],
                     torch.as_tensor(self.target_time[index.numpy()], dtype=torch.float64))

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
            observation_dim=self.observation_dim, skipped=self.skipped, dataset=self.dataset,
            circular=self.circular)

    def draw(self, batch_size: int, iteration: int, generator: torch.Generator,
             seed: int = 0) -> torch.Tensor:
        """``(batch_size,)`` the pairs of training step ``iteration``: uniform, with
        replacement, from ``generator`` (the step and the seed do not matter in memory)."""
        return torch.randint(len(self), (batch_size,), generator=generator)

    def fit_standardizer(self, dataset: TrajectoryDataset | None = None,
                         inputs: InputConfig | None = None) -> Standardizer:
        """The published standardization, fitted on this (training) data and ``dataset``,
        its trajectories (by default the ones it was built from); with ``inputs``, also the
        maps of the inputs a model derives (``flowbelief.data.inputs``).

        Sequence tasks: observations by their mean and std; a target column that is an
        observation, or is observed directly (state ``x`` observed as ``obs_x``), shares the
        observation's scaling, the others get their own. The time feature (and the
        ``known_time`` query) is left as it is for simulated data, as published, and
        standardized by the training times' mean and std for imported data
        (``metadata["layout"] == "imported"``), whose clock may read anything.
        """
        dataset = self.dataset if dataset is None else dataset
        if dataset is None:
            raise ValueError("fit_standardizer needs the trajectories this data was built from")
        targets = self.targets.double().numpy()
        if self.config.sequence:  # column by column (the summation order of version 0.1)
            moments = (np.array([c.mean() for c in targets.T]),
                       np.array([c.std() for c in targets.T]))
        else:
            moments = (targets.mean(axis=0), targets.std(axis=0))
        times = None
        if dataset.metadata.get("layout") == "imported":
            times = (float(dataset.times.mean()), float(dataset.times.std()))
        base = standardizer_from_moments(
            self.config, self.feature_dim, self.query_dim, dataset.observation_names,
            observations=(dataset.observations.mean(axis=0), dataset.observations.std(axis=0)),
            targets=moments,
            target_time=(self.target_time.mean(), self.target_time.std()), times=times,
            circular=self.circular)
        if inputs is None or not self.config.sequence:
            return base
        first = np.zeros(len(self.features), bool)
        first[dataset.offsets[:-1][dataset.lengths > 0]] = True
        values = self.input_values(first, dataset.observation_names)
        return fit_inputs(base, inputs, {k: (v.mean(axis=0), v.std(axis=0))
                                         for k, v in values.items()},
                          (float(dataset.times.mean()), float(dataset.times.std())))

    def input_values(self, first: np.ndarray, observation_names: Sequence[str]
                     ) -> dict[str, np.ndarray]:
        """``flowbelief.data.inputs.input_values`` of this data (``first``: ``(R,)`` whether each
        feature row begins its trajectory)."""
        return input_values(
            self.features.numpy(), first, (self.starts + self.lengths - 1).numpy(),
            self.targets.numpy(), None if self.query is None else self.query.numpy(),
            reference_columns(self.config.target_columns, observation_names, self.circular))


def fit_inputs(base: Standardizer, inputs: InputConfig,
               moments: dict[str, tuple[np.ndarray, np.ndarray]], times: tuple[float, float]
               ) -> Standardizer:
    """``base`` with the maps of the derived inputs fitted (sequence tasks).

    Args:
        base: the published standardization.
        inputs: what the model derives.
        moments: mean and std of ``inputs.input_values``' ``deltas``, ``residual`` and
            (with a query) ``ahead``.
        times: mean and std of the times of every training point.
    """
    def positive(scale: np.ndarray) -> np.ndarray:
        scale = np.asarray(scale, np.float64)
        return np.where(scale > 0, scale, 1.0)

    maps = {"context_loc": np.array(base.context_loc, np.float64),
            "context_scale": np.array(base.context_scale, np.float64)}
    if inputs.deltas:
        maps["delta_loc"] = np.asarray(moments["deltas"][0], np.float64)
        maps["delta_scale"] = positive(moments["deltas"][1])
    if inputs.reference == "last":
        maps["head_loc"] = np.asarray(moments["residual"][0], np.float64)
        maps["head_scale"] = positive(moments["residual"][1])
    if inputs.time == "relative":
        maps["context_loc"][-1], maps["context_scale"][-1] = times[0], positive(times[1])
        if "ahead" in moments:
            maps["ahead_loc"] = np.asarray(moments["ahead"][0], np.float64)
            maps["ahead_scale"] = positive(moments["ahead"][1])
    # a new Standardizer: the identity on circular dimensions holds for the head's map too
    return dataclasses.replace(base, **maps)


def standardizer_from_moments(
    config: TaskConfig, feature_dim: int, query_dim: int, observation_names: Sequence[str],
    observations: tuple[np.ndarray, np.ndarray], targets: tuple[np.ndarray, np.ndarray],
    target_time: tuple[float, float], times: tuple[float, float] | None = None,
    circular: Sequence[int] = (),
) -> Standardizer:
    """The published standardization from the training data's means and (population) stds.

    Args:
        config: the resolved task (its target named).
        observations: mean and std ``(O,)`` of the observations of every training point.
        targets: mean and std ``(D,)`` of the task's targets.
        target_time: mean and std of the targets' times (the temporal task's context).
        times: mean and std of the times of every training point, to standardize the time
            feature and the ``known_time`` query of sequence tasks (imported data); None
            leaves them as they are (simulated data, as published).
        circular: the target's circular dimensions (left unstandardized).
    """
    f, q = feature_dim, query_dim
    context_loc, context_scale = np.zeros(f), np.ones(f)
    query_loc, query_scale = np.zeros(q), np.ones(q)
    if config.sequence:
        loc, scale = observations
        o = len(loc)
        context_loc[:o], context_scale[:o] = loc, scale
        if times is not None:
            context_loc[-1], context_scale[-1] = times
            query_loc[:], query_scale[:] = times
        target_loc, target_scale = [], []
        # a target that is an observation column, or a state column observed directly,
        # shares the observation's scaling
        for i, k in enumerate(reference_columns(config.target_columns, observation_names,
                                                circular)):
            target_loc.append(loc[k] if k >= 0 else targets[0][i])
            target_scale.append(scale[k] if k >= 0 else targets[1][i])
        target_loc, target_scale = np.array(target_loc), np.array(target_scale)
    else:
        target_loc, target_scale = np.asarray(targets[0]), np.asarray(targets[1])
        # the time context is standardized too, so the network never sees raw t = 15
        context_loc[0], context_scale[0] = target_time
    target_scale = np.where(target_scale > 0, target_scale, 1.0)
    context_scale = np.where(context_scale > 0, context_scale, 1.0)
    query_scale = np.where(query_scale > 0, query_scale, 1.0)
    return Standardizer(target_loc, target_scale, context_loc, context_scale,
                        query_loc, query_scale, circular=tuple(circular))


def build_task(dataset: TrajectoryDataset, config: TaskConfig) -> TaskData:
    """All (context, target) pairs of ``config`` on ``dataset``, built with vectorized indexing.

    The task is first ``resolved`` for the dataset (an empty target becomes the dataset's
    default); ``TaskData.config`` is the resolved task. Its kind gives the pairs
    (``TaskConfig.pairs``), the context features (``context``) and the query (``query``).

    The target's columns that the dataset's ``metadata["angles"]`` names are circular
    (``TaskData.circular``): their values are wrapped to ``[-pi, pi)``.

    Raises:
        DatasetError: the dataset lacks the target columns or has values beyond float32's
            range, or ``metadata["angles"]`` is not a list of its columns; ``NoPairsError``
            (a ``DatasetError``) when it yields no pair.
    """
    config = config.resolved(dataset)
    angles = dataset.angles
    pairs = config.pairs(dataset)
    features, names = config.context(dataset)
    target_rows = pairs.targets
    if len(target_rows) == 0:
        raise NoPairsError(
            f"the {config.kind} task yields no (context, target) pair on this dataset "
            f"({dataset.summary()}); trajectories need at least {config.min_points} points"
            + config.no_pairs_hint())
    target_values = _wrapped(dataset.columns(*config.target), config.target, angles)
    last_rows = target_rows[:, -1] if target_rows.ndim == 2 else target_rows  # final step
    limit = float(np.finfo(np.float32).max)
    for name, values in (("the context features", features), ("the targets", target_values)):
        if values.size and np.abs(values).max() > limit:
            raise DatasetError(f"{name} have values beyond float32's range (|x| > "
                               f"{limit:.3g}), which the models compute in")
    query = config.query(dataset, target_rows)
    skipped = int(np.count_nonzero(np.bincount(pairs.trajectory, minlength=len(dataset)) == 0))
    circular = config.circular_dims(angles)
    targets = torch.as_tensor(target_values[target_rows].reshape(len(target_rows), -1),
                              dtype=torch.float32)
    return TaskData(
        config=config,
        features=torch.as_tensor(features, dtype=torch.float32).contiguous(),
        starts=torch.as_tensor(pairs.starts, dtype=torch.long),
        lengths=torch.as_tensor(pairs.lengths, dtype=torch.long),
        targets=wrap_dims(targets, circular).contiguous(),  # float32 may round up to pi
        query=None if query is None else torch.as_tensor(query, dtype=torch.float32),
        trajectory=pairs.trajectory,  # (P,): a joint target is one pair
        target_time=dataset.times[last_rows],
        target_index=np.asarray(last_rows),
        feature_names=names,
        observation_dim=dataset.observations.shape[1] if config.sequence else 0,
        skipped=skipped,
        dataset=dataset,
        circular=circular,
    )


def _wrapped(values: np.ndarray, columns: Sequence[str], angles: Sequence[str]) -> np.ndarray:
    """``values (N, C)`` of ``columns`` with the angles' columns wrapped to ``[-pi, pi)``
    (``values`` itself when none is an angle; a dataset's values are finite:
    ``TrajectoryDataset.validate`` refuses others)."""
    dims = [i for i, c in enumerate(columns) if c in angles]
    if not dims:
        return values
    values = np.array(values, np.float64)
    values[:, dims] = wrap_array(values[:, dims])
    return values
