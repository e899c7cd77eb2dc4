"""A fused evaluator of the paper's affine flow: the same function as the zuko blocks,
in far fewer tensor operations.

The zuko flow of ``flows.build_flow`` (family ``maf``) is the model and owns the
parameters; this module only computes the *same* bijection faster, which matters because
the paper's flow is tiny (2 features, MADEs with 4 hidden units) and its cost is almost
all per-operation overhead. Per call, zuko builds about 30 transform objects, and each
MADE concatenates the context to its input and re-masks its weights. Here instead:

- the permutation and the LU-linear map of every block are merged into one ``D x D``
  matrix, all ``K`` of them built at once;
- all ``K`` MADE masks are applied at once, and the context part of every MADE's first
  layer (the bulk of its inputs) is one matrix product for all blocks, computed once per
  context, not once per point;
- the log-scales of all blocks are summed once at the end.

The result is exact up to floating-point rounding (tested against zuko on random models
in both directions, with gradients). No library offers this: zuko and nflows both
evaluate their blocks one Python object at a time.

``PackedFlow.pack(flow, loc, scale)`` gathers the tensors from the live parameters, with
an optional standardization ``(x - loc) / scale`` folded into the first block
(differentiable, so training uses it); pack once under ``torch.no_grad`` to serve many
beliefs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.distributions import Transform, constraints
from zuko.distributions import NormalizingFlow
from zuko.flows import Flow, MaskedAutoregressiveTransform
from zuko.transforms import MonotonicAffineTransform

from flowbelief.flows import ConditionalDiagNormal, LULinear, RandomPermutation, ResidualMADE

__all__ = ["CompiledBelief", "CompiledFlow", "FusedAffineTransform", "PackedFlow", "fusable"]

# MonotonicAffineTransform's soft bound on log-scales: a / (1 + |a / log(slope)|), slope 1e-3
_LOG_SLOPE = -math.log(1e-3)


def _blocks(flow: Flow) -> list[list[nn.Module]] | None:
    """The flow's blocks, each [permutation?, LU-linear?, MADE], or None if not of that form."""
    blocks, current = [], []
    for module in flow.transform.transforms:
        if isinstance(module, (RandomPermutation, LULinear)):
            current.append(module)
        elif (isinstance(module, MaskedAutoregressiveTransform)
              and module.univariate is MonotonicAffineTransform and module.total == 2
              and (isinstance(module.hyper, ResidualMADE)
                   or all(isinstance(layer, (nn.Linear, nn.ReLU)) for layer in module.hyper))):
            blocks.append([*current, module])
            current = []
        else:
            return None
    if current or not blocks:
        return None
    return blocks


def fusable(flow: Flow) -> bool:
    """Whether ``flow`` is of the paper's form (affine MADE blocks over a diagonal normal)."""
    return isinstance(flow.base, ConditionalDiagNormal) and _blocks(flow) is not None


