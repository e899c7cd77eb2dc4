"""Conditional flows over ``R^k x (S^1)^m``: targets some of whose dimensions are angles.

A target dimension is circular when its column is an angle of the dataset
(``TaskData.circular``, radians, stored wrapped to ``[-pi, pi)``). ``build_flow`` then
builds, from zuko's pieces, a mixed autoregressive flow whose density is exact on the
cylinder (the torus where every dimension is circular):

- first, every circular feature is wrapped to ``[-pi, pi)`` (``CircularWrap``): ``x`` and
  ``x + 2 pi`` are the same point, with the same density; the inverse wraps the samples, so
  they lie in ``[-pi, pi)``;
- each of the ``K`` blocks is [random permutation, LU-linear map of the real features only,
  a masked autoregressive transform] (``MixedAutoregressiveTransform``): per feature, the
  flow's own univariate transform on a real feature (``maf``: the soft-bounded affine map;
  ``nsf``: a monotonic spline) and zuko's circular rational-quadratic spline on a circular
  one (``CircularRQSTransform``: a shift by ``pi`` around the circle, then a spline on
  ``[-pi, pi]`` with slope 1 at both ends, as zuko's ``NCSF``), ``bins`` from the flow's
  options (each block's spline keeps slope 1 at the point it maps to ``+-pi``; the blocks
  put those points apart). The permutations reorder the features: the circular mask moves
  with them;
- the base is the flow's conditional normal (or Student's t) on the real features times the
  uniform density ``1 / (2 pi)`` on each circular one (exactly: ``-log(2 pi)`` nats per
  circular dimension, whatever the point, as every point of the circle is in its support).

Why the LU-linear maps leave the angles out: a linear map that mixes an angle with another
feature is no map of the circle (``theta`` and ``theta + 2 pi`` would go to different
points), and the density would no longer be one on ``S^1``. With fewer than two real
features a block has none.

What each MADE sees: a real feature squashed (``flows.squash``, as the bounded MADE), a
circular one as its cosine and sine, two input columns that share its autoregressive degree
(zuko's ``MaskedMLP`` takes the adjacency of every column; ``flows.ResidualMADE`` the
feature each column shows): the parameters of the features conditioned on an angle are
continuous functions of it, across ``+-pi`` too.

Families: ``maf`` and ``nsf``; ``unaf`` has no circular transform here (refused). None of
these flows is fused, compiled, run by the native kernels or exported: they have not the
affine form those need (``fused.fusable`` is false for them).
"""

from __future__ import annotations

__all__ = ["CircularWrap", "ConditionalCylinderBase", "CylinderBase",
           "MixedAutoregressiveTransform", "MixedUnivariateTransform", "PartialLULinear",
           "PartialTransform", "WrapTransform", "build_flow"]

import math
from collections.abc import Sequence
from functools import partial

import torch
from torch import Size, Tensor
from torch.distributions import Distribution, Transform, constraints
from zuko.flows import ElementWiseTransform, Flow, LazyDistribution, LazyTransform
from zuko.flows.spline import CircularRQSTransform
from zuko.nn import MaskedMLP
from zuko.transforms import (
    AutoregressiveTransform,
    DependentTransform,
    MonotonicAffineTransform,
    MonotonicRQSTransform,
)
from zuko.utils import broadcast, unpack

from flowbelief.angles import PI, TAU, checked_dims, wrap_dims
from flowbelief.models import flows
from flowbelief.models.flows import ConditionalDiagNormal, FlowConfig, LULinear, squash

SPLINE_SLOPE = 1e-3  # the splines' minimum slope (zuko's NCSF and NSF default)
CIRCULAR_FAMILIES = ("maf", "nsf")


def _split_index(mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """For a circular ``mask [D]``: the real features' indices, the circular ones', and the
    permutation that puts ``cat([real, circular])`` back in feature order."""
    real, circular = (~mask).nonzero().flatten(), mask.nonzero().flatten()
    return real, circular, torch.argsort(torch.cat([real, circular]))


class WrapTransform(Transform):
    """``x [..., D] -> x`` with the features ``dims`` wrapped to ``[-pi, pi)``, both ways
    (log-determinant 0: on the circle the wrap is the identity)."""

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, dims: Tensor) -> None:
        super().__init__()
        self.dims = dims

    def _call(self, x: Tensor) -> Tensor:
        return wrap_dims(x, self.dims)

    def _inverse(self, y: Tensor) -> Tensor:
        return wrap_dims(y, self.dims)

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        """Zero, ``[...]``."""
        return x.new_zeros(x.shape[:-1])

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The wrapped point and the (zero) log-determinant."""
        return wrap_dims(x, self.dims), x.new_zeros(x.shape[:-1])


class CircularWrap(LazyTransform):
    """The flow's first transform: the circular features (``mask [D]``) wrapped."""

    def __init__(self, mask: Tensor) -> None:
        super().__init__()
        self.register_buffer("dims", mask.nonzero().flatten())

    def forward(self, c: Tensor | None = None) -> Transform:
        """The wrap (the same for every context)."""
        return WrapTransform(self.dims)


