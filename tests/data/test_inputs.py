"""The inputs a learned model derives: exact shifts, deltas and moments, clear errors."""

import numpy as np
import pytest
import torch

from flowbelief.config import ModelSpec
from flowbelief.data.blocks import BlockTaskData
from flowbelief.data.inputs import InputConfig, Shift, input_values, reference_columns, step_deltas
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.runs.estimator import build_model


def spec(inputs=None, kind="flow"):
    return ModelSpec(kind=kind, conditioner=ConditionerConfig(kind="gru", hidden=8),
                     flow=FlowConfig(transforms=2),
                     inputs=InputConfig() if inputs is None else inputs)


def perturbed(model):
    torch.manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return model.double().eval()


def test_config_defaults_and_errors():
    assert InputConfig() == InputConfig(deltas=True, reference="last", time="relative")
    assert InputConfig.published() == InputConfig(False, "none", "published")
    assert InputConfig.from_dict(InputConfig().to_dict()) == InputConfig()
    with pytest.raises(ValueError, match="inputs.reference"):
        InputConfig(reference="first")
    with pytest.raises(ValueError, match="inputs.time"):
        InputConfig(time="absolute")
    with pytest.raises(ValueError, match="inputs.deltas"):
        InputConfig(deltas="yes")
    with pytest.raises(ValueError, match="unknown inputs options"):
        InputConfig.from_dict({"delta": True})


def test_reference_columns():
    assert reference_columns(("x", "y"), ("obs_x", "obs_y")) == (0, 1)
    assert reference_columns(("py", "speed"), ("px", "py")) == (1, -1)
    assert reference_columns(("v",), ("obs_x", "obs_y")) == (-1,)


def test_step_deltas_masks_first_step_and_padding():
    context = torch.tensor([[[1.0, 0.0], [3.0, 1.0], [6.0, 2.0]],
                            [[2.0, 0.0], [2.5, 0.5], [9.0, 9.0]]])
    deltas = step_deltas(context, torch.tensor([3, 2]))
    assert torch.equal(deltas, torch.tensor([[[0.0, 0.0], [2.0, 1.0], [3.0, 1.0]],
                                             [[0.0, 0.0], [0.5, 0.5], [0.0, 0.0]]]))


def test_input_values_closed_form():
    # two trajectories: rows 0-2 and 3-4 (obs, t)
    features = np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 2.0], [10.0, 0.0], [12.0, 0.5]])
    first = np.array([True, False, False, True, False])
    values = input_values(features, first, last_rows=np.array([1, 3]),
                          targets=np.array([[2.5], [11.0]]), query=np.array([[1.5], [0.4]]),
                          columns=(0,))
    assert np.array_equal(values["deltas"], [[1.0, 1.0], [2.0, 1.0], [2.0, 0.5]])
    assert np.array_equal(values["residual"], [[1.5], [1.0]])
    assert np.array_equal(values["ahead"], [[0.5], [0.4]])