@dataclass
class PackedFlow:
    """The flow's parameters, stacked per block (``K`` blocks, ``D`` features, ``H`` hidden).

    Attributes:
        mix: ``K`` matrices ``[D, D]``: permutation then LU-linear, ``y = mix @ x``; the
            first one also standardizes, ``y = mix[0] @ x + entry_bias``.
        entry_bias: ``[D]`` or None (no standardization).
        loc: ``[D]`` or None: the standardization's location (the inverse's exit bias).
        ladj: ``[]`` the log-determinant of all the linear parts (and the standardization).
        x_weight: ``K`` first-layer weights on the features ``[H, D]`` (masked).
        c_weight, c_bias: ``[K C H, E]``, ``[K C H]``: every context product of every
            MADE (``C = 1``: the first layer's context part; residual MADEs: ``C = 1 + R``,
            the context layer and each residual block's, biases folded in).
        layers: per block, the later layers ``(weight, bias)``; the last maps to
            ``2 D`` outputs ordered (shifts, raw log-scales). Residual MADEs: per residual
            block ``(first, None), (second, bias)``, then the output layer.
        residual: ``R``, residual blocks per MADE (0: zuko's MADE).
        entry_hidden: ``[K, H]`` or None: residual MADEs' input-layer biases.
        passes: sequential passes of the inverse.
        base: the base distribution's network.
    """

    mix: list[Tensor]
    entry_bias: Tensor | None
    loc: Tensor | None
    ladj: Tensor
    x_weight: list[Tensor]
    c_weight: Tensor
    c_bias: Tensor
    layers: list[list[tuple[Tensor, Tensor]]]
    passes: int
    hidden: int
    base: ConditionalDiagNormal
    residual: int = 0
    entry_hidden: Tensor | None = None
    _mix_inverse: list[Tensor] | None = None
    _entries: list[tuple[Tensor, Tensor | None]] | None = None
    _stacked: list[tuple[Tensor, Tensor]] | None = None

    @classmethod
    def pack(cls, flow: Flow, loc: Tensor | None = None, scale: Tensor | None = None
             ) -> PackedFlow:
        """Gather ``flow``'s parameters (a ``fusable`` flow; differentiable).

        Args:
            flow: the zuko flow from ``flows.build_flow`` (family ``maf``).
            loc, scale: ``[D]``: a standardization ``(x - loc) / scale`` in front of the
                flow (so that its samples and densities are in physical units).
        """
        blocks = _blocks(flow)
        if blocks is None or not isinstance(flow.base, ConditionalDiagNormal):
            raise ValueError("only the affine MADE flow (family 'maf') can be fused")
        made = [block[-1] for block in blocks]
        if isinstance(made[0].hyper, ResidualMADE):
            return cls._pack_residual(blocks, flow.base, loc, scale)
        features = made[0].hyper[-1].out_features // made[0].total
        mixes, entry_bias, ladj = _mixes(blocks, features, made[0].hyper[0].weight, loc, scale)
        firsts = [m.hyper[0] for m in made]
        weights = torch.stack([f.weight * f.mask for f in firsts])     # [K, H, D + E]
        order = _shifts_then_scales(features)
        layers = []
        for m in made:
            rest = [layer for layer in list(m.hyper)[1:] if isinstance(layer, nn.Linear)]
            packed = [(layer.weight * layer.mask, layer.bias) for layer in rest]
            last_w, last_b = packed[-1]
            packed[-1] = (last_w[order], last_b[order])
            layers.append(packed)
        return cls(mix=mixes, entry_bias=entry_bias, loc=loc, ladj=ladj,
                   x_weight=list(weights[..., :features].unbind(0)),
                   c_weight=weights[..., features:].reshape(-1, weights.shape[-1] - features),
                   c_bias=torch.cat([f.bias for f in firsts]), layers=layers,
                   passes=made[0].passes, hidden=weights.shape[1], base=flow.base)

    @classmethod
    def _pack_residual(cls, blocks: list[list[nn.Module]], base: ConditionalDiagNormal,
                       loc: Tensor | None, scale: Tensor | None) -> PackedFlow:
        """``pack`` for residual MADEs (``flows.ResidualMADE``)."""
        hypers = [block[-1].hyper for block in blocks]
        features = hypers[0].features
        weight = hypers[0].input.weight
        mixes, entry_bias, ladj = _mixes(blocks, features, weight, loc, scale)
        order = _shifts_then_scales(features)
        c_weights, c_biases, layers = [], [], []
        for m in hypers:
            c_weights.append(m.context.weight)
            c_biases.append(m.context.bias)
            packed = []
            for block in m.blocks:
                c_weights.append(block["context"].weight)
                c_biases.append(block["context"].bias + block["first"].bias)
                packed += [(block["first"].weight * m.mask_hidden, None),
                           (block["second"].weight * m.mask_hidden, block["second"].bias)]
            packed.append(((m.output.weight * m.mask_out)[order], m.output.bias[order]))
            layers.append(packed)
        return cls(mix=mixes, entry_bias=entry_bias, loc=loc, ladj=ladj,
                   x_weight=[m.input.weight * m.mask_in for m in hypers],
                   c_weight=torch.cat(c_weights), c_bias=torch.cat(c_biases), layers=layers,
                   passes=blocks[0][-1].passes, hidden=weight.shape[0], base=base,
                   residual=len(hypers[0].blocks),
                   entry_hidden=torch.stack([m.input.bias for m in hypers]))

    @property
    def features(self) -> int:
        return self.mix[0].shape[0]

    @property
    def entries(self) -> list[tuple[Tensor, Tensor | None]]:
        """Per block, ``[D + H, D]`` weights and bias of ``x -> (mix x, x_weight mix x)``."""
        if self._entries is None:
            weights = torch.cat([torch.stack(self.mix),
                                 torch.stack(self.x_weight) @ torch.stack(self.mix)], 1)
            biases = [None] * len(self.mix)
            if self.entry_bias is not None:
                biases[0] = torch.cat([self.entry_bias, self.x_weight[0] @ self.entry_bias])
            self._entries = list(zip(weights.unbind(0), biases, strict=True))
        return self._entries

    @property
    def stacked(self) -> list[tuple[Tensor, Tensor]]:
        """``layers`` stacked over blocks, ``([K, O, I], [K, O])`` each (for sampling only,
        so built on first use, not in every training step)."""
        if self._stacked is None:
            self._stacked = [
                (torch.stack([block[i][0] for block in self.layers]),
                 None if self.layers[0][i][1] is None
                 else torch.stack([block[i][1] for block in self.layers]))
                for i in range(len(self.layers[0]))]
        return self._stacked

    @property
    def mix_inverse(self) -> list[Tensor]:
        """The inverses of ``mix`` (computed once, on first use)."""
        if self._mix_inverse is None:
            self._mix_inverse = list(torch.linalg.inv(torch.stack(self.mix)).unbind(0))
        return self._mix_inverse

    def distribution(self, context: Tensor) -> NormalizingFlow:
        """The flow given ``context [B, E]``: batch shape ``[B]``, event shape ``[D]``."""
        return NormalizingFlow(FusedAffineTransform(self, context), self.base(context))