class PartialTransform(Transform):
    """``base`` (an event-dim-1 transform) applied to the features ``index`` of
    ``x [..., D]``, the others left as they are."""

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, base: Transform, index: Tensor) -> None:
        super().__init__()
        self.base = base
        self.index = index

    def _call(self, x: Tensor) -> Tensor:
        return x.index_copy(-1, self.index, self.base(x.index_select(-1, self.index)))

    def _inverse(self, y: Tensor) -> Tensor:
        return y.index_copy(-1, self.index, self.base.inv(y.index_select(-1, self.index)))

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        """The base's log-determinant, ``[...]``."""
        return self.call_and_ladj(x)[1]

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The image of ``x`` and the base's log-determinant."""
        part, ladj = self.base.call_and_ladj(x.index_select(-1, self.index))
        return x.index_copy(-1, self.index, part), ladj


class PartialLULinear(LazyTransform):
    """``flows.LULinear`` on the real features ``index`` only (see the module docstring)."""

    def __init__(self, index: Tensor) -> None:
        super().__init__()
        self.register_buffer("index", index)
        self.linear = LULinear(len(index))

    def forward(self, c: Tensor | None = None) -> Transform:
        """The LU-linear map of the real features."""
        return PartialTransform(self.linear(c), self.index)


class MixedUnivariateTransform(Transform):
    """Elementwise over ``x [..., D]``: ``real`` (a univariate transform whose parameters
    are ``[..., k]``) on the real features ``real_index``, ``circle`` on the circular ones
    ``circular_index``; ``inverse`` puts ``cat([real, circular])`` back in feature order.

    Each is evaluated on its own features only (gathered), so neither sees a value it was
    not made for (no ``torch.where`` over a branch that could be infinite)."""

    domain = constraints.real
    codomain = constraints.real
    bijective = True
    sign = +1

    def __init__(self, real: Transform | None, circle: Transform, real_index: Tensor,
                 circular_index: Tensor, inverse: Tensor) -> None:
        super().__init__()
        self.real, self.circle = real, circle
        self.real_index, self.circular_index, self.inverse = real_index, circular_index, inverse

    def _join(self, real: Tensor | None, circle: Tensor) -> Tensor:
        if real is None:  # every feature circular: already in feature order
            return circle
        return torch.cat([real, circle], -1)[..., self.inverse]

    def _apply(self, x: Tensor, inverse: bool) -> Tensor:
        parts = [self.real, self.circle]
        if inverse:
            parts = [None if t is None else t.inv for t in parts]
        real = None if self.real is None else parts[0](x[..., self.real_index])
        return self._join(real, parts[1](x[..., self.circular_index]))

    def _call(self, x: Tensor) -> Tensor:
        return self._apply(x, inverse=False)

    def _inverse(self, y: Tensor) -> Tensor:
        return self._apply(y, inverse=True)

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        """Each feature's log-derivative, ``[..., D]``."""
        return self.call_and_ladj(x)[1]

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The image of ``x`` and each feature's log-derivative."""
        circle, circle_ladj = self.circle.call_and_ladj(x[..., self.circular_index])
        if self.real is None:
            return circle, circle_ladj
        real, real_ladj = self.real.call_and_ladj(x[..., self.real_index])
        return self._join(real, circle), self._join(real_ladj, circle_ladj)


def _spline_shapes(bins: int) -> list[tuple[int, ...]]:
    """The shapes of zuko's spline parameters: widths, heights, inner derivatives."""
    return [(bins,), (bins,), (bins - 1,)]


