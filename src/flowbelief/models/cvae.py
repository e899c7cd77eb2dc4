"""Conditional variational autoencoder (Sohn et al., 2015) as a belief estimator.

``p(x | c) = int p(x | z, c) N(z; 0, I) dz`` with a Gaussian decoder, trained by the ELBO
with an encoder ``q(z | x, c)``. Published: encoder and decoder of 8 hidden layers of 64
tanh units each (the published "VAE" was unconditional and reused its encoder's layers in
the decoder; this one is conditional, with separate networks).

Its exact log-likelihood is intractable: ``log_prob`` returns the importance-weighted
bound (Burda et al., 2016) with ``importance`` samples, a lower bound that tightens as they
grow, and the estimator says so (``exact_log_prob = False``). Samples are exact draws from
the model and serve the KL metric.

Options (``[model.options]``, ``CVAEOptions``): ``latent`` (2), ``hidden`` (64), ``layers``
(8), ``importance`` (64).
"""

from __future__ import annotations

__all__ = ["CVAEBelief", "CVAEOptions", "ConditionalVAE", "build_cvae", "load_cvae"]

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn
from torch.distributions import Distribution, Normal, constraints

from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.evaluation.blocks import align_down, block_rows
from flowbelief.models.base import LearnedEstimator, ModelConfig, ModelSpec
from flowbelief.schema import check_ranges, from_dict

ROW_ALIGN = 64  # values per block: a multiple (a reduction over the importance samples
# vectorizes over 32 or more values; a block of another width sums in another order, so
# blocks of whole 64s meet the same vectorized code, the same last bits, as one pass)


@dataclass(frozen=True)
class CVAEOptions:
    """The CVAE's ``[model.options]``, each a positive integer.

    Args:
        latent: the latent's dimension.
        hidden: the width of the encoder's and the decoder's tanh layers.
        layers: the number of those layers (each network).
        importance: importance samples of ``log_prob``'s bound.
    """

    latent: int = 2
    hidden: int = 64
    layers: int = 8
    importance: int = 64
    RANGES: ClassVar[dict] = {"latent": (1, None), "hidden": (1, None), "layers": (1, None),
                              "importance": (1, None)}

    def __post_init__(self) -> None:
        check_ranges(self, "model.options", self.RANGES)


def _mlp(inputs: int, hidden: int, layers: int, outputs: int) -> nn.Sequential:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.Tanh()]
        width = hidden
    modules.append(nn.Linear(width, outputs))
    return nn.Sequential(*modules)


class CVAEBelief(Distribution):
    """The CVAE's belief: exact samples, ``log_prob`` = importance-weighted lower bound."""

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False

    def __init__(self, model: ConditionalVAE, embedding: Tensor) -> None:
        self.model = model
        self.embedding = embedding
        super().__init__(embedding.shape[:1], torch.Size([model.config.target_dim]),
                         validate_args=False)

    bounded_log_prob = True  # log_prob draws noise: called once, it works in blocks itself

    @property
    def row_bytes(self) -> int:
        """Working bytes per value of ``log_prob`` (see ``ConditionalVAE.row_bytes``)."""
        return self.model.row_bytes(self.model.importance, self.embedding.element_size())

    def sample(self, sample_shape: tuple[int, ...] = ()) -> Tensor:
        """Draws ``[*sample_shape, B, D]``: a latent from the prior, then the decoder (over
        blocks of draws; the random draws as in one pass)."""
        shape = torch.Size(sample_shape) + self.batch_shape
        z = torch.randn(*shape, self.model.latent, dtype=self.embedding.dtype,
                        device=self.embedding.device)
        embedding = self.embedding.expand(*shape, -1).reshape(-1, self.embedding.shape[-1])
        rows = z.reshape(-1, self.model.latent)
        per = align_down(block_rows(self.model.row_bytes(1, self.embedding.element_size())),
                         ROW_ALIGN)
        parts = [self.model.decode(zz, ee) for zz, ee in zip(rows.split(per),
                                                              embedding.split(per),
                                                              strict=True)]
        loc = torch.cat([p[0] for p in parts]).reshape(*shape, -1)
        scale = torch.cat([p[1] for p in parts]).reshape(*shape, -1)
        return loc + scale * torch.randn_like(loc)

    def log_prob(self, value: Tensor) -> Tensor:
        """The importance-weighted bound on ``log p(value)``, ``[..., B]`` (nats)."""
        return self.model.iwae_bound(value, self.embedding, self.model.importance)


