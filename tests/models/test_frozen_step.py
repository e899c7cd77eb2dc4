"""The prepared serving paths (``frozen_step``, ``PackedFlow.density_kernel``) compute the very
numbers of the paths they stand in for, refuse what those refuse, and keep the weights they
were prepared with."""

import math

import pytest
import torch

from flowbelief.models import native
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.fused import PackedFlow
from flowbelief.validation import InputError

needs_kernels = pytest.mark.skipif(not native.available(), reason="no C++ compiler")


def _model(kind: str, dtype: torch.dtype) -> FlowModel:
    torch.manual_seed(0)
    config = ModelConfig(3, 2, 0, ConditionerConfig(kind=kind, hidden=4, embedding=8))
    return FlowModel(config).to(dtype).eval()


def _stream(step, model: FlowModel, points: torch.Tensor) -> list[torch.Tensor]:
    hidden = model.conditioner.zero_state(points.shape[1], points[0])
    previous, out = points[0], []
    for i, point in enumerate(points):
        first = torch.full((points.shape[1],), i == 0)
        embedding, hidden = step(point, hidden, previous, first)
        previous = point
        out += [embedding, *(hidden if isinstance(hidden, tuple) else (hidden,))]
    return out


@pytest.mark.parametrize("kind", ["rnn", "gru", "lstm"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_frozen_step_equals_step_batch_bit_for_bit(kind, dtype):
    model = _model(kind, dtype)
    points = torch.randn(6, 3, 3, dtype=dtype).cumsum(0)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(
            _stream(model.frozen_step(), model, points),
            _stream(model._step_batch, model, points), strict=True))


def test_frozen_step_refuses_what_step_batch_refuses():
    model = _model("gru", torch.float32)
    point = torch.tensor([[1e12, 0.0, 1.0]])
    hidden, first = model.conditioner.zero_state(1, point), torch.tensor([True])
    messages = []
    for step in (model.frozen_step(), model._step_batch):
        with torch.no_grad(), pytest.raises(InputError) as error:
            step(point, hidden, point, first)
        messages.append(str(error.value))
    assert messages[0] == messages[1]


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_frozen_step_keeps_the_weights_it_was_made_with(kind):
    """Later changes to the weights (training on, ``load_state_dict``) reach a new frozen
    step, not one made before them."""
    model = _model(kind, torch.float32)
    points = torch.randn(3, 2, 3).cumsum(0)
    with torch.no_grad():
        frozen = model.frozen_step()
        before = _stream(frozen, model, points)
        state = {k: v + 0.5 if v.is_floating_point() else v
                 for k, v in model.state_dict().items()}
        model.load_state_dict(state)
        assert all(torch.equal(a, b) for a, b in zip(
            _stream(frozen, model, points), before, strict=True))
        fresh = _stream(model.frozen_step(), model, points)
        assert not torch.equal(fresh[0], before[0])
        assert all(torch.equal(a, b) for a, b in zip(
            fresh, _stream(model._step_batch, model, points), strict=True))


@needs_kernels
@pytest.mark.parametrize("residual", [0, 2])
def test_density_kernel_equals_the_kernel_call(residual):
    """The prepared density call (no gradients) gives ``affine_flow_density``'s numbers;
    with gradients wanted the packed flow keeps the differentiable call."""
    from flowbelief.models.flows import FlowConfig, build_flow

    torch.manual_seed(1)
    flow = build_flow(FlowConfig(residual_blocks=residual, hidden=(4,)), 2, 5)
    with torch.no_grad():
        packed = PackedFlow.pack(flow)
        context, x = torch.randn(3, 5), torch.randn(3, 2)
        assert packed.density_kernel is not None
        served = packed.distribution(context).log_prob(x)
        transform = packed.distribution(context).transform
        r = packed.residual
        rc = transform.residual_context.contiguous() if r else packed.no_residual
        z, ladj = native.affine_flow_density(x, transform.hc.contiguous(), rc,
                                             packed.kernel_weights, -math.log(1e-3),
                                             packed.input_bound)
    assert packed.density_kernel(x, transform.hc.contiguous(), rc)[0].equal(z)
    assert torch.equal(packed.density_kernel(x, transform.hc.contiguous(), rc)[1], ladj)
    trained = PackedFlow.pack(flow)  # weights with gradients: the differentiable call
    assert trained.density_kernel is None
    assert torch.allclose(trained.distribution(context).log_prob(x), served)
