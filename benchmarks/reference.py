"""The published architecture rebuilt with nflows 0.14: the reference of the benchmarks.

As REFERENCE.md describes it: 10 blocks of [random permutation, LU linear (identity
init), masked affine autoregressive transform (MADE, 4 hidden)], over a conditional
diagonal normal whose mean and log-std come from ``Linear(E, 32) - ReLU - Linear(32, 4)``;
the conditioning network maps the context to an embedding of 4 features. The recurrent
conditioners run over packed histories (``pack_padded_sequence``: the published per-sample
loop, vectorized, identical outputs); the Transformer is the published encoder-decoder with
its cross-attention mask. flowbelief's encoder Transformer (``transformer``) was not
published: its reference is the same encoder module over the nflows flow. Batches are drawn
the published way: a random permutation of all windows, then a gather from the padded
windows.

Needs ``pip install -e .[bench]`` (nflows).
"""

from __future__ import annotations

import math

import torch
from nflows.distributions.normal import ConditionalDiagonalNormal
from nflows.flows.base import Flow
from nflows.transforms.autoregressive import MaskedAffineAutoregressiveTransform
from nflows.transforms.base import CompositeTransform
from nflows.transforms.lu import LULinear
from nflows.transforms.permutations import RandomPermutation
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from flowbelief.models.conditioners import ConditionerConfig, TransformerConditioner

__all__ = ["ReferenceModel", "ReferenceWindows"]


def reference_flow(features: int = 2, context: int = 4, blocks: int = 10, hidden: int = 4,
                   residual_blocks: int = 2) -> Flow:
    """The paper's flow, with nflows.

    ``residual_blocks = 2`` is nflows' default MADE (an input layer, two residual blocks that
    each take the context, an output layer): the published models' ~2,200 parameters,
    the same as flowbelief's ``flow.residual_blocks = 2``.
    """
    transforms = []
    for _ in range(blocks):
        transforms += [RandomPermutation(features=features),
                       LULinear(features, identity_init=True),
                       MaskedAffineAutoregressiveTransform(
                           features=features, hidden_features=hidden,
                           context_features=context, num_blocks=residual_blocks)]
    encoder = nn.Sequential(nn.Linear(context, 32), nn.ReLU(), nn.Linear(32, 2 * features))
    base = ConditionalDiagonalNormal(shape=[features], context_encoder=encoder)
    return Flow(CompositeTransform(transforms), base)


class PackedRecurrent(nn.Module):
    """RNN/GRU/LSTM (hidden 4) over packed histories, then ``Linear(4, 4)``."""

    def __init__(self, kind: str, features: int = 3, hidden: int = 4, embedding: int = 4):
        super().__init__()
        self.net = {"rnn": nn.RNN, "gru": nn.GRU, "lstm": nn.LSTM}[kind](
            features, hidden, batch_first=True)
        self.out = nn.Linear(hidden, embedding)

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        packed = pack_padded_sequence(context, lengths, batch_first=True, enforce_sorted=False)
        _, state = self.net(packed)
        hidden = state[0] if isinstance(state, tuple) else state
        return self.out(hidden[-1])


class PositionalEncoding(nn.Module):
    """The published sinusoidal positional encoding with dropout 0.1."""

    def __init__(self, d_model: int = 64, dropout: float = 0.1, max_len: int = 5000):
        super().__init__()
        self.dropout = nn.Dropout(dropout)
        position = torch.arange(max_len)[:, None]
        div = torch.exp(torch.arange(0, d_model, 2) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_len, d_model)
        pe[:, 0::2] = torch.sin(position * div)
        pe[:, 1::2] = torch.cos(position * div)
        self.register_buffer("pe", pe)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(x + self.pe[: x.shape[1]])


class PublishedTransformer(nn.Module):
    """The encoder-decoder Transformer (d_model 64, 4 + 4 layers, 8 heads, ff 256, dropout
    0.2), a zero decoder input of length 1, the published ``1 x T`` upper-triangular
    cross-attention mask, and ``Linear(64, 4)``."""

    def __init__(self, features: int = 3, d_model: int = 64, embedding: int = 4):
        super().__init__()
        self.embed = nn.Linear(features, d_model)
        self.encoding = PositionalEncoding(d_model)
        self.transformer = nn.Transformer(d_model, 8, 4, 4, 256, 0.2, batch_first=True)
        self.out = nn.Linear(d_model, embedding)

    def forward(self, context: Tensor, lengths: Tensor) -> Tensor:
        x = self.encoding(self.embed(context))
        t = x.shape[1]
        memory_mask = torch.triu(torch.full((1, t), float("-inf")), diagonal=1)
        query = torch.zeros(x.shape[0], 1, x.shape[2])
        return self.out(self.transformer(x, query, memory_mask=memory_mask)[:, 0])


class ReferenceModel(nn.Module):
    """Conditioner + nflows flow; inputs are already standardized."""

    def __init__(self, kind: str, seed: int = 0, residual_blocks: int = 2) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.kind = kind
        if kind == "identity":
            self.conditioner, context = None, 1
        elif kind in ("rnn", "gru", "lstm"):
            self.conditioner, context = PackedRecurrent(kind), 4
        elif kind == "transformer-encdec":
            self.conditioner, context = PublishedTransformer(), 4
        elif kind == "transformer":
            # not a published model: flowbelief's own encoder (the same module, published
            # sizes) over the nflows flow, so that the flows and pipelines are compared
            self.conditioner, context = TransformerConditioner(
                3, ConditionerConfig(kind="transformer", embedding=4)), 4
        else:
            raise ValueError(f"no reference for conditioner {kind!r}")
        self.flow = reference_flow(context=context, residual_blocks=residual_blocks)

    def embed(self, context: Tensor, lengths: Tensor) -> Tensor:
        if self.conditioner is None:
            return context[:, 0]
        return self.conditioner(context, lengths)

    def log_prob(self, target: Tensor, embedding: Tensor) -> Tensor:
        return self.flow.log_prob(target, context=embedding)

    def sample(self, n: int, embedding: Tensor) -> Tensor:
        return self.flow.sample(n, context=embedding)


class ReferenceWindows:
    """All windows padded once (``[N, T, F]``), batches drawn by ``randperm`` + gather."""

    def __init__(self, context: Tensor, lengths: Tensor, targets: Tensor) -> None:
        self.context, self.lengths, self.targets = context, lengths, targets

    def __len__(self) -> int:
        return len(self.lengths)

    def batch(self, size: int) -> tuple[Tensor, Tensor, Tensor]:
        index = torch.randperm(len(self))[:size]
        lengths = self.lengths[index]
        width = int(lengths.max())
        return self.context[index, :width], lengths, self.targets[index]
