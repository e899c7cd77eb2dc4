"""The estimator contract: what every estimator offers, and what trainable and streaming
ones add.

Learned models (``flowbelief.models``) and classical filters (``flowbelief.filters``) meet
here: training, evaluation, the run loader, the streaming filter and export use these types
and nothing else of the estimators they are given.

- ``Predictor``: every estimator. ``predict(batch)`` is a torch distribution with batch
  shape ``[B]`` and event shape ``[D]`` over the target in physical units;
  ``checkpoint()`` is plain data (and tensors) that its kind's loader rebuilds it from
  (``flowbelief.registry``); ``exact_log_prob`` is False where ``log_prob`` is a bound.
- ``Trainable``: a ``Predictor`` with parameters that ``fit`` trains on
  ``training_loss(batch)`` (a scalar, minimized).
- ``Untrained``: a ``Predictor`` with nothing to train; ``summary()`` is what it reports in
  place of a training summary.
- ``Streaming``: a ``Predictor`` that carries a recurrent state, so that a streaming
  filter's update costs O(1): ``step`` embeds one more point.
"""

from __future__ import annotations

__all__ = ["Predictor", "Streaming", "Trainable", "Untrained"]

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from torch import Tensor, nn
from torch.distributions import Distribution

if TYPE_CHECKING:
    from flowbelief.data.tasks import Batch


@runtime_checkable
class Predictor(Protocol):
    """What every estimator offers (learned or classical)."""

    kind: str
    exact_log_prob: bool

    def predict(self, batch: Batch) -> Distribution:
        """Beliefs for a ``Batch``: batch shape ``[B]``, event ``[D]``, physical units."""
        ...

    def checkpoint(self) -> dict:
        """Plain data that the kind's loader rebuilds the estimator from."""
        ...

    def eval(self) -> Any:  # noqa: ANN401 - nn.Module returns itself
        """Switch to evaluation mode."""
        ...


@runtime_checkable
class Trainable(Predictor, Protocol):
    """A ``Predictor`` with parameters, trained by ``flowbelief.runs.training.fit``."""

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
class Untrained(Predictor, Protocol):
    """A ``Predictor`` with nothing to train (classical filters)."""

    def summary(self) -> dict:
        """What the run reports in place of a training summary."""
        ...


@runtime_checkable
class Streaming(Predictor, Protocol):
    """A ``Predictor`` whose conditioner carries its state from one point to the next.

    Attributes:
        recurrent: whether ``step`` applies (a recurrent conditioner).
        compilable: whether ``compiled_distribution`` applies.
        context_dim: the length ``E + Q`` of the context vector ``step`` returns.
    """

    recurrent: bool
    compilable: bool
    context_dim: int

    def step(self, point: Tensor, state: Any, at: Tensor | None = None  # noqa: ANN401
             ) -> tuple[Tensor, Any]:
        """Embed one more point ``[1, F]`` (physical units, time last) after ``state``
        (None at the start): the context vector ``[1, E + Q]`` and the new state."""
        ...

    def frozen_distribution(self) -> Callable[[Tensor], Distribution]:
        """``context vector [B, E + Q] -> belief``, with the weights as they are now."""
        ...

    def compiled_distribution(self, samples: int) -> Callable[[Tensor], Any]:
        """As ``frozen_distribution``, served through ``torch.compile`` (compiled now)."""
        ...
