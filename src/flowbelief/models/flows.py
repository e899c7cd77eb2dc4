"""Conditional normalizing flows built from zuko's transforms.

The paper's architecture (``FlowConfig(residual_blocks=2)``; the defaults differ only in
the MADE, zuko's with one hidden layer: half the parameters and faster): ``K = 10`` blocks of
[random permutation, LU-decomposed linear (identity at initialization), masked affine
autoregressive transform (MADE, 4 hidden features) conditioned on the context embedding],
over a conditional diagonal normal base whose mean and log-std come from an MLP
``Linear(E, 32) - ReLU - Linear(32, 2 D)`` of the same embedding.

Other transform families (``family``): ``nsf`` (monotonic rational-quadratic splines,
Durkan et al. 2019) and ``unaf`` (unconstrained monotonic neural networks, Wehenkel and
Louppe 2019), both as zuko's autoregressive univariate transforms.

Each MADE is zuko's (an MLP over the features and the context, ``hidden`` layers) or, with
``residual_blocks = R > 0``, the published models' own: nflows' MADE, an input layer, ``R``
residual blocks that each take the context again, and an output layer (``ResidualMADE``;
the published models had ``R = 2``, about 2,200 parameters with a recurrent conditioner).

A zuko ``Flow`` maps the *target* ``x`` to the latent ``z``; ``Flow(c)`` is a
``NormalizingFlow`` distribution with public ``.transform`` and ``.base``.
"""

from __future__ import annotations

__all__ = [
    "FAMILIES",
    "ZUKO_LOG_SCALE_BOUND",
    "BoundedMaskedAutoregressiveTransform",
    "ConditionalDiagNormal",
    "FlowConfig",
    "LULinear",
    "RandomPermutation",
    "ResidualMADE",
    "build_flow",
    "squash",
]

import dataclasses
import math
from dataclasses import dataclass
from functools import partial

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.distributions import Independent, Normal, StudentT, Transform
from zuko.flows import (
    Flow,
    LazyDistribution,
    LazyTransform,
    MaskedAutoregressiveTransform,
    UnconditionalTransform,
)
from zuko.flows.neural import UMNN
from zuko.transforms import (
    LULinearTransform,
    MonotonicAffineTransform,
    MonotonicRQSTransform,
    PermutationTransform,
    SoftclipTransform,
)

from flowbelief.models.names import FAMILIES
from flowbelief.schema import from_dict

# zuko's MonotonicAffineTransform bounds each log-scale softly, a / (1 + |a / log(slope)|),
# with slope 1e-3 by default: this bound
ZUKO_LOG_SCALE_BOUND = -math.log(1e-3)


def _finite_number(name: str, value: object, positive: bool) -> float:
    """``value`` as a float: finite, and positive (``positive``) or at least 0.

    Raises:
        ValueError: naming ``name`` and what it must be.
    """
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            (0 < value if positive else 0 <= value) and value < math.inf):
        raise ValueError(f"{name} must be a finite number {'>' if positive else '>='} 0, got "
                         f"{value!r}")
    return float(value)


