"""The public ``load(run_dir)`` API: a trained estimator with its run configuration.

Every estimator (the flow, and the baselines) offers the contract of ``flowbelief.contract``
(``predict(batch) -> torch distribution``, batch ``[B]``, event ``[D]``, physical units;
``belief(context, lengths, query) -> Belief``; ``checkpoint() -> dict``; ``input_spec``,
what it takes) and is built and rebuilt through its ``kind`` in ``flowbelief.registry``. An
``TrainedEstimator`` wraps a trained one with its run configuration and turns raw histories into
``Belief`` objects; it uses nothing of the estimator but the contract.
"""

from __future__ import annotations

__all__ = [
    "TrainedEstimator",
    "build_model",
    "load",
    "model_from_checkpoint",
    "register",
]

from pathlib import Path

import torch

from flowbelief import registry
from flowbelief.belief import Belief
from flowbelief.belief_sources import DistributionSource
from flowbelief.config import ConfigError, RunConfig, load_config
from flowbelief.contract import Estimator
from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.errors import RunError, TrainingError
from flowbelief.files import read_checkpoint, read_json
from flowbelief.models.base import ModelSpec
from flowbelief.online import StreamingFilter
from flowbelief.registry import register
from flowbelief.runs.binding import check_key
from flowbelief.validation import InputError, as_device, as_numbers


def build_model(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
                vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
                ) -> Estimator:
    """A fresh estimator of ``spec.kind`` sized for ``data`` (the task built on the training
    trajectories ``dataset``, which fitted classical filters need)."""
    return registry.build(spec, data, standardizer, vehicle, dataset=dataset)


def model_from_checkpoint(data: dict, standardizer: Standardizer | None = None) -> Estimator:
    """Rebuild an estimator from its checkpoint data (dispatching on ``kind``), with its
    run's ``standardizer`` (which a classical filter checks its inputs against)."""
    try:
        return registry.from_checkpoint(data, standardizer)
    except registry.UnknownKind as error:
        raise RunError(str(error)) from None


