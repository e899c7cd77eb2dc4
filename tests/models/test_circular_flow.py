"""Flows over R^k x (S^1)^m (flowbelief.models.circular): an exact density on the cylinder
and the torus, periodic in the angles, samples on [-pi, pi) that agree with it, an exact
log-determinant, one mode across +-pi after training, and the model around it (config,
checkpoints, the fast paths refused)."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from flowbelief.angles import wrap
from flowbelief.data.inputs import InputConfig
from flowbelief.data.tasks import Standardizer
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.circular import PartialLULinear, build_flow
from flowbelief.models.flows import FlowConfig
from flowbelief.validation import InputError

TAU = 2 * math.pi


def random_flow(config: FlowConfig, features: int, circular: tuple[int, ...],
                context: int = 3, seed: int = 0):
    """A float64 circular flow with every parameter moved off its initialization."""
    torch.manual_seed(seed)
    flow = build_flow(config, features, context, circular).double()
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return flow


def angles(n: int) -> torch.Tensor:
    """``n`` midpoints of equal cells of [-pi, pi) (the circle's quadrature nodes)."""
    return (torch.arange(n, dtype=torch.float64) + 0.5) / n * TAU - math.pi


def cylinder_grid(flow, c, reach: float = 25.0, real: int = 1001, around: int = 512):
    """The density of the (real, angle) flow on a grid: ``p [real, around]``, the real
    nodes, the angle nodes and the cell area."""
    r = torch.linspace(-reach, reach, real, dtype=torch.float64)
    a = angles(around)
    points = torch.stack(torch.meshgrid(r, a, indexing="ij"), -1).reshape(-1, 1, 2)
    with torch.no_grad():
        p = flow(c).log_prob(points).exp().reshape(real, around)
    return p, r, a, float(r[1] - r[0]) * TAU / around


CYLINDER = [FlowConfig(transforms=3), FlowConfig(family="nsf", transforms=3),
            FlowConfig(transforms=3, residual_blocks=2)]


@pytest.mark.parametrize("config", CYLINDER, ids=["maf", "nsf", "residual"])
def test_the_density_integrates_to_one_on_the_cylinder(config):
    flow = random_flow(config, 2, (1,))
    p, *_, cell = cylinder_grid(flow, torch.randn(1, 3, dtype=torch.float64))
    assert p.sum() * cell == pytest.approx(1.0, abs=2e-3)
    assert p[0].max() < 1e-6 and p[-1].max() < 1e-6  # the grid holds the mass


@pytest.mark.parametrize("config", CYLINDER[::2], ids=["made", "residual"])
def test_the_density_integrates_to_one_on_the_torus(config):
    # every dimension an angle: the family does not matter, the MADE does
    flow = random_flow(config, 2, (0, 1))
    a = angles(400)
    points = torch.stack(torch.meshgrid(a, a, indexing="ij"), -1).reshape(-1, 1, 2)
    with torch.no_grad():
        p = flow(torch.randn(1, 3, dtype=torch.float64)).log_prob(points).exp()
    assert float(p.sum()) * (TAU / 400) ** 2 == pytest.approx(1.0, abs=1e-3)
    # and on the circle (one angle: zuko's element-wise spline of the context)
    circle = random_flow(FlowConfig(transforms=3), 1, (0,))
    a = angles(4000)
    with torch.no_grad():
        q = circle(torch.randn(1, 3, dtype=torch.float64)).log_prob(a[:, None, None]).exp()
    assert float(q.sum()) * TAU / 4000 == pytest.approx(1.0, abs=1e-5)


def test_the_density_is_periodic_in_the_angles_only():
    # three dimensions, the permutations moving the angles around: a mask not carried
    # along would make a real dimension periodic or an angle not
    flow = random_flow(FlowConfig(transforms=4), 3, (0, 2))
    c = torch.randn(64, 3, dtype=torch.float64)
    x = torch.stack([torch.rand(64) * TAU - math.pi, torch.randn(64),
                     torch.rand(64) * TAU - math.pi], -1).double()
    with torch.no_grad():
        d = flow(c)
        base = d.log_prob(x)
        for turns in (-2.0, 1.0, 3.0):
            shifted = x + TAU * turns * torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
            assert torch.allclose(d.log_prob(shifted), base, atol=1e-9)
        moved = d.log_prob(x + TAU * torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert ((moved - base).abs() > 1e-3).float().mean() > 0.9


def test_the_density_is_continuous_across_pi():
    # the MADEs see an angle as its cosine and sine: what depends on it does not jump (the
    # first block's MADE sees the angle as it is given: the real value conditioned on it)
    flow = random_flow(FlowConfig(transforms=2, permutation=False), 2, (0,), seed=3)
    c = torch.randn(32, 3, dtype=torch.float64)
    x = torch.randn(32, 2, dtype=torch.float64)
    below, above = x.clone(), x.clone()
    below[:, 0], above[:, 0] = math.pi - 1e-7, -math.pi + 1e-7
    with torch.no_grad():
        d = flow(c)
        assert torch.allclose(d.log_prob(below), d.log_prob(above), atol=1e-4)


def test_samples_lie_on_the_circle_and_agree_with_the_density():
    flow = random_flow(FlowConfig(transforms=3), 2, (1,), seed=1)
    c = torch.randn(1, 3, dtype=torch.float64)
    p, r, a, cell = cylinder_grid(flow, c)
    entropy = -float((p * p.clamp_min(1e-300).log()).sum()) * cell
    torch.manual_seed(0)
    with torch.no_grad():
        draws = flow(c).sample((20000,))[:, 0]
        logp = flow(c).log_prob(draws[:, None])[:, 0]
    assert draws[:, 1].min() >= -math.pi and draws[:, 1].max() < math.pi
    mc, se = float(-logp.mean()), float(logp.std() / math.sqrt(len(logp)))
    assert abs(mc - entropy) < 4 * se + 1e-3
    # the angle's marginal: the draws' ECDF against the quadrature's CDF
    marginal = p.sum(0) * float(r[1] - r[0])
    cdf = np.concatenate([[0.0], np.cumsum(marginal.numpy()) * TAU / len(a)])
    edges = np.linspace(-math.pi, math.pi, len(a) + 1)
    result = stats.kstest(draws[:, 1].numpy(), lambda v: np.interp(v, edges, cdf))
    assert result.pvalue > 1e-3


def test_the_log_determinant_is_the_jacobians_and_the_transform_inverts():
    # two real dimensions, so the blocks hold LU-linear maps (of the reals only)
    flow = random_flow(FlowConfig(transforms=3), 3, (1,), seed=2)
    transform = flow(torch.randn(1, 3, dtype=torch.float64)).transform
    assert any(isinstance(t, PartialLULinear) for t in flow.transform.transforms)

    def one(x):  # one point [3] through the transform of one context
        return transform(x[None])[0]

    for x in (torch.tensor([0.3, 2.9, -1.2]), torch.tensor([-1.5, -3.0, 0.7]),
              torch.tensor([0.1, 0.2, 0.3])):
        x = x.double()
        jacobian = torch.autograd.functional.jacobian(one, x)
        _, ladj = transform.call_and_ladj(x[None])
        assert float(ladj[0].detach()) == pytest.approx(float(torch.linalg.slogdet(jacobian)[1]),
                                               abs=1e-8)
        assert torch.allclose(transform.inv(transform(x[None]))[0], x, atol=1e-9)
        around = x + torch.tensor([0.0, 2 * TAU, 0.0], dtype=torch.float64)
        assert torch.allclose(transform.inv(transform(around[None]))[0], x, atol=1e-9)


def test_a_belief_across_pi_is_one_mode():
    """Trained on a von Mises angle centred at pi (kappa 4) beside a normal value."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    target = torch.tensor(np.stack([rng.normal(0.0, 1.0, 4000),
                                    np.angle(-np.exp(1j * rng.vonmises(0.0, 4.0, 4000)))],
                                   -1), dtype=torch.float32)
    flow = build_flow(FlowConfig(transforms=3), 2, 1, (1,))
    optimizer = torch.optim.Adam(flow.parameters(), lr=1e-2)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, 600)
    c = torch.zeros(512, 1)
    for _ in range(600):
        batch = target[torch.randint(len(target), (512,))]
        loss = -flow(c).log_prob(batch).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    with torch.no_grad():
        d = flow(torch.zeros(1, 1))
        at = d.log_prob(torch.tensor([[[0.0, math.pi - 0.05]], [[0.0, -math.pi + 0.05]],
                                      [[0.0, 0.0]]]))[:, 0]
        draws = d.sample((4000,))[:, 0]
        mode = draws[d.log_prob(draws[:, None])[:, 0].argmax()]
    # von Mises: log p(pi -+ 0.05) - log p(0) = 4 (cos 0.05 + 1), about 8 nats
    assert abs(float(at[0] - at[1])) < 0.5
    assert float(at[:2].min() - at[2]) > 5.0
    assert abs(float(wrap(mode[1] - math.pi))) < 0.2


def test_the_unaf_family_has_no_circular_flow():
    with pytest.raises(ValueError, match="no circular transform"):
        build_flow(FlowConfig(family="unaf"), 2, 3, (1,))
    with pytest.raises(ValueError, match="not distinct dimensions"):
        build_flow(FlowConfig(), 2, 3, (2,))


# --- the model around the flow ------------------------------------------------------------
def circular_model(**changes) -> FlowModel:
    """A flow model of a (theta, omega) target, theta circular, omega relative to the last
    observation of context column 1."""
    config = ModelConfig(features=3, target_dim=2, flow=FlowConfig(transforms=3),
                         inputs=InputConfig(), reference=(-1, 1), circular=(0,), **changes)
    standardizer = Standardizer(np.array([0.0, 1.0]), np.array([1.0, 2.0]), np.zeros(3),
                                np.ones(3), np.zeros(0), np.ones(0), circular=(0,))
    return FlowModel(config, standardizer)


def test_a_flow_model_with_angles_takes_the_zuko_path_and_stays_on_the_circle():
    model = circular_model().eval()
    assert not model.fused and not model.compilable
    with pytest.raises(InputError, match="served compiled"):
        model.compiled_distribution()
    context = torch.zeros(4, 5, 3)
    context[..., 1] = 100.0  # far off: the reference moves omega, never theta
    context[..., 2] = torch.arange(5.0)
    lengths = torch.full((4,), 5)
    with torch.no_grad():
        d = model(context, lengths)
        draws = d.sample((2000,))
        frozen = model.frozen_distribution()(model.embed(context, lengths))
        assert torch.allclose(frozen.log_prob(draws), d.log_prob(draws), atol=1e-5)
        shifted = draws + torch.tensor([TAU, 0.0])
        assert torch.allclose(d.log_prob(shifted), d.log_prob(draws), atol=1e-4)
    assert draws[..., 0].min() >= -math.pi and draws[..., 0].max() < math.pi
    assert draws[..., 1].mean() > 50
    assert model.standardizer.circular == (0,)


def test_a_checkpoint_with_angles_reloads_and_old_ones_have_none():
    model = circular_model()
    saved = model.checkpoint()
    assert saved["config"]["circular"] == [0]
    again = FlowModel.from_checkpoint(saved)
    x = torch.tensor([[3.1, 100.0], [-3.1, 99.0]])
    context, lengths = torch.full((2, 2, 3), 100.0), torch.full((2,), 2)
    with torch.no_grad():
        assert torch.equal(again(context, lengths).log_prob(x), model(context, lengths)
                           .log_prob(x))
    plain = ModelConfig(features=3, target_dim=2).to_dict()
    assert "circular" not in plain  # a checkpoint without angles, as before
    assert ModelConfig.from_dict(plain).circular == ()


def test_the_model_config_refuses_what_cannot_be_circular():
    with pytest.raises(ValueError, match="cannot have a reference"):
        ModelConfig(features=3, target_dim=2, reference=(0, 1), circular=(0,))
    with pytest.raises(ValueError, match="not distinct dimensions"):
        ModelConfig(features=3, target_dim=2, circular=(0, 2))
    with pytest.raises(ValueError, match="not the model's"):
        FlowModel(ModelConfig(features=3, target_dim=2, circular=(1,)),
                  Standardizer(np.zeros(2), np.ones(2), np.zeros(3), np.ones(3), np.zeros(0),
                               np.ones(0)))
