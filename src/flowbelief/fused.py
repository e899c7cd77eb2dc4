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

``PackedFlow.pack(flow)`` gathers the tensors from the live parameters (differentiable,
so training uses it); pack once under ``torch.no_grad`` to serve many beliefs.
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

from flowbelief.flows import ConditionalDiagNormal, LULinear, RandomPermutation

__all__ = ["FusedAffineTransform", "PackedFlow", "fusable"]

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
              and all(isinstance(layer, (nn.Linear, nn.ReLU)) for layer in module.hyper)):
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
    """The flow's parameters, stacked per block (``K`` blocks, ``D`` features).

    Attributes:
        mix: ``K`` matrices ``[D, D]``: permutation then LU-linear, ``y = mix @ x``.
        mix_ladj: ``[]`` the sum of their log-determinants.
        x_weight: ``K`` first-layer weights on the features ``[H, D]`` (masked).
        c_weight, c_bias: ``[K H, E]``, ``[K H]``: every first layer's context part.
        layers: per block, the later layers ``(weight, bias)``; the last maps to
            ``2 D`` outputs ordered (shifts, raw log-scales).
        passes: sequential passes of the inverse.
        base: the base network (``None``: unconditional parameters ``base_params``).
    """

    mix: list[Tensor]
    mix_ladj: Tensor
    x_weight: list[Tensor]
    c_weight: Tensor
    c_bias: Tensor
    layers: list[list[tuple[Tensor, Tensor]]]
    passes: int
    hidden: int
    base: ConditionalDiagNormal
    _mix_inverse: list[Tensor] | None = None

    @classmethod
    def pack(cls, flow: Flow) -> PackedFlow:
        """Gather ``flow``'s parameters (a ``fusable`` flow; differentiable)."""
        blocks = _blocks(flow)
        if blocks is None or not isinstance(flow.base, ConditionalDiagNormal):
            raise ValueError("only the affine MADE flow (family 'maf') can be fused")
        made = [block[-1] for block in blocks]
        features = made[0].hyper[-1].out_features // made[0].total
        eye = torch.eye(features, dtype=made[0].hyper[0].weight.dtype,
                        device=made[0].hyper[0].weight.device)
        mixes, ladj = [], 0.0
        lus = [m for block in blocks for m in block if isinstance(m, LULinear)]
        if lus:
            matrices, ladj = _lu_matrices(lus)
            lu_of = dict(zip(map(id, lus), matrices, strict=True))
        for block in blocks:
            mix = eye
            for module in block[:-1]:
                if isinstance(module, RandomPermutation):
                    mix = mix[module.order]
                else:
                    mix = lu_of[id(module)] @ mix
            mixes.append(mix)
        firsts = [m.hyper[0] for m in made]
        weights = torch.stack([f.weight * f.mask for f in firsts])     # [K, H, D + E]
        hidden = weights.shape[1]
        # outputs of zuko's MADE are (shift_i, scale_i) interleaved: reorder to shifts, scales
        order = torch.cat([torch.arange(0, 2 * features, 2), torch.arange(1, 2 * features, 2)])
        layers = []
        for m in made:
            rest = [layer for layer in list(m.hyper)[1:] if isinstance(layer, nn.Linear)]
            packed = [(layer.weight * layer.mask, layer.bias) for layer in rest]
            last_w, last_b = packed[-1]
            packed[-1] = (last_w[order], last_b[order])
            layers.append(packed)
        return cls(mix=mixes, mix_ladj=torch.as_tensor(ladj, dtype=eye.dtype),
                   x_weight=list(weights[..., :features].unbind(0)),
                   c_weight=weights[..., features:].reshape(-1, weights.shape[-1] - features),
                   c_bias=torch.cat([f.bias for f in firsts]), layers=layers,
                   passes=made[0].passes, hidden=hidden, base=flow.base)

    @property
    def features(self) -> int:
        return self.mix[0].shape[0]

    @property
    def mix_inverse(self) -> list[Tensor]:
        """The inverses of ``mix`` (computed once, on first use)."""
        if self._mix_inverse is None:
            self._mix_inverse = list(torch.linalg.inv(torch.stack(self.mix)).unbind(0))
        return self._mix_inverse

    def distribution(self, context: Tensor, loc: Tensor | None = None,
                     scale: Tensor | None = None) -> NormalizingFlow:
        """The flow given ``context [B, E]``, with an optional standardization ``(x - loc) /
        scale`` in front (so that its samples and densities are in physical units)."""
        base = self.base(context)
        return NormalizingFlow(FusedAffineTransform(self, context, loc, scale), base)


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
        loc, scale: optional ``[D]`` standardization applied first.
    """

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True

    def __init__(self, packed: PackedFlow, context: Tensor, loc: Tensor | None = None,
                 scale: Tensor | None = None) -> None:
        super().__init__()
        self.packed = packed
        self.context = context
        k = len(packed.mix)
        hc = F.linear(context, packed.c_weight, packed.c_bias)
        self.hc = hc.unflatten(-1, (k, packed.hidden))                # [B, K, H]
        self.hc_blocks = self.hc.unbind(-2)
        self.loc, self.scale = loc, scale
        self._zero_pass: list[tuple[Tensor, Tensor]] | None = None

    def _made(self, k: int, x: Tensor) -> tuple[Tensor, Tensor]:
        """Shift and log-scale ``[..., B, D]`` of block ``k``'s MADE at input ``x``."""
        packed = self.packed
        h = F.linear(x, packed.x_weight[k]) + self.hc_blocks[k]
        for weight, bias in packed.layers[k]:
            h = F.linear(torch.relu(h), weight, bias)
        shift, raw = h.chunk(2, dim=-1)
        return shift, _soft_log_scale(raw)

    def _entry(self) -> tuple[Tensor, Tensor | None]:
        """The first block's mixing matrix and bias, with the standardization folded in."""
        mix = self.packed.mix[0]
        if self.loc is None:
            return mix, None
        mix = mix / self.scale
        return mix, -(mix @ self.loc)

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        packed = self.packed
        ladj = packed.mix_ladj
        if self.loc is not None:
            ladj = ladj - self.scale.log().sum()
        total = None
        x = x.to(ladj.dtype)
        for k, mix in enumerate(packed.mix):
            x = F.linear(x, *self._entry()) if k == 0 else F.linear(x, mix)
            shift, log_scale = self._made(k, x)
            x = torch.addcmul(shift, x, log_scale.exp())
            total = log_scale if total is None else total + log_scale
        return x, total.sum(-1) + ladj

    def _call(self, x: Tensor) -> Tensor:
        return self.call_and_ladj(x)[0]

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        return self.call_and_ladj(x)[1]

    def _first_pass(self) -> list[tuple[Tensor, Tensor]]:
        """Each MADE's shift and inverse scale at input 0 (its first inverse pass), per context."""
        if self._zero_pass is None:
            packed, passes = self.packed, []
            for k in range(len(packed.mix)):
                h = self.hc_blocks[k]
                for weight, bias in packed.layers[k]:
                    h = F.linear(torch.relu(h), weight, bias)
                shift, raw = h.chunk(2, dim=-1)
                passes.append((shift, torch.exp(-_soft_log_scale(raw))))
            self._zero_pass = passes
        return self._zero_pass

    def _inverse(self, z: Tensor) -> Tensor:
        packed = self.packed
        first = self._first_pass()
        z = z.to(packed.mix_ladj.dtype)
        for k in reversed(range(len(packed.mix))):
            shift, inv_scale = first[k]
            x = (z - shift) * inv_scale
            for _ in range(packed.passes - 1):
                shift, log_scale = self._made(k, x)
                x = (z - shift) * torch.exp(-log_scale)
            if k == 0 and self.loc is not None:  # and back to physical units
                z = F.linear(x, self.scale[:, None] * packed.mix_inverse[0], self.loc)
            else:
                z = F.linear(x, packed.mix_inverse[k])
        return z