def test_shift_is_exact_and_keeps_shapes():
    shift = Shift(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
    x = torch.randn(5, 2, 2)
    y, ladj = shift.call_and_ladj(x)
    assert torch.allclose(shift.inv(y), x, atol=1e-6) and torch.equal(ladj, torch.zeros(5, 2))
    assert torch.equal(y, x + shift.shift)
    assert shift.forward_shape(torch.Size([2])) == torch.Size([2])


@pytest.mark.parametrize("kind", ["flow", "mdn"])
def test_reference_shift_is_exact(bimodal_small, kind):
    """With a reference the belief is the head's belief moved by the last observation:
    log p(x | h) = log p_head(x - ref | h), and samples move with it."""
    data = build_task(bimodal_small, TaskConfig(kind="filter"))
    std = data.fit_standardizer(bimodal_small, inputs=InputConfig())
    model = perturbed(build_model(spec(kind=kind), data, std))
    assert isinstance(model, FlowModel if kind == "flow" else MixtureDensityNetwork)
    assert model.config.reference == (0, 1) and model.uses_reference
    batch = data.batch(torch.arange(40))
    context, target = batch.context.double(), batch.target.double()
    embedding, reference = model.split(model.embed(context, batch.lengths))
    assert embedding.shape == (40, model.head_dim)
    assert model.context_dim == model.head_dim + 2
    last = context[torch.arange(40), batch.lengths - 1, :2]
    assert torch.equal(reference, last)
    head = model.head_distribution(embedding)
    full = model(context, batch.lengths)
    assert torch.allclose(full.log_prob(target), head.log_prob(target - last), atol=1e-10)
    torch.manual_seed(3)
    draws = full.sample((7,))
    torch.manual_seed(3)
    assert torch.allclose(draws, head.sample((7,)) + last, atol=1e-10)


def test_published_inputs_reproduce_the_published_model(bimodal_small):
    """InputConfig.published() is the paper's model: same network inputs, same densities."""
    data = build_task(bimodal_small, TaskConfig(kind="history", known_time=True))
    std = data.fit_standardizer(bimodal_small)
    assert np.array_equal(std.head_loc, std.target_loc)
    assert np.array_equal(std.delta_scale, np.ones(3))
    model = build_model(spec(InputConfig.published()), data, std)
    assert not model.uses_reference and model.conditioner.net.input_size == 3
    batch = data.batch(torch.arange(30))
    scaled = (batch.context - model.context_loc) / model.context_scale
    scaled = scaled * (torch.arange(batch.context.shape[1])[None] < batch.lengths[:, None]
                       )[..., None]
    expected = torch.cat([model.conditioner(scaled, batch.lengths), batch.query], -1)
    assert torch.allclose(model.embed(batch.context, batch.lengths, batch.query), expected)


def test_fitted_maps_standardize_the_derived_inputs(bimodal_small):
    data = build_task(bimodal_small, TaskConfig(kind="history", known_time=True))
    std = data.fit_standardizer(bimodal_small, inputs=InputConfig())
    model = build_model(spec(), data, std)
    assert model.conditioner.net.input_size == 6
    last = data.starts + data.lengths - 1
    residual = (data.targets - data.features[last, :2]).double().numpy()
    assert np.allclose(std.head_loc, residual.mean(0)) and np.allclose(
        std.head_scale, residual.std(0))
    ahead = (data.query[:, 0] - data.features[last, 2]).double().numpy()
    assert np.allclose(std.ahead_loc, ahead.mean()) and np.allclose(std.ahead_scale,
                                                                    ahead.std())
    assert np.isclose(std.context_loc[-1], bimodal_small.times.mean())
    # the published reporting scale is unchanged
    assert np.array_equal(std.target_scale, data.fit_standardizer(bimodal_small).target_scale)


def test_streamed_maps_equal_in_memory(tmp_path, bimodal_small):
    from flowbelief.data import hdf5 as datasets

    path = tmp_path / "b.h5"
    datasets.save(bimodal_small, path)
    config = TaskConfig(kind="history")
    stream = BlockTaskData(path, config, fractions=(1.0, 0.0, 0.0),
                               block_trajectories=100)
    try:
        memory = build_task(bimodal_small, config)
        a = stream.fit_standardizer(inputs=InputConfig())
        b = memory.fit_standardizer(bimodal_small, inputs=InputConfig())
    finally:
        stream.close()
    for name in ("delta_loc", "delta_scale", "head_loc", "head_scale", "context_loc",
                 "context_scale"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-9), name


def test_model_config_round_trip_and_checks():
    config = ModelConfig(3, 2, inputs=InputConfig(), reference=(0, 1))
    assert ModelConfig.from_dict(config.to_dict()) == config
    assert ModelConfig.from_dict({"features": 3, "target_dim": 2}).inputs == \
        InputConfig.published()
    with pytest.raises(ValueError, match="reference names 1 columns"):
        ModelConfig(3, 2, reference=(0,))
    with pytest.raises(ValueError, match="beyond the context"):
        ModelConfig(3, 2, reference=(0, 5))


def test_reference_of_caches_no_traced_tensor():
    """reference_of keeps its index and mask once per columns, but not while torch.export
    traces (a cached fake tensor made every later export fail)."""
    from flowbelief.data.inputs import reference_of

    class Reference(torch.nn.Module):
        def forward(self, last):
            return reference_of(last, (0, -1, 2))

    last = torch.arange(12.0).view(3, 4)
    for _ in range(2):  # the second trace met the first one's fake tensors
        program = torch.export.export(Reference(), (torch.randn(3, 4),))
    expected = torch.tensor([[0.0, 0.0, 2.0], [4.0, 0.0, 6.0], [8.0, 0.0, 10.0]])
    assert torch.equal(program.module()(last), expected)
    assert torch.equal(reference_of(last, (0, -1, 2)), expected)