class TrainedEstimator:
    """A trained estimator with its configuration: raw histories in, beliefs out.

    Attributes:
        model: the estimator (``flowbelief.contract.Estimator``).
        config: the run configuration.
        task: the task it was trained for.
        standardizer: the training data's standardization (for standardized scores).
        run_dir: where it was loaded from (or None).
        data: what it was trained on (``RUN_DIR/data.json``: column names, sizes), if known.
    """

    def __init__(self, model: Estimator, config: RunConfig, standardizer: Standardizer,
                 run_dir: Path | None = None, data: dict | None = None) -> None:
        self.model = model.eval()
        self.config = config
        self.task: TaskConfig = config.task
        self.standardizer = standardizer
        self.run_dir = run_dir
        self.data = dict(data or {})
        self._device = torch.device("cpu")

    @property
    def device(self) -> torch.device:
        """Where the estimator's beliefs live (and a learned model computes)."""
        return self._device

    def to(self, device: str | torch.device) -> TrainedEstimator:
        """Move the estimator to ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``,
        ``"meta"``); returns itself.

        Raises:
            InputError: a device that does not exist here.
        """
        device = as_device(device)
        if self.model.learned:  # a classical filter computes on the CPU
            self.model.to(device)
        self._device = device
        return self

    @property
    def observation_dim(self) -> int:
        """The number of values in one observation."""
        return len(self.standardizer.context_loc) - 1

    @property
    def observation_names(self) -> tuple[str, ...]:
        """The observation columns a history holds, in order (the training data's names;
        ``obs_x, obs_y`` for runs that predate ``data.json``)."""
        names = self.data.get("observation_names")
        if names and len(names) == self.observation_dim:
            return tuple(names)
        if self.observation_dim == 2:
            return ("obs_x", "obs_y")
        return tuple(f"obs_{i}" for i in range(self.observation_dim))

    @property
    def time_name(self) -> str:
        """The time column's name in the training data (``time`` unless imported)."""
        return str(self.data.get("time_name", "time"))

    def predict(self, batch: Batch) -> torch.distributions.Distribution:
        """The model's beliefs for a ``Batch`` (no gradients), on ``device`` (the batch
        is moved there, or to the CPU for a classical filter)."""
        with torch.inference_mode():
            dist = self.model.predict(batch.to(self.model.device))
            if self.model.device.type == self.device.type:
                return dist
            return DistributionSource(dist).to(self.device, None).distribution(None)

    def _history(self, times: object, observations: object) -> tuple[torch.Tensor, int]:
        """A raw history checked by the model's ``input_spec``, cut to the task's window:
        the context ``[T, F]`` and its length."""
        context = self.model.input_spec.history(times, observations)
        if self.task.window is not None:
            context = context[-self.task.window:]
        return torch.as_tensor(context, dtype=torch.float32), context.shape[0]

    def _query(self, at: object, last_time: float) -> float | None:
        """The target time ``at`` for a history ending at ``last_time``, checked by the
        model's ``input_spec``."""
        return self.model.input_spec.target_time(at, last_time)

    def belief(self, times: object, observations: object = None, at: float | None = None,
               samples: int = 4096, seed: int = 0) -> Belief:
        """The belief for one history (or, for the temporal task, one time).

        Args:
            times: ``(T,)`` observation times (s), strictly increasing; for the temporal task
                the requested time ``t`` (a number).
            observations: ``(T, O)`` observations (physical units); None for temporal.
            at: the target time, for models trained with ``known_time``.
            samples: size of the belief's Monte-Carlo sample.
            seed: seed of that sample.

        Raises:
            InputError: a history or argument the model cannot take, named in the message.
        """
        if not self.task.sequence:
            if observations is not None:
                raise InputError("the temporal task's belief takes a time only")
            if at is not None:
                raise InputError("the temporal task's belief takes its time as the first "
                                 "argument: drop at=")
            if times is None:
                raise InputError("the temporal task needs one finite time, got None")
            t = float(as_numbers(times, "the time", ndim=0))
            batch = Batch(torch.tensor([[[t]]]), torch.tensor([1]), None,
                          torch.zeros(1, self.task.target_dim))
        else:
            if observations is None:
                raise InputError("a history belief needs times and observations")
            context, length = self._history(times, observations)
            query = self._query(at, float(context[-1, -1]))
            batch = Batch(context[None], torch.tensor([length]),
                          None if query is None else torch.tensor([[query]]),
                          torch.zeros(1, self.task.target_dim))
        return self._belief(batch, single=True, samples=samples, seed=seed)

    def beliefs(self, histories: list[tuple[object, object]], at: list[float] | None = None,
                samples: int = 4096, seed: int = 0) -> Belief:
        """One batched belief for many histories ``[(times, observations), ...]``.

        Raises:
            InputError: no histories, or one the model cannot take (its index is named).
        """
        if not self.task.sequence:
            raise InputError("for the temporal task, call belief(t) per time")
        if isinstance(histories, str | bytes) or not hasattr(histories, "__len__"):
            raise InputError(f"histories must be a list of (times, observations) pairs, got "
                             f"{type(histories).__name__}")
        if len(histories) == 0:
            raise InputError("no histories given")
        if self.task.known_time:
            if at is None or isinstance(at, str | bytes) or not hasattr(at, "__len__") or \
                    len(at) != len(histories):
                raise InputError("this model needs one target time per history (at=[...])")
        elif at is not None:
            raise InputError("this model was trained without a target time: drop at=")
        parts, queries = [], []
        for i, history in enumerate(histories):
            try:
                times, observations = history
            except (TypeError, ValueError):
                raise InputError(f"history {i} must be a (times, observations) pair") from None
            try:
                parts.append(self._history(times, observations))
                if at is not None:
                    queries.append(self._query(at[i], float(parts[-1][0][-1, -1])))
            except InputError as error:
                raise InputError(f"history {i}: {error}") from None
        width = max(n for _, n in parts)
        context = torch.zeros(len(parts), width, parts[0][0].shape[1])
        for i, (c, n) in enumerate(parts):
            context[i, :n] = c
        lengths = torch.tensor([n for _, n in parts])
        query = torch.tensor(queries, dtype=torch.float32)[:, None] if queries else None
        batch = Batch(context, lengths, query, torch.zeros(len(parts), self.task.target_dim))
        return self._belief(batch, single=False, samples=samples, seed=seed)

    def stream(self, tracks: int | list = 1, samples: int = 1000,
               max_history: int | None = None, compile: bool = False) -> StreamingFilter:
        """A streaming filter over ``tracks`` (a count, or names): ``update(t, z)``,
        ``predict(t)``, ``belief()``, ``reset()``, ``state_dict()`` (see
        ``flowbelief.online.StreamingFilter``)."""
        return StreamingFilter(self, tracks=tracks, samples=samples, max_history=max_history,
                               compile=compile)

    def _belief(self, batch: Batch, single: bool, samples: int, seed: int) -> Belief:
        """The model's checked belief for ``batch``, on ``device`` (computed on the model's
        own device, and moved)."""
        batch = batch.to(self.model.device)
        belief = self.model.belief(batch.context, batch.lengths, batch.query, single=single,
                                   samples=samples, seed=seed)
        return belief if belief.device.type == self.device.type else belief.to(self.device)