class MixedAutoregressiveTransform(LazyTransform):
    """A masked autoregressive transform over real and circular features (see the module
    docstring): ``P = max(P_real, 3 bins - 1)`` parameters per feature from one MADE (the
    first ``P_real`` for a real feature's transform, ``3 bins - 1`` for a circular one's
    spline).

    Args:
        features: ``D`` (at least 2; one feature is element-wise, ``build_flow``).
        context: ``E``.
        circular: ``[D]`` which features are angles (in this block's order).
        order: ``[D]`` each feature's autoregressive position (as zuko's ``order``).
        config: the flow's options (family, hidden sizes, residual blocks, bins, bounds).
    """

    def __init__(self, features: int, context: int, circular: Tensor, order: Tensor,
                 config: FlowConfig) -> None:
        super().__init__()
        real, circ, inverse = _split_index(circular)
        for name, value in (("real_index", real), ("circular_index", circ),
                            ("inverse", inverse), ("order", order.long())):
            self.register_buffer(name, value)
        self.passes = features
        self.input_bound = config.made_input_bound
        self.bins = config.bins
        if config.family == "maf":
            self.real_univariate = partial(MonotonicAffineTransform,
                                           slope=math.exp(-config.max_block_log_scale))
            self.real_shapes = [(), ()]
        else:
            self.real_univariate = partial(MonotonicRQSTransform, slope=SPLINE_SLOPE)
            self.real_shapes = _spline_shapes(config.bins)
        self.real_total = sum(math.prod(s) for s in self.real_shapes)
        self.total = max(self.real_total, 3 * config.bins - 1)
        columns = torch.cat([real, circ, circ])  # squashed reals, cosines, sines
        self.hyper = self._made(columns, context, config)

    def _made(self, columns: Tensor, context: int, config: FlowConfig) -> torch.nn.Module:
        """The MADE: input columns ``[W + E]`` (each showing the feature ``columns[w]``,
        then the context) to ``[D P]`` parameters, feature ``i`` seeing the columns of the
        features before it in ``order``."""
        if config.residual_blocks:
            return flows.ResidualMADE(self.order, context, config.hidden[0],
                                      config.residual_blocks, self.total, columns=columns)
        sees = (self.order[:, None] > self.order)[:, columns]             # [D, W]
        sees = torch.cat([sees, sees.new_ones(len(self.order), context)], 1)
        return MaskedMLP(sees.repeat_interleave(self.total, dim=0),
                         hidden_features=list(config.hidden))

    def embed(self, x: Tensor) -> Tensor:
        """The MADE's view of ``x [..., D]``: ``[..., W]``, the squashed real features,
        then the circular ones' cosines and sines."""
        angle = x[..., self.circular_index]
        return torch.cat([squash(x[..., self.real_index], self.input_bound), torch.cos(angle),
                          torch.sin(angle)], -1)

    def meta(self, c: Tensor | None, x: Tensor) -> Transform:
        """The univariate transforms at ``x`` (their parameters from the MADE)."""
        inputs = self.embed(x)
        if c is not None:
            inputs = torch.cat(broadcast(inputs, c, ignore=1), dim=-1)
        phi = self.hyper(inputs).unflatten(-1, (-1, self.total))         # [..., D, P]
        real = None
        if len(self.real_index):
            own = phi[..., self.real_index, :self.real_total]
            real = self.real_univariate(*unpack(own, self.real_shapes))
        own = phi[..., self.circular_index, :3 * self.bins - 1]
        circle = CircularRQSTransform(*unpack(own, _spline_shapes(self.bins)),
                                      slope=SPLINE_SLOPE)
        return DependentTransform(MixedUnivariateTransform(
            real, circle, self.real_index, self.circular_index, self.inverse), 1)

    def forward(self, c: Tensor | None = None) -> Transform:
        """The autoregressive transform for context ``c``."""
        return AutoregressiveTransform(partial(self.meta, c), self.passes)


class CylinderBase(Distribution):
    """The base over ``R^k x (S^1)^m``: ``real`` (a distribution over the ``k`` real
    features, None when there are none) times the uniform on ``[-pi, pi)`` for each of the
    ``m`` circular ones; event ``[D]``, features in the order ``inverse`` restores."""

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, real: Distribution | None, real_index: Tensor, circular_index: Tensor,
                 inverse: Tensor, batch_shape: Size, like: Tensor) -> None:
        self.real, self.real_index, self.circular_index = real, real_index, circular_index
        self.inverse, self.like = inverse, like
        features = len(real_index) + len(circular_index)
        super().__init__(Size(batch_shape), Size([features]), validate_args=False)

    def expand(self, batch_shape: Size, _instance: object = None) -> CylinderBase:
        """The same base for ``batch_shape``."""
        real = None if self.real is None else self.real.expand(batch_shape)
        return CylinderBase(real, self.real_index, self.circular_index, self.inverse,
                            Size(batch_shape), self.like)

    def log_prob(self, value: Tensor) -> Tensor:
        """``[...]``: the real part's log-density plus ``-log(2 pi)`` per circular feature
        (every value is a point of the circle)."""
        uniform = -len(self.circular_index) * math.log(TAU)
        out = value.new_full(value.shape[:-1], uniform)
        if self.real is not None:
            out = out + self.real.log_prob(value[..., self.real_index])
        return out

    def rsample(self, sample_shape: Size | tuple[int, ...] = ()) -> Tensor:
        """Draws ``[*sample_shape, *batch, D]`` (the real part reparameterized; the angles
        uniform on ``[-pi, pi)``)."""
        shape = Size(sample_shape) + self.batch_shape + Size([len(self.circular_index)])
        real = None if self.real is None else self.real.rsample(sample_shape)
        angles = torch.rand(shape, dtype=self.like.dtype, device=self.like.device) * TAU - PI
        if real is None:
            return angles
        return torch.cat([real, angles], -1)[..., self.inverse]

    def sample(self, sample_shape: Size | tuple[int, ...] = ()) -> Tensor:
        """``rsample`` without gradients."""
        with torch.no_grad():
            return self.rsample(sample_shape)


