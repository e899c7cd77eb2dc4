"""The estimator contract: what every estimator offers, and what trainable and streaming
ones add.

Learned models (``flowbelief.models``) and classical filters (``flowbelief.filters``) meet
here: training, evaluation, the run loader, the streaming filter and export use these types
and nothing else of the estimators they are given.

- ``InputSpec``: the shapes an estimator takes (as sbi's ``condition_shape`` and
  ``input_shape``) and the range of its training data; its ``check`` is the one input
  check every path runs (a batch of contexts, one raw history, one target time).
- ``Estimator``: every estimator. ``predict(batch)`` is a torch distribution with batch
  shape ``[B]`` and event shape ``[D]`` over the target in physical units; ``belief`` is
  the checked ``Belief`` for raw contexts; ``checkpoint()`` is plain data (and tensors)
  that its kind's loader rebuilds it from (``flowbelief.registry``); ``exact_log_prob`` is
  False where ``log_prob`` is a bound; ``learned`` says whether it is trained by gradient
  (and computes on ``device``, where ``to`` moves it; a classical filter computes on the
  CPU).
- ``Trainable``: an ``Estimator`` with parameters that ``fit`` trains on
  ``training_loss(batch)`` (a scalar, minimized).
- ``Untrained``: an ``Estimator`` with nothing to train; ``summary()`` is what it reports in
  place of a training summary.
- ``Streaming``: an ``Estimator`` that carries a recurrent state, so that a streaming
  filter's update costs O(1): ``frozen_step`` embeds one more point of many tracks.
- ``Run``: a loaded run (an estimator with its task), as the streaming filter reads it.
"""

from __future__ import annotations

__all__ = ["InputSpec", "Estimator", "Run", "Streaming", "Trainable", "Untrained"]

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Distribution

from flowbelief.validation import InputError, as_numbers, check_history_length, check_range

if TYPE_CHECKING:
    from flowbelief.belief import Belief
    from flowbelief.data.tasks import Batch, Standardizer, TaskConfig


