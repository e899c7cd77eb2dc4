"""Conditioning networks: a padded context sequence to a fixed-size embedding.

One interface for all: ``forward(context [B, T, F], lengths [B]) -> embedding [B, E]``.
Padding (positions ``t >= lengths[b]``) never influences the result. Inputs arrive already
standardized (the model standardizes inside, see ``flowbelief.models.base``).

- ``identity``: the features of the last valid step (``E = F``; the temporal task's ``t``).
- ``mlp``: an MLP over the last ``steps`` valid points (right-aligned, flattened, with a
  validity mask).
- ``rnn``, ``gru``, ``lstm``: a recurrent net over the whole history, fully batched: it runs
  over the padded batch and reads the output at each sequence's own last step, which for a
  causal net equals packing (and is faster on CPU); then a linear layer to ``E``. On the
  CPU, one-layer nets run on ``flowbelief.models.native``'s compiled kernels instead (PyTorch's
  equations and weights; each row only to its own length). Optionally each step's features
  pass through a small network first (``step_encoder``).
- ``transformer``: an encoder over the variable-length history with a key-padding mask and a
  sinusoidal encoding of the observation *times* (or positions), read out by mean pooling
  or the last valid token.
- ``transformer-encdec``: the paper's encoder-decoder Transformer (sinusoidal positional
  encoding, a length-1 zero decoder input, and optionally the published cross-attention mask
  that lets the decoder see only the oldest encoded point).
"""

from __future__ import annotations

__all__ = [
    "CONDITIONERS",
    "CONDITIONER_OPTIONS",
    "Conditioner",
    "ConditionerConfig",
    "EncoderDecoderTransformer",
    "IdentityConditioner",
    "MLPConditioner",
    "RecurrentConditioner",
    "RingEncoder",
    "TransformerConditioner",
    "build_conditioner",
]

import copy
import dataclasses
import math
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from flowbelief.models import native
from flowbelief.models.names import CONDITIONERS
from flowbelief.schema import from_dict

PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}  # a Transformer's autocast dtype
STEP_ENCODERS = ("none", "mlp", "ring")  # what a recurrent net's steps may pass through first

CONDITIONER_OPTIONS = {  # the ConditionerConfig keys each kind reads (config.toml lists these)
    "identity": ("kind",),
    "mlp": ("kind", "embedding", "hidden", "layers", "mlp_steps"),
    "rnn": ("kind", "embedding", "hidden", "layers"),
    "gru": ("kind", "embedding", "hidden", "layers"),
    "lstm": ("kind", "embedding", "hidden", "layers"),
    "transformer": ("kind", "embedding", "d_model", "heads", "encoder_layers", "ff", "dropout",
                    "encoding", "readout", "precision"),
    "transformer-encdec": ("kind", "embedding", "d_model", "heads", "encoder_layers",
                           "decoder_layers", "ff", "dropout", "encoding_dropout",
                           "published_mask", "precision"),
}