class ConditionalCylinderBase(LazyDistribution):
    """``CylinderBase`` whose real part is ``flows.ConditionalDiagNormal`` of the context
    (``circular [D]``: which features are angles, in the flow's final order)."""

    def __init__(self, circular: Tensor, context: int, hidden: int, max_log_scale: float,
                 df: float = 0.0) -> None:
        super().__init__()
        real, circ, inverse = _split_index(circular)
        for name, value in (("real_index", real), ("circular_index", circ),
                            ("inverse", inverse)):
            self.register_buffer(name, value)
        self.real = ConditionalDiagNormal(len(real), context, hidden, max_log_scale, df) \
            if len(real) else None

    def forward(self, c: Tensor | None = None) -> CylinderBase:
        """The base for context ``c [..., E]``."""
        like = torch.empty(0) if c is None else c
        real = None if self.real is None else self.real(c)
        batch = real.batch_shape if real is not None else \
            (Size() if c is None else c.shape[:-1])
        return CylinderBase(real, self.real_index, self.circular_index, self.inverse, batch,
                            like)


def _check_family(config: FlowConfig, circular: Sequence[int]) -> None:
    """Refuse a family without a circular transform here (``ValueError``: ``unaf``)."""
    if config.family not in CIRCULAR_FAMILIES:
        raise ValueError(f"the {config.family!r} flow family has no circular transform; a "
                         f"target with angles (circular dimensions {list(circular)}) takes "
                         f"family {' or '.join(map(repr, CIRCULAR_FAMILIES))}")


def _block(config: FlowConfig, features: int, context: int, mask: Tensor, order: Tensor
           ) -> LazyTransform:
    """One block's autoregressive transform (one feature, an angle: zuko's element-wise
    circular spline, an MLP of the context)."""
    if features > 1:
        return MixedAutoregressiveTransform(features, context, mask, order, config)
    return ElementWiseTransform(
        1, context, univariate=partial(CircularRQSTransform, slope=SPLINE_SLOPE),
        shapes=_spline_shapes(config.bins), hidden_features=list(config.hidden))


def build_flow(config: FlowConfig, features: int, context: int,
               circular: Sequence[int] = ()) -> Flow:
    """A conditional flow over ``features`` target dimensions given a ``context``-vector,
    the dimensions ``circular`` angles (see the module docstring; none: exactly
    ``flows.build_flow``).

    Returns:
        A zuko ``Flow``; ``flow(c)`` with ``c [B, context]`` is a distribution with batch
        shape ``[B]`` and event shape ``[features]``, its samples' angles in ``[-pi, pi)``.

    Raises:
        ValueError: a family without a circular transform (``unaf``), or bad dimensions.
    """
    circular = checked_dims(circular, features)
    if not circular:
        return flows.build_flow(config, features, context)
    _check_family(config, circular)
    mask = torch.zeros(features, dtype=torch.bool)
    mask[list(circular)] = True
    generator = torch.Generator().manual_seed(config.seed)
    blocks: list[LazyTransform] = [CircularWrap(mask)]
    for k in range(config.transforms):
        if config.permutation and features > 1:
            permutation = flows.RandomPermutation(features, generator)
            blocks.append(permutation)
            mask = mask[permutation.order]  # feature i is now the old feature order[i]
        real = (~mask).nonzero().flatten()
        if config.lu_linear and len(real) > 1:
            blocks.append(PartialLULinear(real))
        order = torch.arange(features) if k % 2 == 0 or config.permutation else \
            torch.arange(features).flip(0)
        blocks.append(_block(config, features, context, mask, order))
    base = ConditionalCylinderBase(mask, context, config.base_hidden, config.max_log_scale,
                                   config.base_df)
    return Flow(blocks, base)