@dataclass(frozen=True, eq=False)
class InputSpec:
    """What an estimator takes: context ``[B, T, F]``, lengths ``[B]``, query ``[B, Q]``
    (or None), and the target ``[B, D]`` its beliefs are over.

    Args:
        feature_dim: ``F``, the values of one context point: the observations, then the
            time (``F = 1``: the time alone, the temporal task).
        query_dim: ``Q``, the query's length (1: the target time; 0: no query).
        target_dim: ``D``, the target's length (a belief's event shape).
        context_range: ``(loc [F], scale [F])`` of the training contexts: values more than
            ``validation.MAX_STANDARDIZED`` scales from ``loc`` are refused (None: any).
        query_range: the same for the query.
    """

    feature_dim: int
    query_dim: int
    target_dim: int
    context_range: tuple[Tensor, Tensor] | None = None
    query_range: tuple[Tensor, Tensor] | None = None

    @property
    def time_column(self) -> int | None:
        """The context's time column (the last), or None where the time is all it holds."""
        return -1 if self.feature_dim > 1 else None

    @property
    def observation_dim(self) -> int:
        """``F - 1``: the values of one observation."""
        return self.feature_dim - 1

    def check(self, context: Tensor, lengths: Tensor, query: Tensor | None = None) -> None:
        """Refuse a padded batch the estimator cannot take, naming the problem: the shapes,
        ``1 <= lengths <= T``, NaN or infinite values, times that do not strictly increase
        within a history, a missing or unexpected query, values far outside the training
        data (a meta tensor's shapes alone are checked).

        Raises:
            InputError: naming what is wrong.
        """
        with torch.no_grad():
            self._check_shapes(context, lengths, query)
            if self.context_range is not None and not context.is_meta:
                valid = torch.arange(context.shape[1], device=lengths.device)[None] < \
                    lengths[:, None]
                check_range(context[valid], *self.context_range, "the context")
            if query is not None and self.query_range is not None:
                check_range(query, *self.query_range, "the query (target time)")

    def _check_shapes(self, context: Tensor, lengths: Tensor, query: Tensor | None) -> None:
        if context.ndim != 3:
            raise InputError(f"context must have shape [B, T, F], got {tuple(context.shape)}")
        b, t, f = context.shape
        if f != self.feature_dim:
            raise InputError(f"context has {f} features per step, the model expects "
                             f"{self.feature_dim}")
        if lengths.shape != (b,):
            raise InputError(f"lengths must have shape [{b}], got {tuple(lengths.shape)}")
        if context.is_meta or lengths.is_meta:  # shapes only: a meta tensor holds no values
            self._check_query_shape(query, b)
            return
        if b and (lengths.min() < 1):
            raise InputError("every history needs at least one point (got an empty history)")
        if b and lengths.max() > t:
            raise InputError(f"a length ({int(lengths.max())}) exceeds the context's {t} steps")
        valid = torch.arange(t, device=lengths.device)[None] < lengths[:, None]
        if not torch.isfinite(context[valid]).all():
            raise InputError("context contains NaN or infinite values")
        if self.time_column is not None and t > 1:
            times = context[..., self.time_column]
            step_ok = (times[:, 1:] > times[:, :-1]) | ~valid[:, 1:]
            if not step_ok.all():
                row = int((~step_ok).any(1).nonzero()[0])
                raise InputError(f"times must strictly increase within a history (history "
                                 f"{row} has repeated or decreasing times)")
        self._check_query_shape(query, b)
        if self.query_dim and not torch.isfinite(query).all():
            raise InputError("query contains NaN or infinite values")

    def _check_query_shape(self, query: Tensor | None, b: int) -> None:
        if self.query_dim:
            if query is None or query.shape != (b, self.query_dim):
                shape = None if query is None else tuple(query.shape)
                raise InputError(f"this model needs a query of shape [{b}, {self.query_dim}] "
                                 f"(e.g. the target time), got {shape}")
        elif query is not None:
            raise InputError("this model takes no query (it was trained without a target "
                             "time)")

    def history(self, times: object, observations: object) -> np.ndarray:
        """One raw history as a context ``(T, F)`` (float64): ``times (T,)`` strictly
        increasing, ``observations (T, F - 1)`` (``(T,)`` where ``F - 1 = 1``).

        Raises:
            InputError: not numbers, the wrong shapes, an empty or too long history, or
                times that do not strictly increase.
        """
        times = as_numbers(times, "times")
        observations = as_numbers(observations, "observations")
        if times.ndim != 1:
            raise InputError(f"times must have shape (T,), got {times.shape}")
        if times.shape[0] == 0:
            raise InputError("the history is empty: give at least one observation")
        check_history_length(times.shape[0])
        o = self.observation_dim
        if observations.ndim == 1 and o == 1:
            observations = observations[:, None]
        if observations.ndim != 2 or observations.shape != (times.shape[0], o):
            raise InputError(f"observations must have shape ({times.shape[0]}, {o}), got "
                             f"{observations.shape}")
        if np.any(np.diff(times) <= 0):
            raise InputError("times must strictly increase (found repeated or unsorted times)")
        return np.concatenate([observations, times[:, None]], axis=1)

    def target_time(self, at: object, last_time: float) -> float | None:
        """The checked target time ``at`` of a history ending at ``last_time`` (None for an
        estimator without a query).

        Raises:
            InputError: ``at`` missing, unexpected, not one number, or not later than
                ``last_time``.
        """
        if not self.query_dim:
            if at is not None:
                raise InputError("this model was trained without a target time: drop at=")
            return None
        if at is None:
            raise InputError("this model predicts at a given time: pass at=T")
        at = float(as_numbers(at, "at", ndim=0))
        if at <= last_time:
            raise InputError(f"at={at} must be later than the last observation ({last_time})")
        return at


@runtime_checkable
class Estimator(Protocol):
    """What every estimator offers (learned or classical).

    Attributes:
        kind: its kind in ``flowbelief.registry``.
        exact_log_prob: False where its beliefs' ``log_prob`` is a bound.
        learned: whether it is trained by gradient; it then computes on ``device`` (``to``
            moves it); a classical filter computes on the CPU.
    """

    kind: str
    exact_log_prob: bool
    learned: bool

    @property
    def input_spec(self) -> InputSpec:
        """The shapes it takes and the range of its training data."""
        ...

    @property
    def device(self) -> torch.device:
        """Where it computes (a classical filter: the CPU)."""
        ...

    def predict(self, batch: Batch) -> Distribution:
        """Beliefs for a ``Batch``: batch shape ``[B]``, event ``[D]``, physical units."""
        ...

    def belief(self, context: Tensor, lengths: Tensor, query: Tensor | None = None,
               single: bool = False, samples: int = 4096, seed: int = 0) -> Belief:
        """The checked ``Belief`` for raw (physical) contexts ``context [B, T, F]``, lengths
        ``[B]`` and query ``[B, Q]`` (or None), on ``device``: batch shape ``[B]`` (``[]``
        with ``single``), event ``[D]``; ``samples`` and ``seed`` fix its Monte-Carlo
        moments.

        Raises:
            InputError: what ``input_spec.check`` refuses.
        """
        ...

    def checkpoint(self) -> dict:
        """Plain data that the kind's loader rebuilds the estimator from."""
        ...

    def eval(self) -> Any:  # noqa: ANN401 - nn.Module returns itself
        """Switch to evaluation mode."""
        ...


