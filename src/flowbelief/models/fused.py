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
evaluate their blocks one Python object at a time. On the CPU the density pass
(``log_prob``, training) goes further: ``flowbelief.models.native``'s compiled kernel runs all
blocks in one loop from the packed weights (``PackedFlow.kernel_weights``), and so does
the inverse where no gradient is recorded (``sample``; ``PackedFlow.inverse_weights``);
``rsample`` under autograd keeps the tensor path.

``PackedFlow.pack(flow, loc, scale)`` gathers the tensors from the live parameters (a few
stacking operations per kind of parameter), with an optional standardization
``(x - loc) / scale`` folded into the first block (differentiable, so training uses it);
pack once under ``torch.no_grad`` to serve many beliefs.
"""

from __future__ import annotations

__all__ = ["CompiledBelief", "CompiledFlow", "FusedAffineTransform", "PackedFlow", "fusable"]

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.distributions import Transform, constraints
from zuko.distributions import NormalizingFlow
from zuko.flows import Flow, MaskedAutoregressiveTransform
from zuko.transforms import MonotonicAffineTransform

from flowbelief.models import native
from flowbelief.models.flows import (
    ZUKO_LOG_SCALE_BOUND,
    BoundedMaskedAutoregressiveTransform,
    ConditionalDiagNormal,
    LULinear,
    RandomPermutation,
    ResidualMADE,
    squash,
)


def _blocks(flow: Flow) -> list[list[nn.Module]] | None:
    """The flow's blocks, each [permutation?, LU-linear?, MADE], or None if not of that form."""
    blocks, current = [], []
    for module in flow.transform.transforms:
        if isinstance(module, (RandomPermutation, LULinear)):
            current.append(module)
        elif (isinstance(module, MaskedAutoregressiveTransform)
              and (module.affine if isinstance(module, BoundedMaskedAutoregressiveTransform)
                   else module.univariate is MonotonicAffineTransform) and module.total == 2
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
    """Whether ``flow`` is of the paper's form (affine MADE blocks over a diagonal normal;
    a flow with circular dimensions, ``flowbelief.models.circular``, never is)."""
    return isinstance(flow.base, ConditionalDiagNormal) and _blocks(flow) is not None


@dataclass
class PackedFlow:
    """The flow's parameters, stacked over its ``K`` blocks (``D`` features, ``H`` hidden).

    Attributes:
        mix: ``[K, D, D]``: each block's permutation then LU-linear, ``y = mix[k] @ x``;
            the first one also standardizes, ``y = mix[0] @ x + entry_bias``.
        entry_bias: ``[D]`` or None (no standardization).
        loc: ``[D]`` or None: the standardization's location (the inverse's exit bias).
        ladj: ``[]`` the log-determinant of all the linear parts (and the standardization).
        x_weight: ``[K, H, D]`` first-layer weights on the features (masked).
        c_weight, c_bias: ``[K C H, E]``, ``[K C H]``: every context product of every
            MADE (``C = 1``: the first layer's context part; residual MADEs: ``C = 1 + R``,
            the context layer and each residual block's, biases folded in).
        stacked: per later layer, ``([K, O, I], [K, O] or None)``; the last maps to ``2 D``
            outputs ordered (shifts, raw log-scales). Residual MADEs: per residual block
            ``(first, None), (second, bias)``, then the output layer.
        passes: sequential passes of the inverse.
        hidden: ``H``.
        base: the base distribution's network.
        residual: ``R``, residual blocks per MADE (0: zuko's MADE).
        entry_hidden: ``[K, H]`` or None: residual MADEs' input-layer biases.
        input_bound: the MADEs' input bound (``flows.BoundedMaskedAutoregressiveTransform``;
            0: none).
        log_slope: the soft bound ``L`` of every block's log-scale, ``a / (1 + |a| / L)``.
    """

    mix: Tensor
    entry_bias: Tensor | None
    loc: Tensor | None
    ladj: Tensor
    x_weight: Tensor
    c_weight: Tensor
    c_bias: Tensor
    stacked: list[tuple[Tensor, Tensor | None]]
    passes: int
    hidden: int
    base: ConditionalDiagNormal
    residual: int = 0
    entry_hidden: Tensor | None = None
    input_bound: float = 0.0
    log_slope: float = ZUKO_LOG_SCALE_BOUND
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def pack(cls, flow: Flow, loc: Tensor | None = None, scale: Tensor | None = None
             ) -> PackedFlow:
        """Gather ``flow``'s parameters (a ``fusable`` flow; differentiable), a few stacking
        operations per kind of parameter (this runs in every training step).

        Args:
            flow: the zuko flow from ``flows.build_flow`` (family ``maf``).
            loc, scale: ``[D]``: a standardization ``(x - loc) / scale`` in front of the
                flow (so that its samples and densities are in physical units).
        """
        blocks = _blocks(flow)
        if blocks is None or not isinstance(flow.base, ConditionalDiagNormal):
            raise ValueError("only the affine MADE flow (family 'maf') can be fused")
        made = [block[-1] for block in blocks]
        bound = _shared(made, "MADE input bounds", "input_bound", 0.0)
        log_slope = _shared(made, "log-scale bounds", "log_scale_bound", ZUKO_LOG_SCALE_BOUND)
        if isinstance(made[0].hyper, ResidualMADE):
            packed = cls._pack_residual(blocks, flow.base, loc, scale)
            packed.input_bound, packed.log_slope = bound, log_slope
            return packed
        features = made[0].hyper[-1].out_features // made[0].total
        firsts = [m.hyper[0] for m in made]
        weights = _stack(f.weight for f in firsts) * _stack(f.mask for f in firsts)
        mix, entry_bias, ladj = _mixes(blocks, features, weights, loc, scale)
        order = _shifts_then_scales(features)
        rest = [[layer for layer in list(m.hyper)[1:] if isinstance(layer, nn.Linear)]
                for m in made]
        stacked = []
        for i in range(len(rest[0])):
            weight = _stack(r[i].weight for r in rest) * _stack(r[i].mask for r in rest)
            bias = _stack(r[i].bias for r in rest)
            stacked.append((weight, bias))
        stacked[-1] = (stacked[-1][0][:, order], stacked[-1][1][:, order])
        return cls(mix=mix, entry_bias=entry_bias, loc=loc, ladj=ladj,
                   x_weight=weights[..., :features],
                   c_weight=weights[..., features:].reshape(-1, weights.shape[-1] - features),
                   c_bias=_stack(f.bias for f in firsts).reshape(-1), stacked=stacked,
                   passes=made[0].passes, hidden=weights.shape[1], base=flow.base,
                   input_bound=bound, log_slope=log_slope)

    @classmethod
    def _pack_residual(cls, blocks: list[list[nn.Module]], base: ConditionalDiagNormal,
                       loc: Tensor | None, scale: Tensor | None) -> PackedFlow:
        """``pack`` for residual MADEs (``flows.ResidualMADE``)."""
        hypers = [block[-1].hyper for block in blocks]
        features, k, r = hypers[0].features, len(hypers), len(hypers[0].blocks)
        h = hypers[0].input.weight.shape[0]
        x_weight = _stack(m.input.weight for m in hypers) * _stack(m.mask_in for m in hypers)
        mix, entry_bias, ladj = _mixes(blocks, features, x_weight, loc, scale)
        inner_blocks = [block for m in hypers for block in m.blocks]
        c_weight = _stack(w for m in hypers for w in (
            m.context.weight, *(block["context"].weight for block in m.blocks)))
        c_bias = _stack(b for m in hypers for b in (
            m.context.bias, *(block["context"].bias for block in m.blocks))).view(k, 1 + r, h)
        mask_hidden = _stack(m.mask_hidden for m in hypers)[:, None]
        inner = _stack(b["first"].weight for b in inner_blocks).view(k, r, h, h) * mask_hidden
        outer = _stack(b["second"].weight for b in inner_blocks).view(k, r, h, h) * mask_hidden
        outer_bias = _stack(b["second"].bias for b in inner_blocks).view(k, r, h)
        if r:
            first_bias = _stack(b["first"].bias for b in inner_blocks).view(k, r, h)
            c_bias = torch.cat([c_bias[:, :1], c_bias[:, 1:] + first_bias], 1)
        order = _shifts_then_scales(features)
        out_weight = (_stack(m.output.weight for m in hypers)
                      * _stack(m.mask_out for m in hypers))[:, order]
        out_bias = _stack(m.output.bias for m in hypers)[:, order]
        stacked = [layer for i in range(r)
                   for layer in ((inner[:, i], None), (outer[:, i], outer_bias[:, i]))]
        packed = cls(mix=mix, entry_bias=entry_bias, loc=loc, ladj=ladj, x_weight=x_weight,
                     c_weight=c_weight.reshape(-1, c_weight.shape[-1]),
                     c_bias=c_bias.reshape(-1), stacked=[*stacked, (out_weight, out_bias)],
                     passes=blocks[0][-1].passes, hidden=h, base=base, residual=r,
                     entry_hidden=_stack(m.input.bias for m in hypers))
        packed._cache["residual"] = (inner, outer, outer_bias)
        return packed

    @property
    def features(self) -> int:
        """The target's length ``D``."""
        return self.mix.shape[-1]

    def _cached(self, key: str, build: Callable[[], object]) -> object:
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    @property
    def x_weight_blocks(self) -> tuple[Tensor, ...]:
        """``x_weight`` per block (views)."""
        return self._cached("x_weight", lambda: self.x_weight.unbind(0))

    @property
    def layers(self) -> list[list[tuple[Tensor, Tensor | None]]]:
        """``stacked`` per block: ``layers[k][i]`` is block ``k``'s ``(weight, bias)``."""
        def build() -> list[list[tuple[Tensor, Tensor | None]]]:
            columns = [list(zip(w.unbind(0), [None] * len(self.mix) if b is None
                                else b.unbind(0), strict=True)) for w, b in self.stacked]
            return [list(block) for block in zip(*columns, strict=True)]
        return self._cached("layers", build)

    @property
    def entries(self) -> list[tuple[Tensor, Tensor | None]]:
        """Per block, ``[D + H, D]`` weights and bias of ``x -> (mix x, x_weight mix x)``."""
        def build() -> list[tuple[Tensor, Tensor | None]]:
            weights = torch.cat([self.mix, self.x_weight @ self.mix], 1)
            biases = [None] * len(self.mix)
            if self.entry_bias is not None:
                biases[0] = torch.cat([self.entry_bias, self.x_weight[0] @ self.entry_bias])
            return list(zip(weights.unbind(0), biases, strict=True))
        return self._cached("entries", build)

    @property
    def kernel_weights(self) -> tuple[Tensor, ...] | None:
        """The weights in ``native.affine_flow_density``'s layout, or None where the
        compiled kernels do not cover this flow (then the tensor path runs)."""
        def build() -> tuple[Tensor, ...]:
            r, first = self.residual, self.mix
            if (r == 0 and len(self.stacked) != 1) or not native.supports(
                    self.features, self.hidden, r, first.dtype, first.device):
                return ()
            k, h, d = len(self.mix), self.hidden, self.features
            if r:
                inner, outer, outer_bias = self._cache["residual"]
            else:
                inner = outer = first.new_zeros(k, 0, h, h)
                outer_bias = first.new_zeros(k, 0, h)
            entry = self.entry_bias if self.entry_bias is not None else first.new_zeros(d)
            return tuple(t.contiguous() for t in (self.mix, entry, self.x_weight, inner, outer,
                                                  outer_bias, *self.stacked[-1]))
        return self._cached("kernel", build) or None

    @property
    def density_kernel(self) -> native.DensityKernel | None:
        """``native.affine_flow_density`` prepared once for ``kernel_weights`` (for passes
        that record no gradient in the weights), or None where the kernels do not cover
        this flow."""
        def build() -> native.DensityKernel | tuple:
            weights = self.kernel_weights
            if weights is None or any(w.requires_grad for w in weights):
                return ()
            return native.DensityKernel(weights, self.log_slope, self.input_bound)
        return self._cached("density_kernel", build) or None

    @property
    def no_residual(self) -> Tensor:
        """``[1, K, 0, H]``: the kernels' empty residual context terms (zuko's MADE)."""
        return self._cached("no_residual", lambda: self.mix.new_zeros(
            1, len(self.mix), 0, self.hidden))

    @property
    def inverse_weights(self) -> tuple[Tensor, ...] | None:
        """The weights in ``native.affine_flow_inverse``'s layout (``kernel_weights`` with
        each block's inverse mixing ``[K, D, D]`` and the exit bias ``loc [D]`` in front), or
        None where the compiled kernels do not cover this flow. No gradients."""
        def build() -> tuple[Tensor, ...]:
            forward = self.kernel_weights
            if forward is None:
                return ()
            with torch.no_grad():
                exit_bias = self.mix.new_zeros(self.features) if self.loc is None else self.loc
                return (torch.linalg.inv(self.mix).contiguous(), exit_bias.contiguous(),
                        *forward[2:])
        return self._cached("inverse_kernel", build) or None

    @property
    def mix_inverse(self) -> tuple[Tensor, ...]:
        """The inverses of ``mix`` per block (computed once, on first use)."""
        return self._cached("mix_inverse", lambda: torch.linalg.inv(self.mix).unbind(0))

    def distribution(self, context: Tensor) -> NormalizingFlow:
        """The flow given ``context [B, E]``: batch shape ``[B]``, event shape ``[D]``."""
        return NormalizingFlow(FusedAffineTransform(self, context), self.base(context))


def _shared(made: list[nn.Module], what: str, name: str, zuko: float) -> float:
    """The blocks' common value of ``BoundedMaskedAutoregressiveTransform.<name>`` (``zuko``
    for zuko's own transform, which has none).

    Raises:
        ValueError: the blocks differ (the packed form holds one value for all).
    """
    values = {getattr(m, name) if isinstance(m, BoundedMaskedAutoregressiveTransform) else zuko
              for m in made}
    if len(values) != 1:
        raise ValueError(f"the blocks' {what} differ ({sorted(values)}): not fusable")
    return values.pop()


def _stack(tensors: Iterable[Tensor]) -> Tensor:
    return torch.stack(list(tensors))


def _shifts_then_scales(features: int) -> Tensor:
    """Zuko's MADEs output (shift_i, scale_i) interleaved: the order of shifts, then scales."""
    return torch.cat([torch.arange(0, 2 * features, 2), torch.arange(1, 2 * features, 2)])


def _mixes(blocks: list[list[nn.Module]], features: int, like: Tensor, loc: Tensor | None,
           scale: Tensor | None) -> tuple[Tensor, Tensor | None, Tensor]:
    """Each block's permutation and LU map as one ``[D, D]`` matrix (``[K, D, D]``), the
    standardization folded into the first (``mix``, ``entry_bias``), and the
    log-determinant of them all."""
    eye = torch.eye(features, dtype=like.dtype, device=like.device)
    ladj = torch.zeros((), dtype=like.dtype, device=like.device)
    lus = [m for block in blocks for m in block if isinstance(m, LULinear)]
    if lus:
        lu, ladj = _lu_matrices(lus)
    if all(len(block) == 3 and isinstance(block[0], RandomPermutation)
           and isinstance(block[1], LULinear) for block in blocks):
        # the paper's blocks: one batched product for all of them
        mix = lu @ _stack(eye[block[0].order] for block in blocks)
    else:
        lu_of = dict(zip(map(id, lus), lu.unbind(0), strict=True)) if lus else {}
        mixes = []
        for block in blocks:
            mix = eye
            for module in block[:-1]:
                mix = mix[module.order] if isinstance(module, RandomPermutation) \
                    else lu_of[id(module)] @ mix
            mixes.append(mix)
        mix = torch.stack(mixes)
    entry_bias = None
    if loc is not None:
        first = mix[0] / scale
        mix = torch.cat([first[None], mix[1:]])
        entry_bias = -(first @ loc)
        ladj = ladj - scale.log().sum()
    return mix, entry_bias, ladj


def _lu_matrices(lus: list[LULinear]) -> tuple[Tensor, Tensor]:
    """``L U`` of every LU-linear module at once (``[N, D, D]``, ``L`` lower with the
    diagonal), and the sum of their log-determinants."""
    lower = torch.stack([lu.lower for lu in lus])
    upper = torch.stack([lu.upper for lu in lus])
    diag = F.softplus(torch.stack([lu.diag for lu in lus])) \
        + torch.tensor([lu.eps for lu in lus], dtype=lower.dtype, device=lower.device)[:, None]
    eye = torch.eye(lower.shape[-1], dtype=lower.dtype, device=lower.device)
    low = torch.tril(lower, -1) + torch.diag_embed(diag)
    up = torch.triu(upper, 1) + eye
    return low @ up, diag.log().sum()


def _soft_log_scale(raw: Tensor, bound: float) -> Tensor:
    return raw / (1 + raw.abs() / bound)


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
        else:
            self.hc = hc.unflatten(-1, (k, packed.hidden))  # [B, K, H]
        self._first: tuple[list[Tensor], list[Tensor]] | None = None
        self._per_block: tuple[tuple[Tensor, ...], list[tuple[Tensor, ...]]] | None = None

    def _block_contexts(self) -> tuple[tuple[Tensor, ...], list[tuple[Tensor, ...]]]:
        """``hc`` per block and, for residual MADEs, each block's residual context terms
        (views; for the tensor path only, so not made where the kernels run)."""
        if self._per_block is None:
            residual = [block.unbind(-2) for block in self.residual_context.unbind(-3)] \
                if self.packed.residual else []
            self._per_block = (self.hc.unbind(-2), residual)
        return self._per_block

    def _made(self, k: int, x: Tensor, first: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Shift and log-scale ``[..., B, D]`` of block ``k``'s MADE at input ``x`` (``first``:
        its first layer's feature part, if already computed)."""
        if first is None:
            first = F.linear(squash(x, self.packed.input_bound), self.packed.x_weight_blocks[k])
        hc_blocks, residual_blocks = self._block_contexts()
        h = first + hc_blocks[k]
        layers = self.packed.layers[k]
        if self.packed.residual:
            for r, context in enumerate(residual_blocks[k]):
                (inner, _), (outer, bias) = layers[2 * r], layers[2 * r + 1]
                t = torch.relu(F.linear(torch.relu(h), inner) + context)
                h = h + F.linear(t, outer, bias)
            h = F.linear(h, *layers[-1])
        else:
            for weight, bias in layers:
                h = F.linear(torch.relu(h), weight, bias)
        shift, raw = h.chunk(2, dim=-1)
        return shift, _soft_log_scale(raw, self.packed.log_slope)

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``z = f(x)`` and ``log |det df/dx|`` in one pass."""
        packed = self.packed
        x = x.to(packed.ladj.dtype)
        # (torch.compile traces the tensor path: it cannot look into the compiled kernels)
        weights = None if torch.compiler.is_compiling() else packed.kernel_weights
        if weights is not None and x.numel():
            return self._native(x, weights)
        total = None
        d = packed.features
        for k, (weight, bias) in enumerate(packed.entries):
            # one product gives the mixed features and (inputs unbounded) the MADE's first
            # layer on them; with bounded inputs _made applies that layer to the squash
            both = F.linear(x, weight, bias)
            x, first = both[..., :d], (None if packed.input_bound else both[..., d:])
            shift, log_scale = self._made(k, x, first)
            x = torch.addcmul(shift, x, log_scale.exp())
            total = log_scale if total is None else total + log_scale
        return x, total.sum(-1) + packed.ladj

    def _native(self, x: Tensor, weights: tuple[Tensor, ...]) -> tuple[Tensor, Tensor]:
        """``call_and_ladj`` by the compiled kernels: ``x [..., B, D]`` flattened to rows,
        each context's terms given once per context where the rows allow."""
        packed = self.packed
        contexts = self.hc.shape[0]
        r, k, h = packed.residual, len(packed.mix), packed.hidden
        rc = self.residual_context.contiguous() if r else packed.no_residual
        hc = self.hc
        batch = x.shape[:-1]
        if contexts != 1 and batch != (contexts,):
            # several points per context: broadcast the terms to every row
            hc = hc.expand(*batch, k, h).reshape(-1, k, h)
            if r:
                rc = rc.expand(*batch, k, r, h).reshape(-1, k, r, h)
        rows, hc = x.reshape(-1, x.shape[-1]).contiguous(), hc.contiguous()
        kernel = packed.density_kernel
        if kernel is not None and not (torch.is_grad_enabled() and (
                rows.requires_grad or hc.requires_grad or rc.requires_grad)):
            z, ladj = kernel(rows, hc, rc)  # nothing to differentiate: the prepared call
        else:
            z, ladj = native.affine_flow_density(rows, hc, rc, weights, packed.log_slope,
                                                 packed.input_bound)
        return z.view(x.shape), ladj.view(batch) + packed.ladj

    def _call(self, x: Tensor) -> Tensor:
        return self.call_and_ladj(x)[0]

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        """``log |det df/dx|`` at ``x``."""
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
            inverse = torch.exp(-_soft_log_scale(raw, self.packed.log_slope))
            self._first = (-shift * inverse).unbind(-2), inverse.unbind(-2)
        return self._first

    def _inverse(self, z: Tensor) -> Tensor:
        packed = self.packed
        z = z.to(packed.ladj.dtype)
        weights = self._inverse_kernel(z)
        if weights is not None:
            return self._native_inverse(z, weights)
        offsets, inverse_scales = self._first_pass()
        for k in reversed(range(len(packed.mix))):
            x = torch.addcmul(offsets[k], z, inverse_scales[k])
            for _ in range(packed.passes - 1):
                shift, log_scale = self._made(k, x)
                x = (z - shift) / log_scale.exp()
            z = F.linear(x, packed.mix_inverse[k], packed.loc if k == 0 else None)
        return z


    def _inverse_kernel(self, z: Tensor) -> tuple[Tensor, ...] | None:
        """``packed.inverse_weights`` where the compiled inverse applies to ``z [..., B, D]``
        (else None: the tensor path): autograd not recording, not traced by torch.compile,
        and ``z``'s second-last axis the ``B`` contexts (any rows, for one context)."""
        if torch.is_grad_enabled() or torch.compiler.is_compiling() or z.ndim < 2 \
                or not z.numel():
            return None
        contexts = self.hc.shape[0]
        if contexts != 1 and z.shape[-2] != contexts:
            return None
        return self.packed.inverse_weights

    def _native_inverse(self, z: Tensor, weights: tuple[Tensor, ...]) -> Tensor:
        """``_inverse`` by the compiled kernel: ``z [..., B, D]`` flattened to rows, row
        ``b`` for context ``b % B``."""
        packed = self.packed
        r = packed.residual
        rc = self.residual_context.contiguous() if r else packed.no_residual
        x = native.affine_flow_inverse(z.reshape(-1, z.shape[-1]).contiguous(),
                                       self.hc.contiguous(), rc, weights, packed.passes,
                                       packed.log_slope, packed.input_bound)
        return x.view(z.shape)


class CompiledFlow:
    """``torch.compile``'d serving of a packed flow: ``distribution(context)`` gives beliefs
    whose ``log_prob`` and ``sample`` run as compiled programs (the same numbers as
    ``PackedFlow.distribution``, to float rounding). The compiled programs trace the tensor
    path, not ``flowbelief.models.native``'s kernels: since sampling runs on a kernel of its own,
    the plain filter is faster for one belief at a time (an update with a ``log_prob`` and
    100 samples, 0.58-0.62 against 0.98-1.04 ms compiled, one thread, 2026-12-24); this
    serves where the kernels are not built.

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
        """``[..., B]`` log-density of ``value`` by the compiled program (for serving: no
        gradients)."""
        with torch.no_grad():
            return self.programs.log_prob(self.context, value)

    def sample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        """Draws ``[*sample_shape, B, D]`` by the compiled program."""
        shape = self._extended_shape(torch.Size(sample_shape))
        # the draw the eager flow makes (``Normal.rsample``), outside the compiled program
        noise = torch.empty(shape, dtype=self.context.dtype,
                            device=self.context.device).normal_()
        with torch.no_grad():
            return self.programs.from_noise(self.context, noise)