def load(run_dir: str | Path, unfinished: bool = False,
         device: str | torch.device | None = None) -> TrainedEstimator:
    """Load a trained run: ``flowbelief.load("runs/lstm")``.

    Uses weights-only deserialization: no code is executed from the files. Every file is
    checked (format, version, checksum) before it is used.

    Args:
        run_dir: a run directory written by ``flowbelief train``.
        unfinished: also load a run whose training was interrupted (its best model so
            far); by default such a run is refused, so that it is never taken for a
            finished one.
        device: where to serve it (``"cuda"``, ``"cuda:1"``, ``"mps"``; default the CPU):
            see ``TrainedEstimator.to``.

    Raises:
        RunError: the directory, its configuration or its model is missing, unfinished,
            corrupt, from an incompatible version or another run's (its run key,
            ``flowbelief.runs.binding``), named in the message.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    for name in ("config.toml", "model.pt", "standardizer.json"):
        if not (run_dir / name).exists():
            raise RunError(f"{run_dir}: {name} is missing (an unfinished or foreign run? "
                           "'flowbelief train ... --resume' continues an interrupted one)")
    if not unfinished and not (run_dir / "metrics.json").exists():
        raise RunError(f"{run_dir}: the run is unfinished (no metrics.json: its training was "
                       f"interrupted); 'flowbelief train --resume --out {run_dir}' finishes it")
    try:
        config = load_config(run_dir / "config.toml")
    except ConfigError as error:
        raise RunError(str(error)) from None
    try:
        values = read_json(run_dir / "standardizer.json")
    except ValueError as error:
        raise RunError(str(error)) from None
    try:
        standardizer = Standardizer.from_dict(values)
    except (ValueError, TypeError) as error:
        raise RunError(f"{run_dir / 'standardizer.json'}: not a standardizer ({error})"
                       ) from None
    described = {}
    if (run_dir / "data.json").exists():
        try:
            described = read_json(run_dir / "data.json")
        except ValueError as error:
            raise RunError(str(error)) from None
    try:
        data = read_checkpoint(run_dir / "model.pt")
    except (TrainingError, ValueError) as error:
        raise RunError(_named(run_dir / "model.pt", error)) from None
    check_key(run_dir / "model.pt", data, described.get("run_key"))  # not another run's
    try:
        model = model_from_checkpoint(data, standardizer)
    except (TrainingError, ValueError, KeyError, TypeError, AttributeError,
            RuntimeError) as error:
        raise RunError(_named(run_dir / "model.pt", error)) from None
    estimator = TrainedEstimator(model, config, standardizer, run_dir, described)
    if device is not None:
        try:
            estimator.to(device)
        except InputError as error:
            raise RunError(f"{run_dir}: {error}") from None
    return estimator


def _named(path: Path, error: BaseException) -> str:
    """``error``'s message, beginning with ``path`` (a file that could not be used)."""
    message = error.args[0] if error.args and isinstance(error.args[0], str) else \
        f"{type(error).__name__}: {error}"
    return message if message.startswith(str(path)) else f"{path}: {message}"
