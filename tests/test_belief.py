"""Belief: a torch Distribution (shapes, broadcasting, gradients, rsample against log_prob,
Monte-Carlo moments against closed forms, indexing, expand, devices, dtypes)."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import (
    Categorical,
    Distribution,
    Independent,
    MixtureSameFamily,
    MultivariateNormal,
    Normal,
)

from flowbelief.belief import Belief
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.flows import FlowConfig
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.validation import InputError

FEATURES = 3


def flow_model(kind=FlowModel, dtype=torch.float64, seed=1):
    torch.manual_seed(seed)
    config = ModelConfig(FEATURES, 2, 0, ConditionerConfig(kind="gru", hidden=8, embedding=6),
                         FlowConfig(transforms=2, hidden=(8,)))
    model = kind(config).to(dtype).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return model


def contexts(batch=4, steps=5, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(batch, steps, FEATURES, generator=g, dtype=dtype)
    ctx[..., -1] = torch.arange(steps, dtype=dtype) * 0.5
    lengths = torch.tensor([steps, 3, 1, 4][:batch])
    return ctx, lengths


@pytest.fixture(scope="module")
def model():
    return flow_model()


def test_is_a_torch_distribution_with_batch_and_event_shapes(model):
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)
    assert isinstance(belief, Distribution)
    assert belief.batch_shape == (4,) and belief.event_shape == (2,)
    single = model.belief(ctx[:1], lengths[:1], single=True)
    assert single.batch_shape == () and single.event_shape == (2,)
    assert repr(belief) == ("Belief(batch_shape=[4], event_shape=[2], model=flow, "
                            "device=cpu, dtype=float64)")


@pytest.mark.parametrize("layout", ["single", "batch", "slice", "expanded"])
def test_shapes_of_every_method_for_every_batch_layout(model, layout):
    ctx, lengths = contexts()
    full = model.belief(ctx, lengths, samples=64)
    belief = {"single": full[2], "batch": full, "slice": full[1:3],
              "expanded": full[:1].expand((3, 2))}[layout]
    b = tuple(belief.batch_shape)
    assert b == {"single": (), "batch": (4,), "slice": (2,), "expanded": (3, 2)}[layout]
    assert belief.sample().shape == (*b, 2)
    assert belief.sample((2, 3)).shape == (2, 3, *b, 2)
    assert belief.sample(5).shape == (5, *b, 2)
    assert belief.rsample((7,)).shape == (7, *b, 2)
    assert belief.log_prob(torch.zeros(*b, 2)).shape == b  # one point per context
    assert belief.log_prob(torch.zeros(6, *b, 2)).shape == (6, *b)
    assert belief.log_prob(torch.zeros(6, *(1,) * len(b), 2)).shape == (6, *b)  # N points each
    assert belief.log_prob(np.zeros((2, 6, *b, 2))).shape == (2, 6, *b)  # numpy too
    assert belief.mean.shape == (*b, 2) and belief.variance.shape == (*b, 2)
    assert belief.covariance_matrix.shape == (*b, 2, 2)
    assert belief.entropy().shape == b
    moments = belief.moments()
    assert moments.mean_se.shape == (*b, 2) and moments.covariance_se.shape == (*b, 2, 2)
    assert moments.entropy_se.shape == b and moments.samples == 64
    assert belief.hpd_threshold(0.9).shape == b
    assert belief.hpd_contains(torch.zeros(6, *b, 2), 0.9).shape == (6, *b)


def test_shapes_that_fit_no_rule_are_refused_naming_both(model):
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)
    with pytest.raises(InputError, match=r"\[5, 2\] does not broadcast.*batch shape \[4\]"):
        belief.log_prob(torch.zeros(5, 2))  # [N, D] with N != B: ambiguous, refused
    with pytest.raises(InputError, match=r"shape \[\.\.\., 2\].*got \[4, 3\]"):
        belief.log_prob(torch.zeros(4, 3))
    with pytest.raises(InputError, match=r"got \[\]"):
        belief.log_prob(torch.tensor(0.0))
    with pytest.raises(InputError, match="NaN"):
        belief.log_prob(torch.full((4, 2), float("nan")))
    with pytest.raises(InputError, match="real numbers"):
        belief.log_prob(np.array([["a", "b"]] * 4))
    with pytest.raises(InputError, match="sample_shape"):
        belief.sample("3")
    with pytest.raises(IndexError, match=r"batch shape \[4\]"):
        belief[7]
    with pytest.raises(InputError, match="cannot expand"):
        belief.expand((3,))


def test_indexing_and_expand_select_the_right_contexts(model):
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)
    x = torch.randn(5, 1, 2, dtype=torch.float64)
    all_lp = belief.log_prob(x)
    for i in range(4):
        one = model.belief(ctx[i:i + 1], lengths[i:i + 1], single=True)
        assert torch.allclose(belief[i].log_prob(x[:, 0]), one.log_prob(x[:, 0]), atol=1e-12)
        assert torch.allclose(belief[i].log_prob(x[:, 0]), all_lp[:, i], atol=1e-12)
    picked = belief[torch.tensor([3, 0, 3])]
    assert torch.allclose(picked.log_prob(x), all_lp[:, [3, 0, 3]], atol=1e-12)
    assert torch.allclose(belief[torch.tensor([True, False, True, False])].log_prob(x),
                          all_lp[:, [0, 2]], atol=1e-12)
    grown = belief[1].expand((2, 3))
    assert torch.allclose(grown.log_prob(x[:, :, None]),
                          all_lp[:, 1, None, None].expand(5, 2, 3), atol=1e-12)
    assert len(list(belief)) == 4  # iterable over the batch
    draws = grown.sample(2000, seed=0)  # independent copies, not one draw repeated
    assert not torch.equal(draws[:, 0, 0], draws[:, 1, 2])


def test_gradients_reach_every_parameter_and_the_context(model):
    ctx, lengths = contexts()
    ctx = ctx.clone().requires_grad_(True)
    belief = model.belief(ctx, lengths)
    x = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    model.zero_grad()
    belief.log_prob(x).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert not missing
    assert ctx.grad is not None and ctx.grad.abs().sum() > 0 and x.grad.abs().sum() > 0
    # rsample: gradients to the parameters and the context too (a new belief: as with any
    # distribution built from a network's output, one backward per graph)
    model.zero_grad()
    ctx.grad = None
    belief = model.belief(ctx, lengths)
    belief.rsample((8,)).pow(2).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert not missing and ctx.grad.abs().sum() > 0
    # and none on request
    with torch.inference_mode():
        assert not belief.log_prob(x.detach()).requires_grad
    with torch.no_grad():
        assert not belief.log_prob(x.detach()).requires_grad
    assert not belief.sample(3).requires_grad  # sample never carries gradients


def test_rsample_agrees_with_log_prob_on_a_box(model):
    """P(X in box) from samples against the integral of exp(log_prob) over the box."""
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)[0]
    with torch.no_grad():
        draws = belief.rsample((40_000,), seed=1)
        lo, hi = draws.quantile(0.2, 0), draws.quantile(0.7, 0)
        n = 400
        xs = torch.linspace(float(lo[0]), float(hi[0]), n + 1, dtype=torch.float64)
        ys = torch.linspace(float(lo[1]), float(hi[1]), n + 1, dtype=torch.float64)
        cx, cy = (xs[1:] + xs[:-1]) / 2, (ys[1:] + ys[:-1]) / 2  # cell midpoints
        gx, gy = torch.meshgrid(cx, cy, indexing="ij")
        density = belief.log_prob(torch.stack([gx, gy], -1).reshape(-1, 2)).exp()
        integral = float(density.sum() * (xs[1] - xs[0]) * (ys[1] - ys[0]))
    inside = ((draws >= lo) & (draws <= hi)).all(-1).double()
    p, se = float(inside.mean()), float(inside.std() / math.sqrt(len(inside)))
    assert abs(p - integral) < 4 * se + 2e-3, (p, integral, se)


def test_eval_and_train_modes_give_the_same_belief(model):
    ctx, lengths = contexts()
    x = torch.randn(3, 4, 2, dtype=torch.float64)
    model.eval()
    evaluated = model.belief(ctx, lengths).log_prob(x)
    model.train()
    try:
        trained = model.belief(ctx, lengths).log_prob(x)
    finally:
        model.eval()
    assert torch.allclose(evaluated, trained, atol=1e-12)


def test_float64_and_float32(model):
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)
    x = torch.randn(3, 4, 2, dtype=torch.float64)
    assert belief.dtype == torch.float64 and belief.sample(2).dtype == torch.float64
    assert belief.log_prob(x).dtype == torch.float64
    single = belief.to(dtype=torch.float32)
    assert single.dtype == torch.float32 and single.sample(2).dtype == torch.float32
    assert torch.allclose(single.log_prob(x).double(), belief.log_prob(x), atol=1e-4)
    assert next(model.parameters()).dtype == torch.float64  # the model itself is not moved
    with pytest.raises(InputError, match="floating-point"):
        belief.to(dtype=torch.int64)


def test_moments_and_entropy_against_a_gaussian_closed_form():
    loc = torch.tensor([[1.0, -2.0], [0.0, 3.0]], dtype=torch.float64)
    cov = torch.tensor([[[2.0, 0.6], [0.6, 1.0]], [[0.5, 0.0], [0.0, 4.0]]],
                       dtype=torch.float64)
    gaussian = MultivariateNormal(loc, cov)
    belief = Belief(gaussian, samples=20_000, seed=3)
    m = belief.moments()
    assert ((m.mean - loc).abs() < 4.5 * m.mean_se).all()
    assert ((m.covariance - cov).abs() < 4.5 * m.covariance_se).all()
    exact = gaussian.entropy()
    assert ((m.entropy - exact).abs() < 4.5 * m.entropy_se).all()
    assert torch.allclose(belief.entropy(), m.entropy)
    assert torch.equal(belief.mean, Belief(gaussian, samples=20_000, seed=3).mean)  # seeded
    # more draws, smaller error
    assert (belief.moments(80_000).entropy_se < m.entropy_se).all()


def test_fixed_distributions_index_and_move():
    """Classical filters' Gaussian mixtures and diagonal normals index and move too."""
    logits = torch.log(torch.tensor([[0.3, 0.7], [0.5, 0.5], [0.9, 0.1]], dtype=torch.float64))
    means = torch.randn(3, 2, 2, dtype=torch.float64)
    mixture = MixtureSameFamily(Categorical(logits=logits),
                                MultivariateNormal(means, torch.eye(2, dtype=torch.float64)
                                                   .expand(3, 2, 2, 2)))
    diag = Independent(Normal(torch.zeros(3, 2), torch.ones(3, 2)), 1)
    x = torch.randn(5, 1, 2, dtype=torch.float64)
    for dist in (mixture, diag):
        belief = Belief(dist)
        full = dist.log_prob(x.to(belief.dtype))
        assert torch.allclose(belief.log_prob(x), full)
        assert torch.allclose(belief[torch.tensor([2, 0])].log_prob(x), full[:, [2, 0]])
        assert belief.to(dtype=torch.float64).log_prob(x).dtype == torch.float64
        assert belief.to("meta").sample(4).device.type == "meta"
    with pytest.raises(NotImplementedError, match="rsample"):
        Belief(mixture).rsample((2,))