@dataclass(frozen=True)
class ConditionerConfig:
    """Architecture of a conditioning network (every size configurable).

    Defaults: a recurrent net of 16 units with a 16-value embedding, which measured 0.18
    nats closer to the particle filter than the published 4 (docs/results.md, "What
    bought what"). Published sizes: recurrent nets ``hidden = 4``, ``layers = 1``,
    ``embedding = 4``; encoder-decoder Transformer ``d_model = 64``, 4 + 4 layers, 8 heads,
    ``ff = 256``, dropout 0.2 (positional-encoding dropout 0.1), ``embedding = 4``.

    ``precision`` (Transformers): ``float32``, or ``bfloat16`` to run the Transformer's
    layers under bfloat16 autocast (its embedding comes out in float32; the flow and its
    density stay float32). A CPU with native bfloat16 (AVX512-BF16, AMX) trains the
    encoder-decoder Transformer about 1.4 times faster so (docs/speed.md); one without is
    slower.

    ``step_encoder`` (recurrent nets): ``none``; ``mlp``, a two-layer network of
    ``step_width`` units that every step's features pass through before the net (wide
    steps, such as a laser scan's ranges); ``ring``, circular convolutions over the step's
    first ``ring_size`` features (a scan's beams, evenly around the robot) beside a linear
    map of the others (``RingEncoder``). docs/localization.md measures them.
    """

    kind: str = "lstm"
    embedding: int = 16
    hidden: int = 16
    layers: int = 1
    mlp_steps: int = 1
    d_model: int = 64
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 4
    ff: int = 256
    dropout: float = 0.2
    encoding_dropout: float = 0.1
    encoding: str = "time"  # transformer: "time" (sinusoid of t) or "position"
    readout: str = "mean"  # transformer: "mean" or "last"
    published_mask: bool = True  # transformer-encdec: the published cross-attention mask
    precision: str = "float32"  # transformers: "float32" or "bfloat16" (autocast)
    step_encoder: str = "none"  # recurrent nets: "none", "mlp" or "ring" (each step's features)
    step_width: int = 32  # the step encoder's width (its output: the net's input per step)
    ring_size: int = 0  # ring: the first ring_size features of a step form a ring (beams)

    def __post_init__(self) -> None:
        if self.kind not in CONDITIONERS:
            raise ValueError(f"unknown conditioner {self.kind!r}; expected one of {CONDITIONERS}")
        for name in ("embedding", "hidden", "layers", "mlp_steps", "d_model", "heads",
                     "encoder_layers", "decoder_layers", "ff", "step_width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"conditioner {name} must be a positive integer, got {value!r}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        for name in ("dropout", "encoding_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {getattr(self, name)}")
        if self.encoding not in ("time", "position"):
            raise ValueError(f"encoding must be 'time' or 'position', got {self.encoding!r}")
        if self.readout not in ("mean", "last"):
            raise ValueError(f"readout must be 'mean' or 'last', got {self.readout!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {tuple(PRECISIONS)}, got "
                             f"{self.precision!r}")
        if self.step_encoder not in STEP_ENCODERS:
            raise ValueError(f"step_encoder must be one of {STEP_ENCODERS}, got "
                             f"{self.step_encoder!r}")
        if self.step_encoder != "none" and self.kind not in ("rnn", "gru", "lstm"):
            raise ValueError(f"step_encoder = {self.step_encoder!r} is for the recurrent "
                             f"conditioners (rnn, gru, lstm), not {self.kind!r}")
        ring = self.ring_size
        if isinstance(ring, bool) or not isinstance(ring, int) or ring < 0:
            raise ValueError(f"ring_size must be a non-negative integer, got {ring!r}")
        if (self.step_encoder == "ring") != (ring > 0):
            raise ValueError("step_encoder = 'ring' needs ring_size > 0 (the number of beams), "
                             "and ring_size is for the ring encoder alone")

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back (the step
        encoder's keys only where there is one, so configurations without it read as
        before)."""
        values = dataclasses.asdict(self)
        if self.step_encoder == "none":
            del values["step_encoder"], values["step_width"]
        if not self.ring_size:
            del values["ring_size"]
        return values

    @classmethod
    def from_dict(cls, values: dict) -> ConditionerConfig:
        """The inverse of ``to_dict`` (checked)."""
        return from_dict(cls, values, "conditioner options")


class Conditioner(nn.Module):
    """Base class: ``forward(context [B, T, F], lengths [B]) -> [B, embedding_dim]``."""

    embedding_dim: int

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:  # pragma: no cover
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        raise NotImplementedError

    def forward_prefixes(self, context: Tensor, lengths: Tensor, sequence: Tensor) -> Tensor:
        """``forward`` for a batch whose rows with equal ``sequence [B]`` ids are prefixes of
        one sequence (see ``tasks.Batch``). The same result; causal nets use it to run once
        per sequence. This default ignores it."""
        return self(context, lengths)


def padding_mask(context: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """Step indices ``[T]`` and the padding mask ``[B, T]`` (True where ``t >= lengths``)."""
    steps = torch.arange(context.shape[1], device=context.device)
    return steps, steps[None] >= lengths[:, None]


def attention_mask(padding: Tensor) -> Tensor | None:
    """``padding`` for attention, or None when nothing is padded: then PyTorch's attention
    takes its dense fast path instead of converting to nested tensors (same result)."""
    if torch.compiler.is_compiling() or padding.any():  # exporting: keep the graph static
        return padding
    return None


def autocast(precision: str, device: torch.device) -> AbstractContextManager:
    """The autocast of a Transformer's ``precision`` on ``device`` (none for float32)."""
    dtype = PRECISIONS[precision]
    if dtype is None:
        return nullcontext()
    return torch.autocast(device.type, dtype=dtype)


@contextmanager
def one_arithmetic() -> Iterator[None]:
    """PyTorch's attention fast path off within the block: it runs only where no gradient
    is recorded, and rounds otherwise than the path that records them, so without this an
    embedding would differ with the grad mode (a streaming filter, which records none,
    would disagree with a batch belief, which does, by 1e-5 nats and more)."""
    if torch.compiler.is_compiling():  # exporting: no fast path is traced anyway
        yield
        return
    enabled = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(enabled)


def last_step(context: Tensor, lengths: Tensor) -> Tensor:
    """``[B, F]``: each sequence's last valid step."""
    return context[torch.arange(context.shape[0], device=context.device), lengths - 1]


class IdentityConditioner(Conditioner):
    """The last valid step's features, unchanged (``E = F``)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.embedding_dim = features

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        return last_step(context, lengths)


class MLPConditioner(Conditioner):
    """An MLP over the last ``steps`` valid points, right-aligned, with a validity mask."""

    def __init__(self, features: int, config: ConditionerConfig) -> None:
        super().__init__()
        self.steps = config.mlp_steps
        self.embedding_dim = config.embedding
        inputs = self.steps * (features + 1)
        self.net = nn.Sequential(
            nn.Linear(inputs, config.hidden), nn.ReLU(),
            *[m for _ in range(config.layers - 1)
              for m in (nn.Linear(config.hidden, config.hidden), nn.ReLU())],
            nn.Linear(config.hidden, config.embedding),
        )

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        b = context.shape[0]
        back = torch.arange(self.steps, device=context.device)  # 0 = last point
        rows = lengths[:, None] - 1 - back
        valid = rows >= 0
        picked = context[torch.arange(b, device=context.device)[:, None], rows.clamp(min=0)]
        picked = picked * valid[..., None]
        flat = torch.cat([picked, valid[..., None].to(picked.dtype)], dim=-1).reshape(b, -1)
        return self.net(flat)


class RingEncoder(nn.Module):
    """A step's first ``ring`` features as a ring (beams evenly around the robot, in
    order): two circular 1-D convolutions (kernel 5, 8 channels, the second with stride 2),
    flattened to ``width // 2`` units, beside a linear map of the other features to the
    rest; ELU after each. ``[..., F] -> [..., width]``.

    A convolution shares its weights around the ring, so a scan's shape is read the same
    whichever beam it falls on; flattening (not pooling) keeps where it falls, which is
    the heading.
    """

    CHANNELS = 8

    def __init__(self, features: int, ring: int, width: int) -> None:
        super().__init__()
        if ring > features:
            raise ValueError(f"ring_size {ring} exceeds the {features} features of a step")
        self.ring = ring
        c = self.CHANNELS
        self.convolutions = nn.Sequential(
            nn.Conv1d(1, c, 5, padding=2, padding_mode="circular"), nn.ELU(),
            nn.Conv1d(c, c, 5, stride=2, padding=2, padding_mode="circular"), nn.ELU())
        reduced = c * ((ring + 1) // 2)
        self.ring_out = nn.Linear(reduced, width // 2)
        self.rest_out = nn.Linear(features - ring, width - width // 2) \
            if features > ring else None
        self.width = width

    def forward(self, features: Tensor) -> Tensor:
        """``[..., width]`` the encoding of ``features`` ``[..., F]``."""
        shape = features.shape[:-1]
        ring = features[..., :self.ring].reshape(-1, 1, self.ring)
        encoded = self.convolutions(ring).reshape(*shape, -1)
        parts = [self.ring_out(encoded)]
        if self.rest_out is not None:
            parts.append(self.rest_out(features[..., self.ring:]))
        else:
            parts.append(features.new_zeros(*shape, self.width - self.width // 2))
        return nn.functional.elu(torch.cat(parts, dim=-1))


def step_encoder(config: ConditionerConfig, features: int) -> nn.Module | None:
    """The network each step's features go through before the recurrent net (None: none):
    ``mlp``, two layers of ``step_width`` units with ELU, for wide steps (a laser scan's
    ranges, say) that the net's input layer alone would read linearly; ``ring``, the
    ``RingEncoder``."""
    if config.step_encoder == "none":
        return None
    width = config.step_width
    if config.step_encoder == "ring":
        return RingEncoder(features, config.ring_size, width)
    return nn.Sequential(nn.Linear(features, width), nn.ELU(), nn.Linear(width, width),
                         nn.ELU())


class RecurrentConditioner(Conditioner):
    """RNN (tanh), GRU or LSTM over the history, batch first; linear read-out to ``E``.
    With a ``step_encoder`` every step's features pass through it first (the same
    network at every step, so streaming stays one step per update)."""

    def __init__(self, features: int, config: ConditionerConfig) -> None:
        super().__init__()
        cell = {"rnn": nn.RNN, "gru": nn.GRU, "lstm": nn.LSTM}[config.kind]
        self.kind = config.kind
        self.encoder = step_encoder(config, features)
        width = features if self.encoder is None else config.step_width
        self.net = cell(width, config.hidden, num_layers=config.layers, batch_first=True)
        self.out = nn.Linear(config.hidden, config.embedding)
        self.embedding_dim = config.embedding

    def encoded(self, features: Tensor) -> Tensor:
        """``[..., W]`` the step encoder's output for ``features`` ``[..., F]`` (themselves
        without an encoder)."""
        return features if self.encoder is None else self.encoder(features)

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        context = self.encoded(context)
        if self.uses_kernels(context, lengths):
            # the compiled kernels: each row only to its own length (flowbelief.models.native)
            weights = tuple(w.contiguous() for w in self.cell_weights())
            return self.out(native.recurrent_last(self.kind, context.contiguous(), lengths,
                                                  weights))
        outputs, _ = self.net(context)  # causal: step L-1 never sees steps >= L
        return self.out(last_step(outputs, lengths))

    def cell_weights(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A one-layer net's ``(w_ih, w_hh, b_ih, b_hh)``, as its cell functions take them."""
        net = self.net
        return net.weight_ih_l0, net.weight_hh_l0, net.bias_ih_l0, net.bias_hh_l0

    def uses_kernels(self, context: Tensor, lengths: Tensor) -> bool:
        """Whether ``forward`` can run on the compiled kernels (one layer, with biases, on
        the CPU, no gradient wanted in the inputs, not being compiled or exported)."""
        net = self.net
        return (net.num_layers == 1 and net.bias and not net.bidirectional
                and not context.requires_grad and not torch.compiler.is_compiling()
                and len(lengths) > 0
                and native.supports_recurrent(context.shape[-1], net.hidden_size,
                                              context.dtype, context.device)
                and int(lengths.min()) >= 1 and int(lengths.max()) <= context.shape[1])

    def steps_on_kernels(self, features: Tensor) -> bool:
        """Whether ``step`` runs on the compiled kernels, as ``forward`` does for a history
        of these features ``[K, F]``: the conditions of ``uses_kernels``, and no gradient
        wanted (the step kernel has no backward pass)."""
        net = self.net
        wants_grad = torch.is_grad_enabled() and (features.requires_grad
                                                  or net.weight_hh_l0.requires_grad)
        return (net.num_layers == 1 and net.bias and not net.bidirectional and not wants_grad
                and not torch.compiler.is_compiling() and features.shape[0] > 0
                and native.supports_recurrent(features.shape[-1], net.hidden_size,
                                              features.dtype, features.device))

    def frozen_step(self, like: Tensor) -> Callable[[Tensor, object], tuple[Tensor, object]]:
        """``step`` (for one-layer nets on the compiled kernels; else ``step`` itself) with
        the weights as they are now, prepared once: for a streaming filter, stepping
        features like ``like [K, F]`` without gradients. The same arithmetic as ``step``.
        """
        encoder = None if self.encoder is None else \
            copy.deepcopy(self.encoder).requires_grad_(False)
        like = like.detach() if encoder is None else encoder(like.detach())
        if not self.steps_on_kernels(like):
            return self.step
        weights = tuple(w.detach().clone() for w in self.cell_weights())
        kernel = native.RecurrentStepKernel(self.kind, weights)
        out_weight, out_bias = self.out.weight.detach().clone(), self.out.bias.detach().clone()

        def step(features: Tensor, state: object) -> tuple[Tensor, object]:
            features = features if encoder is None else encoder(features)
            state = kernel(features, self.zero_state(len(features), features)
                           if state is None else state)
            hidden = state[0] if isinstance(state, tuple) else state
            return nn.functional.linear(hidden, out_weight, out_bias), state

        return step

    def forward_prefixes(self, context: Tensor, lengths: Tensor, sequence: Tensor) -> Tensor:
        """Run the net once per sequence, over its longest row, and read every row's output
        at its own last step: by causality the same as ``forward``, with far fewer steps
        when many rows share a sequence (e.g. every prefix of held-out trajectories)."""
        if torch.compiler.is_compiling():  # exporting: keep the graph static
            return self(context, lengths)
        ids, inverse = torch.unique(sequence, return_inverse=True)
        if not len(ids) or 2 * len(ids) > len(sequence):
            return self(context, lengths)  # little sharing (random training batches)
        longest = torch.zeros(len(ids), dtype=lengths.dtype, device=lengths.device)
        longest = longest.scatter_reduce(0, inverse, lengths, "amax")
        rows = torch.arange(len(sequence), device=context.device)
        # each sequence's representative: one of its longest rows (any one will do)
        picked = lengths == longest[inverse]
        representative = torch.empty(len(ids), dtype=torch.long, device=context.device)
        representative[inverse[picked]] = rows[picked]
        outputs, _ = self.net(self.encoded(context[representative, : int(longest.max())]))
        return self.out(outputs[inverse, lengths - 1])

    def zero_state(self, batch: int, like: Tensor) -> Tensor | tuple[Tensor, Tensor]:
        """The state at the start of ``batch`` histories (zeros, as ``step`` makes from None),
        with ``like``'s dtype and device; every tensor's batch axis is its second-to-last."""
        net = self.net
        shape = (batch, net.hidden_size) if net.num_layers == 1 else \
            (net.num_layers, batch, net.hidden_size)
        zeros = like.new_zeros(shape)
        return (zeros, zeros.clone()) if isinstance(net, nn.LSTM) else zeros

    def step(
        self, features: Tensor, state: Tensor | tuple[Tensor, Tensor] | None
    ) -> tuple[Tensor, Tensor | tuple[Tensor, Tensor]]:
        """One streaming update: features ``[B, F]`` and the carried state -> (embedding, state).

        The state is opaque (``None`` to start); a one-layer net takes the fused cell
        function directly, which is several times cheaper than a length-1 sequence.
        """
        net = self.net
        features = self.encoded(features)
        if net.num_layers > 1:
            output, state = net(features[:, None], state)
            return self.out(output[:, 0]), state
        weights = self.cell_weights()
        if state is None:
            zeros = features.new_zeros(features.shape[0], net.hidden_size)
            state = (zeros, zeros) if isinstance(net, nn.LSTM) else zeros
        if self.steps_on_kernels(features):
            # the batch path's own arithmetic (forward runs the same kernels over a whole
            # history): a streamed state equals the batch's, however long the history
            state = native.recurrent_step(self.kind, features, state, weights)
            return self.out(state[0] if isinstance(state, tuple) else state), state
        if isinstance(net, nn.LSTM):
            state = torch.lstm_cell(features, state, *weights)
            hidden = state[0]
        else:
            cell = torch.gru_cell if isinstance(net, nn.GRU) else torch.rnn_tanh_cell
            state = hidden = cell(features, state, *weights)
        return self.out(hidden), state