@runtime_checkable
class Trainable(Estimator, Protocol):
    """An ``Estimator`` with parameters, trained by ``flowbelief.runs.training.fit``."""

    def training_loss(self, batch: Batch) -> Tensor:
        """The scalar loss of one batch (the mean negative log-likelihood for flows)."""
        ...

    def parameters(self) -> Iterator[nn.Parameter]:
        """The parameters (``nn.Module.parameters``)."""
        ...

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """Named parameters (``nn.Module.named_parameters``)."""
        ...

    def state_dict(self) -> dict[str, Tensor]:
        """The weights (``nn.Module.state_dict``)."""
        ...

    def load_state_dict(self, state_dict: dict[str, Tensor]) -> Any:  # noqa: ANN401
        """Load weights (``nn.Module.load_state_dict``)."""
        ...

    def to(self, device: Any) -> Any:  # noqa: ANN401 - nn.Module.to's signature
        """Move to a device (``nn.Module.to``)."""
        ...

    def train(self, mode: bool = True) -> Any:  # noqa: ANN401 - nn.Module returns itself
        """Switch to training mode (``nn.Module.train``)."""
        ...


@runtime_checkable
class Untrained(Estimator, Protocol):
    """An ``Estimator`` with nothing to train (classical filters)."""

    def summary(self) -> dict:
        """What the run reports in place of a training summary."""
        ...


StepBatch = Callable[[Tensor, Any, Tensor, Tensor], tuple[Tensor, Any]]


@runtime_checkable
class Streaming(Estimator, Protocol):
    """An ``Estimator`` whose conditioner carries its state from one point to the next.

    Attributes:
        recurrent: whether the streaming step applies (a recurrent conditioner).
        compilable: whether ``compiled_distribution`` applies.
        context_dim: the length ``C`` of a context vector (``context_vector``).
        embedding_dim: the length ``E`` of an embedding (``frozen_step``).
    """

    recurrent: bool
    compilable: bool
    context_dim: int
    embedding_dim: int

    def zero_state(self, count: int, like: Tensor) -> Any:  # noqa: ANN401 - the net's own
        """The recurrent state of ``count`` empty histories (``like``'s device and dtype);
        a tensor or a tuple of tensors whose batch axis is -2."""
        ...

    def frozen_step(self) -> StepBatch:
        """``(points [K, F], state, previous [K, F], first [K]) -> (embeddings [K, E], new
        state)``: one more point (physical units, time last) of each of ``K`` histories
        (``previous``: each one's point before, anything where ``first``), with the weights
        as they are now; values far outside the training data are refused."""
        ...

    def context_vector(self, embedding: Tensor, query: Tensor | None, last: Tensor
                       ) -> Tensor:
        """``[K, C]`` from embeddings ``[K, E]``, queries ``[K, Q]`` (or None) and the
        histories' last points ``[K, F]``."""
        ...

    def frozen_distribution(self) -> Callable[[Tensor], Distribution]:
        """``context vector [B, C] -> belief``, with the weights as they are now."""
        ...

    def compiled_distribution(self, samples: int) -> Callable[[Tensor], Any]:
        """As ``frozen_distribution``, served through ``torch.compile`` (compiled now)."""
        ...


class Run(Protocol):
    """A loaded run (``flowbelief.runs.estimator.TrainedEstimator``) as the streaming filter reads
    it: its estimator, task, standardization and device, and its checked beliefs for raw
    histories (which a model without a recurrent state re-embeds)."""

    model: Estimator
    task: TaskConfig
    standardizer: Standardizer

    @property
    def device(self) -> torch.device:
        """Where its beliefs live."""
        ...

    def belief(self, times: object, observations: object = None, at: float | None = None,
               samples: int = 4096, seed: int = 0) -> Belief:
        """The belief for one history ``(times (T,), observations (T, O))``."""
        ...

    def beliefs(self, histories: list[tuple[object, object]], at: list[float] | None = None,
                samples: int = 4096, seed: int = 0) -> Belief:
        """One batched belief for many histories."""
        ...