def _shifts_then_scales(features: int) -> Tensor:
    """zuko's MADEs output (shift_i, scale_i) interleaved: the order of shifts, then scales."""
    return torch.cat([torch.arange(0, 2 * features, 2), torch.arange(1, 2 * features, 2)])


def _mixes(blocks: list[list[nn.Module]], features: int, like: Tensor, loc: Tensor | None,
           scale: Tensor | None) -> tuple[list[Tensor], Tensor | None, Tensor]:
    """Each block's permutation and LU map as one ``[D, D]`` matrix, the standardization
    folded into the first (``mix``, ``entry_bias``), and the log-determinant of them all."""
    eye = torch.eye(features, dtype=like.dtype, device=like.device)
    ladj = torch.zeros((), dtype=like.dtype, device=like.device)
    lus = [m for block in blocks for m in block if isinstance(m, LULinear)]
    lu_of = {}
    if lus:
        matrices, ladj = _lu_matrices(lus)
        lu_of = dict(zip(map(id, lus), matrices, strict=True))
    mixes = []
    for block in blocks:
        mix = eye
        for module in block[:-1]:
            mix = mix[module.order] if isinstance(module, RandomPermutation) \
                else lu_of[id(module)] @ mix
        mixes.append(mix)
    entry_bias = None
    if loc is not None:
        mixes[0] = mixes[0] / scale
        entry_bias = -(mixes[0] @ loc)
        ladj = ladj - scale.log().sum()
    return mixes, entry_bias, ladj


def _lu_matrices(lus: list[LULinear]) -> tuple[list[Tensor], Tensor]:
    """``L U`` of every LU-linear module at once (``L`` lower with the diagonal), and the sum
    of their log-determinants."""
    lower = torch.stack([lu.lower for lu in lus])
    upper = torch.stack([lu.upper for lu in lus])
    diag = torch.stack([F.softplus(lu.diag) + lu.eps for lu in lus])
    eye = torch.eye(lower.shape[-1], dtype=lower.dtype, device=lower.device)
    low = torch.tril(lower, -1) + torch.diag_embed(diag)
    up = torch.triu(upper, 1) + eye
    return list((low @ up).unbind(0)), diag.log().sum()


def _soft_log_scale(raw: Tensor) -> Tensor:
    return raw / (1 + raw.abs() / _LOG_SLOPE)


