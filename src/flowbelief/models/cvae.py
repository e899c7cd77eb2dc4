"""Conditional variational autoencoder (Sohn et al., 2015) as a belief estimator.

``p(x | c) = int p(x | z, c) N(z; 0, I) dz`` with a Gaussian decoder, trained by the ELBO
with an encoder ``q(z | x, c)``. Published: encoder and decoder of 8 hidden layers of 64
tanh units each (the published "VAE" was unconditional and reused its encoder's layers in
the decoder; this one is conditional, with separate networks).

Its exact log-likelihood is intractable: ``log_prob`` returns the importance-weighted
bound (Burda et al., 2016) with ``importance`` samples, a lower bound that tightens as they
grow, and the estimator says so (``exact_log_prob = False``). Samples are exact draws from
the model and serve the KL metric.

Options (``model.options``): ``latent`` (2), ``hidden`` (64), ``layers`` (8),
``importance`` (64).
"""

from __future__ import annotations

__all__ = ["ConditionalVAE", "CVAEBelief"]

import math

import torch
from torch import Tensor, nn
from torch.distributions import Distribution, Normal, constraints

from flowbelief.data.tasks import Batch, Standardizer
from flowbelief.models.base import ConditionalEstimator, ModelConfig

CVAE_OPTIONS = {"latent": 2, "hidden": 64, "layers": 8, "importance": 64}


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

    def sample(self, sample_shape: tuple[int, ...] = ()) -> Tensor:
        """Draws ``[*sample_shape, B, D]``: a latent from the prior, then the decoder."""
        shape = torch.Size(sample_shape) + self.batch_shape
        z = torch.randn(*shape, self.model.latent, dtype=self.embedding.dtype,
                        device=self.embedding.device)
        loc, scale = self.model.decode(z, self.embedding.expand(*shape, -1))
        return loc + scale * torch.randn_like(loc)

    def log_prob(self, value: Tensor) -> Tensor:
        """The importance-weighted bound on ``log p(value)``, ``[..., B]`` (nats)."""
        return self.model.iwae_bound(value, self.embedding, self.model.importance)


class ConditionalVAE(ConditionalEstimator):
    """Conditional VAE over the standardized target; beliefs in physical units."""

    kind = "cvae"
    exact_log_prob = False

    def __init__(self, config: ModelConfig, standardizer: Standardizer | None = None) -> None:
        super().__init__(config, standardizer)
        options = self.options(CVAE_OPTIONS)
        for key, value in options.items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"CVAE option {key} must be a positive integer, got {value!r}")
        self.latent, self.importance = options["latent"], options["importance"]
        d = config.target_dim
        self.encoder = _mlp(d + self.head_dim, options["hidden"], options["layers"],
                            2 * self.latent)
        self.decoder = _mlp(self.latent + self.head_dim, options["hidden"],
                            options["layers"], 2 * d)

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

    def _log_weights(self, x: Tensor, embedding: Tensor, samples: int) -> Tensor:
        """``[S, ..., B]`` log p(x, z) - log q(z | x) for ``S`` encoder samples."""
        embedding = embedding.expand(*x.shape[:-1], -1)
        q_loc, q_scale = self.encode(self._standard(x), embedding)
        z = q_loc + q_scale * torch.randn(samples, *q_loc.shape, dtype=x.dtype,
                                          device=x.device)
        loc, scale = self.decode(z, embedding.expand(samples, *embedding.shape))
        log_px = Normal(loc, scale).log_prob(x).sum(-1)
        log_pz = Normal(0.0, 1.0).log_prob(z).sum(-1)
        log_qz = Normal(q_loc, q_scale).log_prob(z).sum(-1)
        return log_px + log_pz - log_qz

    def iwae_bound(self, x: Tensor, embedding: Tensor, samples: int) -> Tensor:
        """The importance-weighted lower bound on ``log p(x | c)`` (physical units)."""
        weights = self._log_weights(x, embedding, samples)
        return torch.logsumexp(weights, 0) - math.log(samples)

    def training_loss(self, batch: Batch) -> Tensor:
        """The negative ELBO (one encoder sample), averaged over the batch."""
        embedding, reference = self.split(self.embed(batch.context, batch.lengths,
                                                     batch.query, batch.sequence))
        target = batch.target if reference is None else batch.target - reference
        return -self._log_weights(target, embedding, 1).mean()
