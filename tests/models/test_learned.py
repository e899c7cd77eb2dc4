"""MDN and CVAE: densities, bounds, shapes, and training through the shared pipeline."""

import math

import numpy as np
import pytest
import torch

from flowbelief.data.tasks import Batch, Standardizer
from flowbelief.models.base import ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.schema import ConfigError


def _standardizer():
    return Standardizer(np.array([3.0, -2.0]), np.array([4.0, 2.5]), np.zeros(3), np.ones(3),
                        np.zeros(0), np.ones(0))


def _context(b=3):
    ctx = torch.randn(b, 5, 3, dtype=torch.float64)
    ctx[..., 2] = torch.arange(5.0)
    return ctx, torch.full((b,), 5)


def test_mdn_density_integrates_to_one():
    torch.manual_seed(0)
    model = MixtureDensityNetwork(ModelConfig(3, 2, 0, ConditionerConfig(kind="gru")),
                                  _standardizer()).double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.5 * torch.randn_like(p))
    ctx, lengths = _context()
    belief = model.belief(ctx, lengths, samples=2000)
    for b in range(3):
        x, y = belief.bounds(b, margin=1.5)
        xs, ys, logp = belief.grid(x, y, n=800, index=b)  # fine: components can be narrow
        mass = np.exp(logp).sum() * (xs[1] - xs[0]) * (ys[1] - ys[0])
        assert mass == pytest.approx(1, abs=0.01)
    assert belief.sample(4).shape == (4, 3, 2)


def test_mdn_options_are_checked():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in model.options: \[.componets.\]"):
        MixtureDensityNetwork(ModelConfig(3, 2, options={"componets": 3}))


def test_cvae_bound_lies_below_the_exact_log_likelihood():
    """A linear-Gaussian CVAE: x = A z + b + noise has an exact Gaussian marginal."""
    torch.manual_seed(0)
    model = ConditionalVAE(ModelConfig(3, 2, 0, ConditionerConfig(kind="lstm"),
                                       options={"layers": 1, "hidden": 16, "importance": 512}),
                           _standardizer()).double()
    ctx, lengths = _context(b=4)
    embedding = model.embed(ctx, lengths)
    x = torch.randn(4, 2, dtype=torch.float64) * 3
    # the exact marginal by brute-force quadrature over a 2-D latent grid
    g = torch.linspace(-7, 7, 401, dtype=torch.float64)
    zz = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        loc, scale = model.decode(zz[:, None, :].expand(-1, 4, -1),
                                  embedding[None].expand(zz.shape[0], -1, -1))
        log_joint = (torch.distributions.Normal(loc, scale).log_prob(x).sum(-1)
                     + torch.distributions.Normal(0.0, 1.0).log_prob(zz).sum(-1)[:, None])
        exact = torch.logsumexp(log_joint, 0) + 2 * math.log(g[1] - g[0])
        # the bound holds in expectation: average independent estimates, allow their SE
        bound1 = torch.stack([model.iwae_bound(x, embedding, 1) for _ in range(200)])
        bound512 = torch.stack([model.iwae_bound(x, embedding, 512) for _ in range(20)])
    se = bound512.std(0) / math.sqrt(20)
    assert torch.all(bound512.mean(0) <= exact + 3 * se + 1e-6)
    assert torch.all(bound1.mean(0) < bound512.mean(0))  # more samples, tighter bound
    assert torch.all(bound512.mean(0) > exact - 0.5)  # and close to the truth
    assert model.exact_log_prob is False
    sample = model.distribution(embedding).sample((7,))
    assert sample.shape == (7, 4, 2)


def test_cvae_training_loss_is_finite_and_has_gradients():
    torch.manual_seed(0)
    model = ConditionalVAE(ModelConfig(3, 2, 0, ConditionerConfig(kind="rnn"),
                                       options={"layers": 2, "hidden": 8}), _standardizer())
    ctx, lengths = _context(b=16)
    batch = Batch(ctx.float(), lengths, None, torch.randn(16, 2))
    loss = model.training_loss(batch)
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None for p in model.parameters())