def sinusoid(values: Tensor, dim: int, scale: float = 10_000.0) -> Tensor:
    """``[..., dim]`` sinusoidal encoding of ``values [...]`` (Vaswani et al., 2017)."""
    half = dim // 2
    freq = torch.exp(-math.log(scale) * torch.arange(half, device=values.device) / half)
    angles = values[..., None] * freq
    enc = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
    if dim % 2:
        enc = torch.cat([enc, torch.zeros_like(enc[..., :1])], dim=-1)
    return enc


class TransformerConditioner(Conditioner):
    """A Transformer encoder over the variable-length history (key-padding mask).

    Each point is embedded linearly plus a sinusoidal encoding of its time (``encoding =
    "time"``, the last feature, times 10 so that 0.1 s steps are resolved) or of its index.
    """

    def __init__(self, features: int, config: ConditionerConfig) -> None:
        super().__init__()
        self.config = config
        self.embed = nn.Linear(features, config.d_model)
        layer = nn.TransformerEncoderLayer(
            config.d_model, config.heads, config.ff, config.dropout, batch_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, config.encoder_layers,
                                             enable_nested_tensor=False)
        self.out = nn.Linear(config.d_model, config.embedding)
        self.embedding_dim = config.embedding

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        b, t, _ = context.shape
        steps, padding = padding_mask(context, lengths)
        where = context[..., -1] * 10.0 if self.config.encoding == "time" else steps[None].float()
        x = self.embed(context) + sinusoid(where.expand(b, t), self.config.d_model)
        with one_arithmetic(), autocast(self.config.precision, context.device):
            x = self.encoder(x, src_key_padding_mask=attention_mask(padding))
        x = x.to(context.dtype)
        if self.config.readout == "last":
            pooled = last_step(x, lengths)
        else:
            keep = (~padding)[..., None].to(x.dtype)
            pooled = (x * keep).sum(1) / keep.sum(1)
        return self.out(pooled)