class ConditionalVAE(LearnedEstimator):
    """Conditional VAE over the standardized target; beliefs in physical units."""

    kind = "cvae"
    exact_log_prob = False

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__(config, standardizer)
        options = from_dict(CVAEOptions, config.options, "model.options")
        self.latent, self.importance = options.latent, options.importance
        self.hidden = options.hidden
        d = config.target_dim
        self.encoder = _mlp(d + self.head_dim, options.hidden, options.layers,
                            2 * self.latent)
        self.decoder = _mlp(self.latent + self.head_dim, options.hidden, options.layers,
                            2 * d)

    def _standard(self, x: Tensor) -> Tensor:
        return (x - self.head_loc) / self.head_scale

    def encode(self, u: Tensor, embedding: Tensor) -> tuple[Tensor, Tensor]:
        """The encoder's Gaussian ``(loc, scale)`` over the latent, ``[B, latent]`` each."""
        loc, log_scale = self.encoder(torch.cat([u, embedding], -1)).chunk(2, -1)
        return loc, log_scale.clamp(-10, 5).exp()

    def decode(self, z: Tensor, embedding: Tensor) -> tuple[Tensor, Tensor]:
        """Decoder mean and std in physical units."""
        loc, log_scale = self.decoder(torch.cat([z, embedding], -1)).chunk(2, -1)
        scale = log_scale.clamp(-10, 5).exp()
        return self.head_loc + self.head_scale * loc, self.head_scale * scale

    def head_distribution(self, embedding: Tensor) -> CVAEBelief:
        """The belief over ``target - reference`` for the head part of a context vector."""
        return CVAEBelief(self, embedding)

    def row_bytes(self, samples: int, itemsize: int = 4) -> int:
        """Working bytes per value of ``iwae_bound`` with ``samples`` importance samples
        (the widest layer's input and output, the decoder's input, the Gaussians')."""
        widest = max(self.hidden, self.latent + self.head_dim)
        return samples * itemsize * (3 * widest + 3 * self.latent + 6 * self.config.target_dim)

    def _log_weights(self, x: Tensor, embedding: Tensor, samples: int) -> Tensor:
        """``[S, ..., B]`` log p(x, z) - log q(z | x) for ``S`` encoder samples."""
        embedding = embedding.expand(*x.shape[:-1], -1)
        noise = torch.randn(samples, *x.shape[:-1], self.latent, dtype=x.dtype,
                            device=x.device)
        return self._weights(x, embedding, noise)

    def _weights(self, x: Tensor, embedding: Tensor, noise: Tensor) -> Tensor:
        """``[S, ...]`` log weights of ``x [..., D]`` with its embedding ``[..., E]``, from
        the encoder's standard-normal noise ``[S, ..., latent]``."""
        q_loc, q_scale = self.encode(self._standard(x), embedding)
        z = q_loc + q_scale * noise
        loc, scale = self.decode(z, embedding.expand(noise.shape[0], *embedding.shape))
        log_px = Normal(loc, scale).log_prob(x).sum(-1)
        log_pz = Normal(0.0, 1.0).log_prob(z).sum(-1)
        log_qz = Normal(q_loc, q_scale).log_prob(z).sum(-1)
        return log_px + log_pz - log_qz

    def iwae_bound(self, x: Tensor, embedding: Tensor, samples: int) -> Tensor:
        """``[..., B]`` the importance-weighted lower bound on ``log p(x | c)`` of
        ``x [..., B, D]`` (physical units).

        The noise ``[S, ..., B, latent]`` is drawn at once (the random stream of one pass);
        the networks then work through blocks of values whose working set stays within
        ``evaluation.blocks.block_budget``.
        """
        shape = x.shape[:-1]
        noise = torch.randn(samples, *shape, self.latent, dtype=x.dtype, device=x.device)
        values = x.reshape(-1, x.shape[-1])
        embedding = embedding.expand(*shape, -1).reshape(values.shape[0], -1)
        noise = noise.reshape(samples, values.shape[0], self.latent)
        per = align_down(block_rows(self.row_bytes(samples, x.element_size())), ROW_ALIGN)
        out = [torch.logsumexp(self._weights(v, e, noise[:, start:start + len(v)]), 0)
               for start, v, e in zip(range(0, len(values), per), values.split(per),
                                      embedding.split(per), strict=True)]
        return (torch.cat(out) - math.log(samples)).reshape(shape)

    def training_loss(self, batch: Batch) -> Tensor:
        """The negative ELBO (one encoder sample), averaged over the batch."""
        embedding, reference = self.split(self.embed(batch.context, batch.lengths,
                                                     batch.query, batch.sequence))
        target = batch.target if reference is None else batch.target - reference
        return -self._log_weights(target, embedding, 1).mean()


def build_cvae(spec: ModelSpec, data: TaskData, standardizer: Standardizer,
               vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
               ) -> ConditionalVAE:
    """A fresh CVAE of ``spec`` sized for the task ``data`` (the registry's builder)."""
    return ConditionalVAE(ModelConfig.sized(spec, data), standardizer)


def load_cvae(checkpoint: dict, standardizer: Standardizer | None = None) -> ConditionalVAE:
    """The CVAE saved as ``checkpoint`` (the registry's loader)."""
    return ConditionalVAE.from_checkpoint(checkpoint)
