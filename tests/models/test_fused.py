"""The fused evaluator computes exactly the zuko flow's function, faster."""

import pytest
import torch
from conftest import random_flow

from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig, build_flow
from flowbelief.models.fused import PackedFlow, fusable

CONFIGS = [FlowConfig(), FlowConfig(hidden=(8, 6)), FlowConfig(permutation=False),
           FlowConfig(lu_linear=False), FlowConfig(transforms=3),
           FlowConfig(residual_blocks=2), FlowConfig(residual_blocks=1, hidden=(6,),
                                                     permutation=False),
           # a tight MADE input bound (the squash far from linear) and none (older models)
           FlowConfig(made_input_bound=0.7), FlowConfig(residual_blocks=2, made_input_bound=0.7),
           FlowConfig(made_input_bound=0.0), FlowConfig(base_df=5.0),
           FlowConfig(max_block_log_scale=1.0),
           FlowConfig(residual_blocks=2, max_block_log_scale=1.0)]


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("features", [2, 3])
def test_fused_equals_zuko_both_directions(config, features):
    flow = random_flow(config, features, 5)
    assert fusable(flow)
    c = torch.randn(7, 5, dtype=torch.float64)
    reference, fused = flow(c), PackedFlow.pack(flow).distribution(c)
    x = torch.randn(11, 7, features, dtype=torch.float64)
    torch.testing.assert_close(fused.log_prob(x), reference.log_prob(x), rtol=1e-12, atol=1e-10)
    z = torch.randn(11, 7, features, dtype=torch.float64)
    torch.testing.assert_close(fused.transform.inv(z), reference.transform.inv(z),
                               rtol=1e-10, atol=1e-10)
    # and the inverse inverts the forward map (from data points: a random flow's inverse of
    # standard-normal draws can reach 1e7 and beyond, where rounding alone breaks a round trip)
    torch.testing.assert_close(fused.transform.inv(fused.transform(x)), x, rtol=1e-9,
                               atol=1e-9)


@pytest.mark.parametrize("residual", [0, 2])
def test_fused_gradients_equal_zuko(residual):
    flow = random_flow(FlowConfig(residual_blocks=residual), 2, 4, seed=1)
    c = torch.randn(9, 4, dtype=torch.float64, requires_grad=True)
    x = torch.randn(9, 2, dtype=torch.float64)
    grads = []
    for dist in (lambda: flow(c), lambda: PackedFlow.pack(flow).distribution(c)):
        flow.zero_grad()
        c.grad = None
        dist().log_prob(x).sum().backward()
        grads.append([c.grad.clone()] + [p.grad.clone() for p in flow.parameters()])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_fused_log_det_matches_autograd_jacobian():
    flow = random_flow(FlowConfig(), 2, 3, seed=2)
    c = torch.randn(1, 3, dtype=torch.float64)
    transform = PackedFlow.pack(flow).distribution(c).transform
    x = torch.randn(1, 2, dtype=torch.float64)
    jacobian = torch.autograd.functional.jacobian(lambda v: transform(v[None])[0], x[0])
    _, ladj = transform.call_and_ladj(x)
    torch.testing.assert_close(ladj[0], torch.linalg.slogdet(jacobian)[1])


def test_standardization_is_folded_in_exactly():
    flow = random_flow(FlowConfig(), 2, 3, seed=3)
    c = torch.randn(4, 3, dtype=torch.float64)
    loc = torch.tensor([3.0, -2.0], dtype=torch.float64)
    scale = torch.tensor([5.0, 0.5], dtype=torch.float64)
    physical = PackedFlow.pack(flow, loc, scale).distribution(c)
    standard = PackedFlow.pack(flow).distribution(c)
    x = torch.randn(6, 4, 2, dtype=torch.float64) * 4
    torch.testing.assert_close(physical.log_prob(x),
                               standard.log_prob((x - loc) / scale) - scale.log().sum())
    z = torch.randn(6, 4, 2, dtype=torch.float64)
    torch.testing.assert_close(physical.transform.inv(z),
                               standard.transform.inv(z) * scale + loc)


@pytest.mark.parametrize("family", ["nsf", "unaf"])
def test_other_families_are_not_fused(family):
    flow = build_flow(FlowConfig(family=family), 2, 3)
    assert not fusable(flow)
    with pytest.raises(ValueError, match="maf"):
        PackedFlow.pack(flow)


def test_one_feature_flows_are_not_fused():
    assert not fusable(build_flow(FlowConfig(), 1, 3))


@pytest.mark.parametrize("kind", ["identity", "lstm"])
def test_belief_model_fused_and_unfused_agree(kind):
    features = 1 if kind == "identity" else 3
    model = FlowModel(ModelConfig(features=features, target_dim=2,
                                    conditioner=ConditionerConfig(kind=kind))).double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    assert model.fused
    context = torch.randn(5, 4, features, dtype=torch.float64).cumsum(1)
    lengths = torch.tensor([4, 1, 2, 3, 4])
    x = torch.randn(8, 5, 2, dtype=torch.float64)
    fused = model(context, lengths).log_prob(x)
    model.fused = False
    torch.testing.assert_close(fused, model(context, lengths).log_prob(x))