class EncoderDecoderTransformer(Conditioner):
    """The paper's encoder-decoder Transformer conditioner.

    Inputs are embedded linearly plus a sinusoidal positional encoding (dropout 0.1); the
    decoder gets one zero query. With ``published_mask`` the cross-attention mask is the
    published upper-triangular ``-inf`` mask of shape ``1 x T``, so the query attends only
    to the first (oldest) encoded point.
    """

    def __init__(self, features: int, config: ConditionerConfig) -> None:
        super().__init__()
        self.config = config
        self.embed = nn.Linear(features, config.d_model)
        self.encoding_dropout = nn.Dropout(config.encoding_dropout)
        # nn.Transformer's own encoder, built the same way (so the same seed gives the same
        # weights), but without the prototype nested-tensor path that it takes (and warns
        # about) on padded batches at inference; the results are the same
        layer = nn.TransformerEncoderLayer(config.d_model, config.heads, config.ff,
                                           config.dropout, batch_first=True)
        encoder = nn.TransformerEncoder(layer, config.encoder_layers,
                                        nn.LayerNorm(config.d_model),
                                        enable_nested_tensor=False)
        self.transformer = nn.Transformer(
            d_model=config.d_model, nhead=config.heads, custom_encoder=encoder,
            num_decoder_layers=config.decoder_layers,
            dim_feedforward=config.ff, dropout=config.dropout, batch_first=True,
        )
        self.out = nn.Linear(config.d_model, config.embedding)
        self.embedding_dim = config.embedding

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        """``[B, E]`` embeddings of standardized contexts ``[B, T, F]`` (``lengths [B]``)."""
        b, t, _ = context.shape
        steps, padding = padding_mask(context, lengths)
        x = self.embed(context) + sinusoid(steps.float(), self.config.d_model)
        x = self.encoding_dropout(x)
        query = torch.zeros(b, 1, self.config.d_model, device=context.device,
                            dtype=context.dtype)
        memory_mask = None
        if self.config.published_mask:
            memory_mask = steps[None] > 0  # True = masked: only the oldest point is seen
        padding = attention_mask(padding)
        with one_arithmetic(), autocast(self.config.precision, context.device):
            y = self.transformer(x, query, memory_mask=memory_mask,
                                 src_key_padding_mask=padding,
                                 memory_key_padding_mask=padding)
        return self.out(y[:, 0].to(context.dtype))


def build_conditioner(config: ConditionerConfig, features: int) -> Conditioner:
    """The conditioning network of ``config`` for ``features`` input features per step."""
    if config.kind == "identity":
        return IdentityConditioner(features)
    if config.kind == "mlp":
        return MLPConditioner(features, config)
    if config.kind in ("rnn", "gru", "lstm"):
        return RecurrentConditioner(features, config)
    if config.kind == "transformer":
        return TransformerConditioner(features, config)
    return EncoderDecoderTransformer(features, config)