def test_devices(model):
    ctx, lengths = contexts()
    belief = model.belief(ctx, lengths)
    meta = belief.to("meta")  # every tensor the belief makes follows its device
    assert meta.device.type == "meta" and meta.sample((3,)).device.type == "meta"
    assert meta.log_prob(torch.zeros(3, 4, 2)).shape == (3, 4)
    assert meta.log_prob(torch.zeros(3, 4, 2)).device.type == "meta"
    assert next(model.parameters()).device.type == "cpu"
    with pytest.raises(InputError, match="unknown device"):
        belief.to("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA"):
            belief.to("cuda")
    else:
        on_gpu = belief.to("cuda")
        x = torch.randn(3, 4, 2, dtype=torch.float64)
        assert torch.allclose(on_gpu.log_prob(x).cpu(), belief.log_prob(x), atol=1e-8)
        assert on_gpu.sample(2).device.type == "cuda"


def test_the_cvae_belief_says_its_log_prob_is_a_bound():
    cvae = flow_model(ConditionalVAE)
    ctx, lengths = contexts()
    belief = cvae.belief(ctx, lengths)
    assert not belief.exact and "log_prob=lower bound" in repr(belief)
    assert belief.log_prob(torch.zeros(4, 2, dtype=torch.float64)).shape == (4,)
    assert model_is_exact(flow_model())


def model_is_exact(model):
    ctx, lengths = contexts()
    return model.belief(ctx, lengths).exact


def test_mixture_density_network_belief_samples_without_rsample():
    mdn = flow_model(MixtureDensityNetwork)
    ctx, lengths = contexts()
    belief = mdn.belief(ctx, lengths)
    assert not belief.has_rsample and belief.sample(3).shape == (3, 4, 2)
    with pytest.raises(NotImplementedError, match="rsample"):
        belief.rsample((2,))


def test_unseeded_draws_are_fresh_and_seeded_ones_repeat():
    belief = Belief(Independent(Normal(torch.zeros(1, 2), torch.ones(1, 2)), 1), single=True)
    assert not torch.equal(belief.sample(50), belief.sample(50))
    torch.manual_seed(3)
    state = torch.get_rng_state()
    seeded = belief.sample(50, seed=7)
    assert torch.equal(torch.get_rng_state(), state)  # the global generator is left alone
    assert torch.equal(seeded, belief.sample(50, seed=7))
    assert not torch.equal(seeded, belief.sample(50, seed=8))
    assert torch.equal(belief.rsample(5, seed=2), belief.rsample(5, seed=2))
