"""Where a ``Belief``'s distribution comes from: a model and its context vectors
(``ModelSource``, evaluated on demand, rows picked by index), or a fixed torch distribution
(``DistributionSource``: the Gaussians, Gaussian mixtures and diagonal normals classical
filters return, indexed and moved parameter by parameter).
"""

from __future__ import annotations

__all__ = ["BeliefSource", "DistributionSource", "ModelSource"]

import copy
from collections.abc import Callable
from typing import Protocol

import torch
from torch import Tensor, nn
from torch.distributions import (
    Categorical,
    Distribution,
    Independent,
    MixtureSameFamily,
    MultivariateNormal,
    Normal,
)


class BeliefSource(Protocol):
    """Where a ``Belief``'s densities come from: ``size`` contexts, each one a distribution."""

    size: int
    dim: int
    exact: bool

    def distribution(self, rows: Tensor | None) -> Distribution:
        """The distribution of contexts ``rows [K]`` (all, in order, for None): batch ``[K]``."""

    def to(self, device: torch.device | None, dtype: torch.dtype | None) -> BeliefSource:
        """The same contexts on ``device`` in ``dtype``."""

    @property
    def device(self) -> torch.device:
        """Where the densities are computed."""

    @property
    def dtype(self) -> torch.dtype:
        """The floating-point type of values and samples."""


class ModelSource:
    """The beliefs of a learned model for context vectors ``vector [B, C]``.

    Args:
        model: the model (``flowbelief.models``), whose ``distribution(vector)`` is used
            (gradients flow to its parameters and to ``vector``).
        vector: ``[B, C]`` context vectors (``model.embed``).
        head: another ``vector -> distribution`` of the same model to use instead (a frozen
            or compiled one, for serving); ``to`` rebuilds it as a frozen head.
    """

    def __init__(self, model: nn.Module, vector: Tensor,
                 head: Callable[[Tensor], Distribution] | None = None) -> None:
        self.model = model
        self.vector = vector
        self.head = head
        self.size = int(vector.shape[0])
        self.dim = int(model.config.target_dim)
        self.exact = bool(getattr(model, "exact_log_prob", True))
        self.kind = str(getattr(model, "kind", "model"))

    @property
    def device(self) -> torch.device:
        """The context vectors' device."""
        return self.vector.device

    @property
    def differentiable(self) -> bool:
        """Whether its distributions carry gradients (a frozen head on a constant vector
        does not: such beliefs can be built once and reused)."""
        return self.head is None or self.vector.requires_grad

    @property
    def dtype(self) -> torch.dtype:
        """The context vectors' floating-point type."""
        return self.vector.dtype

    def distribution(self, rows: Tensor | None) -> Distribution:
        """The model's distribution for ``vector[rows]``."""
        vector = self.vector if rows is None else self.vector[rows.to(self.vector.device)]
        if vector.is_inference() and not torch.is_inference_mode_enabled():
            vector = vector.clone()  # made under inference mode, used where autograd records
        return (self.head or self.model.distribution)(vector)

    def to(self, device: torch.device | None, dtype: torch.dtype | None) -> ModelSource:
        """The beliefs computed by a copy of the model on ``device`` in ``dtype``."""
        device = self.device if device is None else device
        dtype = self.dtype if dtype is None else dtype
        if device == self.device and dtype == self.dtype:
            return self
        model = copy.deepcopy(self.model).to(device=device, dtype=dtype)
        head = None if self.head is None else model.frozen_distribution()
        return ModelSource(model, self.vector.to(device=device, dtype=dtype), head)


class DistributionSource:
    """The beliefs of a fixed torch distribution with batch shape ``[B]`` (e.g. a classical
    filter's Gaussian or Gaussian mixture)."""

    def __init__(self, dist: Distribution, exact: bool = True) -> None:
        if len(dist.batch_shape) != 1 or len(dist.event_shape) != 1:
            raise ValueError("a Belief needs a distribution with batch shape [B] and event "
                             f"shape [D], got {tuple(dist.batch_shape)}, "
                             f"{tuple(dist.event_shape)}")
        self.dist = dist
        self.size = int(dist.batch_shape[0])
        self.dim = int(dist.event_shape[0])
        self.exact = exact
        self.kind = type(dist).__name__
        probe = _tensors(dist)
        self._device = probe.device if probe is not None else torch.device("cpu")
        self._dtype = probe.dtype if probe is not None else torch.get_default_dtype()

    @property
    def device(self) -> torch.device:
        """The parameters' device."""
        return self._device

    @property
    def differentiable(self) -> bool:
        """Whether its parameters carry gradients."""
        probe = _tensors(self.dist)
        return probe is not None and probe.requires_grad

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' floating-point type."""
        return self._dtype

    def distribution(self, rows: Tensor | None) -> Distribution:
        """The distribution restricted to ``rows``."""
        if rows is None:
            return self.dist
        rows = rows.to(self.device)
        return _rebuild(self.dist, lambda t: t[rows])

    def to(self, device: torch.device | None, dtype: torch.dtype | None
           ) -> DistributionSource:
        """The distribution with its parameters moved."""
        return DistributionSource(_rebuild(self.dist, lambda t: t.to(
            device=device or t.device, dtype=dtype if t.is_floating_point() and dtype
            else t.dtype)), self.exact)


def _tensors(dist: Distribution) -> Tensor | None:
    """One floating-point parameter tensor of ``dist`` (for its device and dtype)."""
    for value in vars(dist).values():
        found = value if isinstance(value, Tensor) and value.is_floating_point() else \
            _tensors(value) if isinstance(value, Distribution) else None
        if found is not None:
            return found
    return None


def _rebuild(dist: Distribution, fn: Callable[[Tensor], Tensor]) -> Distribution:
    """``dist`` with ``fn`` applied to every parameter tensor (whose first axis is the
    batch): the Gaussians, Gaussian mixtures and diagonal normals classical filters return.

    Raises:
        TypeError: a distribution family this does not know.
    """
    if isinstance(dist, MultivariateNormal):
        return MultivariateNormal(fn(dist.loc), scale_tril=fn(dist.scale_tril),
                                  validate_args=False)
    if isinstance(dist, Normal):
        return Normal(fn(dist.loc), fn(dist.scale), validate_args=False)
    if isinstance(dist, Independent):
        return Independent(_rebuild(dist.base_dist, fn), dist.reinterpreted_batch_ndims,
                           validate_args=False)
    if isinstance(dist, Categorical):
        return Categorical(logits=fn(dist.logits), validate_args=False)
    if isinstance(dist, MixtureSameFamily):
        return MixtureSameFamily(_rebuild(dist.mixture_distribution, fn),
                                 _rebuild(dist.component_distribution, fn),
                                 validate_args=False)
    raise TypeError(f"a Belief over a fixed {type(dist).__name__} cannot be indexed or "
                    "moved; wrap it in a BeliefSource")