@dataclass(frozen=True)
class FlowConfig:
    """Architecture of the flow (saved with every model so it rebuilds itself).

    Args:
        family: ``maf`` (affine, the paper's), ``nsf`` or ``unaf``.
        transforms: number of blocks ``K``.
        hidden: hidden layer sizes of each MADE (with ``residual_blocks``: one width);
            default 16 (published: 4).
        residual_blocks: 0 for zuko's MADE; ``R > 0`` for the published models' MADE
            (``ResidualMADE``, ``R`` residual blocks, each fed the context; published: 2).
            A one-feature target has no MADE (zuko's element-wise transform, an MLP of the
            context) either way.
        base_hidden: hidden units of the base distribution's context MLP.
        permutation: a random permutation at the start of each block.
        lu_linear: an LU-decomposed linear transform in each block.
        bins: spline bins (``nsf``).
        signal: signal features of the monotonic network (``unaf``).
        signal_hidden: hidden sizes of the monotonic network's integrand (``unaf``).
        seed: seed of the random permutations.
        max_log_scale: bound on the base's log-std (keeps extreme inputs finite).
        made_input_bound: ``B``: each MADE sees its inputs squashed, ``B tanh(x / B)``
            (standardized units), so that its shifts and scales stay bounded functions of
            the features; 0 feeds them as they are (flowbelief before 0.12: a MADE then
            extrapolates linearly far from the data, and the inverse compounds it over the
            blocks into enormous or non-finite draws). The transform of each feature
            stays affine in that feature, so densities are exact either way.
        max_block_log_scale: the soft bound of each affine block's log-scale (zuko's
            ``a / (1 + |a| / L)``; its default 6.91 lets one block scale by up to 1e3, and
            the inverse compound that over the blocks; ``maf`` only).
        base_df: the base's tails: 0 for a normal; ``nu > 0`` for a Student's t with ``nu``
            degrees of freedom per dimension (the same location and scale network). An
            affine flow keeps its base's tail class (Jaini et al. 2020): over a normal base
            a target far from what the flow learned gets a log-density that falls off
            quadratically in the latent distance, over a t base logarithmically, so a few
            windows unlike the training data cannot dominate a mean log-likelihood.
    """

    family: str = "maf"
    transforms: int = 10
    hidden: tuple[int, ...] = (16,)
    residual_blocks: int = 0
    base_hidden: int = 32
    permutation: bool = True
    lu_linear: bool = True
    bins: int = 8
    signal: int = 16
    signal_hidden: tuple[int, ...] = (32, 32)
    seed: int = 0
    max_log_scale: float = 10.0
    made_input_bound: float = 5.0
    max_block_log_scale: float = ZUKO_LOG_SCALE_BOUND
    base_df: float = 0.0

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown flow family {self.family!r}; expected one of {FAMILIES}")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "signal_hidden", tuple(self.signal_hidden))
        if not isinstance(self.transforms, int) or self.transforms < 1:
            raise ValueError(f"transforms must be a positive integer, got {self.transforms!r}")
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be positive integers, got {self.hidden!r}")
        if isinstance(self.residual_blocks, bool) or not isinstance(self.residual_blocks, int) \
                or self.residual_blocks < 0:
            raise ValueError("residual_blocks must be a non-negative integer, got "
                             f"{self.residual_blocks!r}")
        if self.residual_blocks and len(self.hidden) != 1:
            raise ValueError("with residual_blocks, hidden is one width (every block's), got "
                             f"{list(self.hidden)}")
        for name in ("base_hidden", "bins", "signal"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not self.max_log_scale > 0:
            raise ValueError(f"max_log_scale must be positive, got {self.max_log_scale}")
        for name, positive in (("made_input_bound", False), ("max_block_log_scale", True),
                               ("base_df", False)):
            object.__setattr__(self, name, _finite_number(name, getattr(self, name), positive))

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        values = dataclasses.asdict(self)
        values["hidden"] = list(self.hidden)
        values["signal_hidden"] = list(self.signal_hidden)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> FlowConfig:
        """The inverse of ``to_dict`` (checked)."""
        return from_dict(cls, values, "flow options")


class RandomPermutation(LazyTransform):
    """A fixed random permutation of the features (a buffer, saved with the model)."""

    def __init__(self, features: int, generator: torch.Generator) -> None:
        super().__init__()
        self.register_buffer("order", torch.randperm(features, generator=generator))

    def forward(self, c: Tensor | None = None) -> Transform:
        """The fixed permutation."""
        return PermutationTransform(self.order)


class LULinear(LazyTransform):
    """An LU-decomposed invertible linear map ``x -> L U x``, the identity at initialization.

    ``L`` is lower triangular with a positive diagonal (softplus), ``U`` unit upper
    triangular, so ``log |det| = sum(log diag L)`` and the map is always invertible.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.lower = nn.Parameter(torch.zeros(features, features))
        self.upper = nn.Parameter(torch.zeros(features, features))
        # softplus(raw) + eps = 1 at initialization
        self.eps = 1e-3
        self.diag = nn.Parameter(torch.full((features,), float(torch.log(torch.expm1(
            torch.tensor(1.0 - self.eps))))))

    def forward(self, c: Tensor | None = None) -> Transform:
        """The invertible linear map ``L U`` (unit lower, positive diagonal)."""
        diag = nn.functional.softplus(self.diag) + self.eps
        lu = torch.tril(self.lower, -1) + torch.triu(self.upper, 1) + torch.diag(diag)
        return LULinearTransform(lu)


class ConditionalDiagNormal(LazyDistribution):
    """A diagonal normal whose mean and log-std are an MLP of the context (with ``df > 0``:
    independent Student's t with ``df`` degrees of freedom, the same location and scale).

    The log-scale is soft-clipped to ``[-max_log_scale, max_log_scale]``.
    """

    def __init__(self, features: int, context: int, hidden: int, max_log_scale: float,
                 df: float = 0.0) -> None:
        super().__init__()
        self.features = features
        self.max_log_scale = max_log_scale
        self.df = float(df)
        if context > 0:
            self.net = nn.Sequential(nn.Linear(context, hidden), nn.ReLU(),
                                     nn.Linear(hidden, 2 * features))
        else:
            self.net = None
            self.params = nn.Parameter(torch.zeros(2 * features))

    def _mlp(self, c: Tensor) -> Tensor:
        """``self.net(c)``, ``[..., 2 D]``, by its layers' weights: the same products without
        four module calls' overhead (a streaming update builds one base per update)."""
        first, last = self.net[0], self.net[2]
        return F.linear(torch.relu(F.linear(c, first.weight, first.bias)), last.weight,
                        last.bias)

    def forward(self, c: Tensor | None = None) -> Independent:
        """The diagonal Gaussian for context ``c`` (the learned one without)."""
        params = self.params if self.net is None or c is None else self._mlp(c)
        loc, log_scale = params.split(self.features, dim=-1)
        bound = self.max_log_scale
        log_scale = bound * torch.tanh(log_scale / bound)
        # parameters are valid by construction: skip torch's argument checks (per call)
        if self.df:
            inner = StudentT(torch.full_like(loc, self.df), loc, log_scale.exp(),
                             validate_args=False)
        else:
            inner = Normal(loc, log_scale.exp(), validate_args=False)
        return Independent(inner, 1, validate_args=False)


class ResidualMADE(nn.Module):
    """The published models' MADE (nflows 0.14's default), as the hyper-network of zuko's
    ``MaskedAutoregressiveTransform``: ``[..., D + E]`` (features, then context) to
    ``[..., D * P]`` (each feature's ``P`` transform parameters together, as zuko's).

    ``h = M_in x + relu(W c)``, then ``R`` times ``h = h + M_1 relu(M_0 relu(h) + W_r c)``,
    then ``M_out h`` (biases omitted). Unlike zuko's MADE, the context enters every block.
    Masks follow nflows' degrees (hidden unit ``k`` has degree ``k mod max(1, D - 1) + 1``,
    a feature's degree is its rank in ``order`` plus one), so the first feature's parameters
    are biases only, as published; each block's last layer starts near zero
    (``U(-1e-3, 1e-3)``), so each residual block starts near the identity, and the output
    layer at zero, so the whole transform starts as the identity. zuko has no such block,
    hence this module.

    Args:
        order: ``[D]`` the autoregressive order (``order[i] > order[j]``: ``i`` sees ``j``).
        context: ``E``; hidden: ``H``; blocks: ``R``; params: ``P`` per feature.
        columns: ``[W]`` the feature each input column shows (default: one column per
            feature, ``arange(D)``); a feature shown in several columns (an angle's cosine
            and sine, ``flowbelief.models.circular``) gives each its degree. The input is
            then ``[..., W + E]``.
    """

    def __init__(self, order: Tensor, context: int, hidden: int, blocks: int, params: int,
                 columns: Tensor | None = None) -> None:
        super().__init__()
        features = len(order)
        self.features = features
        columns = torch.arange(features) if columns is None else columns.long()
        self.width = len(columns)
        degree_in = (order.long() + 1)[columns]                             # [W], 1..D
        degree_hidden = torch.arange(hidden) % max(1, features - 1) + min(1, features - 1)
        degree_out = (order.long() + 1).repeat_interleave(params)          # [D P]
        self.register_buffer("mask_in", degree_hidden[:, None] >= degree_in)
        self.register_buffer("mask_hidden", degree_hidden[:, None] >= degree_hidden)
        self.register_buffer("mask_out", degree_out[:, None] > degree_hidden)
        if context < 1:
            raise ValueError("the residual MADE needs a context (E >= 1)")
        self.input = nn.Linear(self.width, hidden)
        self.context = nn.Linear(context, hidden)
        self.blocks = nn.ModuleList()
        for _ in range(blocks):
            block = nn.ModuleDict({"first": nn.Linear(hidden, hidden),
                                   "context": nn.Linear(context, hidden),
                                   "second": nn.Linear(hidden, hidden)})
            nn.init.uniform_(block["second"].weight, -1e-3, 1e-3)
            nn.init.uniform_(block["second"].bias, -1e-3, 1e-3)
            self.blocks.append(block)
        self.output = nn.Linear(hidden, features * params)
        # each transform starts as the identity: nflows' sigmoid scale never exceeds 1 at
        # initialization, but zuko's affine scale is exp(log-scale) (up to 1e3 per block),
        # and a random output layer made some seeds start at losses of 1e14
        nn.init.zeros_(self.output.weight)
        nn.init.zeros_(self.output.bias)

    def forward(self, inputs: Tensor) -> Tensor:
        """Autoregressive parameters of ``inputs = [x, context]``."""
        x, c = inputs[..., : self.width], inputs[..., self.width:]
        h = nn.functional.linear(x, self.input.weight * self.mask_in, self.input.bias)
        h = h + torch.relu(self.context(c))
        for block in self.blocks:
            t = nn.functional.linear(torch.relu(h), block["first"].weight * self.mask_hidden,
                                     block["first"].bias)
            t = torch.relu(t + block["context"](c))
            h = h + nn.functional.linear(t, block["second"].weight * self.mask_hidden,
                                         block["second"].bias)
        return nn.functional.linear(h, self.output.weight * self.mask_out, self.output.bias)


def squash(x: Tensor, bound: float) -> Tensor:
    """``bound * tanh(x / bound)`` (``bound`` 0: ``x`` itself): a MADE's view of its inputs."""
    return bound * torch.tanh(x / bound) if bound else x


class BoundedMaskedAutoregressiveTransform(MaskedAutoregressiveTransform):
    """zuko's masked autoregressive transform whose hyper-network (the MADE) sees its
    inputs squashed, ``input_bound * tanh(x / input_bound)``: each feature's transform
    stays the univariate one (affine, spline ...) in that feature, with parameters that
    are bounded functions of the others (``input_bound`` 0: zuko's, unbounded).

    Far from the data a MADE with unbounded inputs extrapolates linearly, its shifts and
    log-scales run to their limits, and the inverse (sampling) compounds that over the
    blocks: draws of 10^30 and more, or not finite. With bounded inputs each block's
    inverse grows at most linearly in its input.
    """

    def __init__(self, *args: object, input_bound: float = 0.0,
                 log_scale_bound: float | None = None, **kwargs: object) -> None:
        affine = kwargs.get("univariate", MonotonicAffineTransform) is MonotonicAffineTransform
        if affine and log_scale_bound is not None:  # zuko's slope is exp(-bound)
            kwargs["univariate"] = partial(MonotonicAffineTransform,
                                           slope=math.exp(-log_scale_bound))
        super().__init__(*args, **kwargs)
        self.input_bound = float(input_bound)
        self.affine = affine
        self.log_scale_bound = ZUKO_LOG_SCALE_BOUND if log_scale_bound is None else \
            float(log_scale_bound)

    def meta(self, c: Tensor | None, x: Tensor) -> Transform:
        """The univariate transforms at ``x`` (their parameters from the squashed ``x``)."""
        return super().meta(c, squash(x, self.input_bound))


class ResidualMaskedAutoregressiveTransform(BoundedMaskedAutoregressiveTransform):
    """zuko's masked autoregressive transform with the published MADE (``ResidualMADE``)
    as its hyper-network (inputs bounded as ``BoundedMaskedAutoregressiveTransform``)."""

    def __init__(self, features: int, context: int, hidden: int, blocks: int,
                 order: Tensor | None = None, **kwargs: object) -> None:
        super().__init__(features=features, context=context, order=order,
                         hidden_features=[hidden], **kwargs)
        # zuko's ``order`` holds each feature's position (feature i sees j where
        # order[i] > order[j]); the same positions give nflows' degrees
        self.hyper = ResidualMADE(self.order, context, hidden, blocks, self.total)


def _autoregressive(config: FlowConfig, features: int, context: int, order: Tensor
                    ) -> LazyTransform:
    common = dict(features=features, context=context)
    if features > 1:  # zuko makes a one-feature transform element-wise (no order)
        common["order"] = order
    if features > 1:  # one feature: zuko's element-wise transform, an MLP of the context
        common["input_bound"] = config.made_input_bound
        if config.family == "maf":
            common["log_scale_bound"] = config.max_block_log_scale
    if config.residual_blocks and features > 1:
        made = partial(ResidualMaskedAutoregressiveTransform, hidden=config.hidden[0],
                       blocks=config.residual_blocks)
    elif features > 1:
        made = partial(BoundedMaskedAutoregressiveTransform,
                       hidden_features=list(config.hidden))
    else:
        made = partial(MaskedAutoregressiveTransform, hidden_features=list(config.hidden))
    if config.family == "maf":
        return made(**common)
    if config.family == "nsf":
        bins = config.bins
        return made(univariate=partial(MonotonicRQSTransform, slope=1e-3),
                    shapes=[(bins,), (bins,), (bins - 1,)], **common)
    return made(
        univariate=UMNN(signal=config.signal, stack=features,
                        hidden_features=list(config.signal_hidden)),
        shapes=[(config.signal,), ()], **common)


def build_flow(config: FlowConfig, features: int, context: int) -> Flow:
    """A conditional flow over ``features`` target dimensions given a ``context``-vector.

    Returns:
        A zuko ``Flow``; ``flow(c)`` with ``c [B, context]`` is a distribution with batch
        shape ``[B]`` and event shape ``[features]`` (in the flow's own, standardized units).
    """
    if features < 1:
        raise ValueError(f"the target needs at least one dimension, got {features}")
    generator = torch.Generator().manual_seed(config.seed)
    blocks: list[LazyTransform] = []
    for k in range(config.transforms):
        if config.permutation and features > 1:
            blocks.append(RandomPermutation(features, generator))
        if config.lu_linear and features > 1:
            blocks.append(LULinear(features))
        if config.family == "unaf" and k > 0:
            # UMNN inverses are found by bisection on [-10, 10]: keep features there (as zuko)
            blocks.append(UnconditionalTransform(SoftclipTransform, bound=11.0))
        order = torch.arange(features) if k % 2 == 0 or config.permutation else \
            torch.arange(features).flip(0)
        blocks.append(_autoregressive(config, features, context, order))
    base = ConditionalDiagNormal(features, context, config.base_hidden, config.max_log_scale,
                                 config.base_df)
    return Flow(blocks, base)