class FusedAffineTransform(Transform):
    """Target ``x`` (``[..., B, D]``) to latent ``z``: the flow's bijection for ``B`` contexts.

    Args:
        packed: the flow's parameters.
        context: ``[B, E]`` context vectors.
    """

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, packed: PackedFlow, context: Tensor) -> None:
        super().__init__()
        self.packed = packed
        hc = F.linear(context, packed.c_weight, packed.c_bias)
        k, r = len(packed.mix), packed.residual
        if r:
            parts = hc.unflatten(-1, (k, 1 + r, packed.hidden))  # [B, K, 1 + R, H]
            self.hc = torch.relu(parts[..., 0, :]) + packed.entry_hidden
            self.residual_context = parts[..., 1:, :]           # [B, K, R, H]
            self.residual_blocks = [block.unbind(-2)
                                    for block in self.residual_context.unbind(-3)]
        else:
            self.hc = hc.unflatten(-1, (k, packed.hidden))  # [B, K, H]
        self.hc_blocks = self.hc.unbind(-2)
        self._first: tuple[list[Tensor], list[Tensor]] | None = None

    def _made(self, k: int, x: Tensor, first: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Shift and log-scale ``[..., B, D]`` of block ``k``'s MADE at input ``x`` (``first``:
        its first layer's feature part, if already computed)."""
        if first is None:
            first = F.linear(x, self.packed.x_weight[k])
        h = first + self.hc_blocks[k]
        layers = self.packed.layers[k]
        if self.packed.residual:
            for r, context in enumerate(self.residual_blocks[k]):
                (inner, _), (outer, bias) = layers[2 * r], layers[2 * r + 1]
                t = torch.relu(F.linear(torch.relu(h), inner) + context)
                h = h + F.linear(t, outer, bias)
            h = F.linear(h, *layers[-1])
        else:
            for weight, bias in layers:
                h = F.linear(torch.relu(h), weight, bias)
        shift, raw = h.chunk(2, dim=-1)
        return shift, _soft_log_scale(raw)

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        packed = self.packed
        x = x.to(packed.ladj.dtype)
        total = None
        d = packed.features
        for k, (weight, bias) in enumerate(packed.entries):
            # one product gives the mixed features and the MADE's first layer on them
            both = F.linear(x, weight, bias)
            x, first = both[..., :d], both[..., d:]
            shift, log_scale = self._made(k, x, first)
            x = torch.addcmul(shift, x, log_scale.exp())
            total = log_scale if total is None else total + log_scale
        return x, total.sum(-1) + packed.ladj

    def _call(self, x: Tensor) -> Tensor:
        return self.call_and_ladj(x)[0]

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        return self.call_and_ladj(x)[1]

    def _first_pass(self) -> tuple[list[Tensor], list[Tensor]]:
        """The first inverse pass of every MADE, ``x = offset + z * inverse_scale``, at input
        0, per context: all blocks at once, since they depend on the context only."""
        if self._first is None:
            h = self.hc                                                # [B, K, H]
            stacked = self.packed.stacked
            if self.packed.residual:
                for r in range(self.packed.residual):
                    (inner, _), (outer, bias) = stacked[2 * r], stacked[2 * r + 1]
                    t = torch.einsum("bki,koi->bko", torch.relu(h), inner)
                    t = torch.relu(t + self.residual_context[..., r, :])
                    h = h + torch.einsum("bki,koi->bko", t, outer) + bias
                weight, bias = stacked[-1]
                h = torch.einsum("bki,koi->bko", h, weight) + bias
            else:
                for weight, bias in stacked:
                    h = torch.einsum("bki,koi->bko", torch.relu(h), weight) + bias
            shift, raw = h.chunk(2, dim=-1)
            inverse = torch.exp(-_soft_log_scale(raw))
            self._first = (-shift * inverse).unbind(-2), inverse.unbind(-2)
        return self._first

    def _inverse(self, z: Tensor) -> Tensor:
        packed = self.packed
        z = z.to(packed.ladj.dtype)
        offsets, inverse_scales = self._first_pass()
        for k in reversed(range(len(packed.mix))):
            x = torch.addcmul(offsets[k], z, inverse_scales[k])
            for _ in range(packed.passes - 1):
                shift, log_scale = self._made(k, x)
                x = (z - shift) / log_scale.exp()
            z = F.linear(x, packed.mix_inverse[k], packed.loc if k == 0 else None)
        return z


class CompiledFlow:
    """``torch.compile``'d serving of a packed flow: ``distribution(context)`` gives beliefs
    whose ``log_prob`` and ``sample`` run as compiled programs (the same numbers as
    ``PackedFlow.distribution``, to float rounding).

    Compiling takes tens of seconds or more, once per process and model size: ``warm_up``
    compiles the shapes a streaming filter uses (one context; one point and many points),
    so later calls are fast. For serving only (no gradients); the packed weights are
    frozen.
    """

    def __init__(self, packed: PackedFlow) -> None:
        self.packed = packed

        def log_prob(context: Tensor, x: Tensor) -> Tensor:
            return packed.distribution(context).log_prob(x)

        def from_noise(context: Tensor, noise: Tensor) -> Tensor:
            dist = packed.distribution(context)
            normal = dist.base.base_dist
            return dist.transform.inv(normal.loc + normal.scale * noise)

        self.log_prob = torch.compile(log_prob, dynamic=True)
        self.from_noise = torch.compile(from_noise, dynamic=True)

    def distribution(self, context: Tensor) -> CompiledBelief:
        """The flow given ``context [B, E]``: batch shape ``[B]``, event shape ``[D]``."""
        return CompiledBelief(self, context)

    def warm_up(self, context: Tensor, samples: int = 100) -> None:
        """Compile for contexts like ``context [B, E]``, at one point and at many."""
        with torch.no_grad():
            dist = self.distribution(context)
            for n in (1, samples):
                dist.log_prob(dist.sample((n,)))


class CompiledBelief(torch.distributions.Distribution):
    """A belief whose ``log_prob`` and ``sample`` are ``CompiledFlow`` programs."""

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False

    def __init__(self, programs: CompiledFlow, context: Tensor) -> None:
        self.programs = programs
        self.context = context
        super().__init__(context.shape[:1], torch.Size([programs.packed.features]),
                         validate_args=False)

    def log_prob(self, value: Tensor) -> Tensor:
        return self.programs.log_prob(self.context, value)

    def sample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        shape = self._extended_shape(torch.Size(sample_shape))
        # the draw the eager flow makes (``Normal.rsample``), outside the compiled program
        noise = torch.empty(shape, dtype=self.context.dtype,
                            device=self.context.device).normal_()
        with torch.no_grad():
            return self.programs.from_noise(self.context, noise)
