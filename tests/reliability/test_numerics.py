"""Numerical robustness: a non-finite loss or gradient stops training with a clear message
and keeps the last good checkpoint (from which --resume gives the uninterrupted result), or
is skipped and counted; the flow's log-scales are bounded, and extreme magnitudes give
finite beliefs or clear errors."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from flowbelief.data import hdf5 as datasets
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.files import read_checkpoint
from flowbelief.models.flows import ConditionalDiagNormal, FlowConfig, build_flow
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.runs.training import TrainingError
from flowbelief.validation import MAX_STANDARDIZED, InputError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

from .conftest import tiny_config
from .helpers import examples


def weights(run):
    return read_checkpoint(run / "model.pt")["state_dict"]


class NaNGradient(torch.autograd.Function):
    """Zero in the forward pass, a NaN gradient for its input in the backward pass."""

    @staticmethod
    def forward(ctx, parameter):
        ctx.shape = parameter.shape
        return parameter.sum() * 0

    @staticmethod
    def backward(ctx, grad):
        return torch.full(ctx.shape, math.nan)


def poison(monkeypatch, value, after, gradient=False):
    """Make the loss ``value`` (or, with ``gradient``, a gradient NaN under a finite loss)
    from call ``after + 1`` on."""
    import flowbelief.runs.training as training

    original = training.training_loss
    calls = {"n": 0}

    def poisoned(model, batch):
        calls["n"] += 1
        loss = original(model, batch)
        if calls["n"] <= after:
            return loss
        if gradient:
            return loss + NaNGradient.apply(next(model.parameters()))
        return loss * 0 + value

    monkeypatch.setattr(training, "training_loss", poisoned)
    return calls


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_loss_stops_and_resume_finishes_as_if_nothing_happened(
        tmp_path, tiny_data, monkeypatch, value):
    config = tiny_config(tiny_data["bimodal"], {"kind": "history"}, "gru", iterations=20)
    train_run(config, tmp_path / "straight", progress=False)
    poison(monkeypatch, value, after=12)
    run = tmp_path / "poisoned"
    with pytest.raises(TrainingError, match=f"loss became {value} at iteration 13; stopped.*"
                                            "last good checkpoint is kept"):
        train_run(config, run, progress=False)
    assert read_checkpoint(run / "checkpoint.pt")["state"]["iteration"] == 10
    assert not (run / "metrics.json").exists()
    monkeypatch.undo()  # the cause is gone (a transient fault): resume from the good state
    train_run(config, run, resume=True, progress=False)
    a, b = weights(tmp_path / "straight"), weights(run)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_non_finite_gradient_is_never_applied(tmp_path, tiny_data, monkeypatch):
    config = tiny_config(tiny_data["bimodal"], {"kind": "history"}, "gru", iterations=20)
    poison(monkeypatch, math.nan, after=7, gradient=True)
    run = tmp_path / "run"
    with pytest.raises(TrainingError, match="gradient of .* became NaN or infinite .* at "
                                            "iteration 8"):
        train_run(config, run, progress=False)
    checkpoint = read_checkpoint(run / "checkpoint.pt")
    assert checkpoint["state"]["iteration"] == 5
    assert all(torch.isfinite(v).all() for v in checkpoint["model"].values()
               if v.is_floating_point())


def test_skipped_batches_are_counted_and_bounded(tmp_path, tiny_data, monkeypatch):
    calls = poison(monkeypatch, math.inf, after=15)
    config = tiny_config(tiny_data["bimodal"], {"kind": "history"}, "gru", iterations=20,
                         on_nonfinite="skip")
    summary = train_run(config, tmp_path / "skip", progress=False)
    assert summary["skipped_batches"] == 5 and summary["iterations"] == 20
    calls["n"] = 0
    bounded = tiny_config(tiny_data["bimodal"], {"kind": "history"}, "gru", iterations=20,
                          on_nonfinite="skip", max_skips=2)
    with pytest.raises(TrainingError, match=r"inf at iteration 18; stopped \(after skipping "
                                            r"2 batches\).*larger train.max_skips"):
        train_run(bounded, tmp_path / "bounded", progress=False)


# --- bounded scales, extreme magnitudes -------------------------------------------------------
@given(magnitude=st.sampled_from([1e-30, 1.0, 1e10, 1e30, 3e38]),
       sign=st.sampled_from([-1.0, 1.0]), bound=st.sampled_from([1.0, 10.0, 30.0]))
@examples(20)
def test_the_base_log_scale_is_bounded_for_any_context(magnitude, sign, bound):
    base = ConditionalDiagNormal(2, 3, 8, max_log_scale=bound)
    with torch.no_grad():
        for layer in base.net:
            if hasattr(layer, "weight"):
                layer.weight.fill_(1e3)
        normal = base(torch.full((4, 3), sign * magnitude))
    scale = normal.stddev
    assert not torch.isnan(scale).any()
    assert (scale <= math.exp(bound) * (1 + 1e-6)).all() and \
        (scale >= math.exp(-bound) * (1 - 1e-6)).all()


@pytest.mark.parametrize("family", ["maf", "nsf"])
@pytest.mark.parametrize("magnitude", [1e-30, 1e6, 1e30])
def test_the_flow_never_returns_nan_or_plus_inf(family, magnitude):
    """Raw flows (no input checks): at extreme contexts and targets a density may underflow
    to -inf, but never becomes NaN or +inf."""
    flow = build_flow(FlowConfig(family=family, transforms=3), 2, 3)
    for context in (torch.full((5, 3), magnitude), torch.full((5, 3), -magnitude)):
        with torch.no_grad():
            dist = flow(context)
            for target in (torch.zeros(5, 2), torch.full((5, 2), magnitude)):
                logp = dist.log_prob(target)
                assert not torch.isnan(logp).any() and (logp < math.inf).all(), logp


@examples(25)
@given(distance=st.floats(-MAX_STANDARDIZED, MAX_STANDARDIZED))
def test_times_anywhere_within_the_accepted_range_give_finite_beliefs(estimators, distance):
    estimator = estimators["temporal"]
    loc, scale = estimator.standardizer.context_loc[0], estimator.standardizer.context_scale[0]
    belief = estimator.belief(loc + distance * scale, samples=64)
    draws = belief.sample(8, seed=0)
    assert torch.isfinite(draws).all() and torch.isfinite(belief.log_prob(draws)).all()
    assert torch.isfinite(belief.mean).all() and torch.isfinite(belief.cov).all()


def test_times_beyond_the_accepted_range_are_refused(estimators):
    estimator = estimators["temporal"]
    loc, scale = estimator.standardizer.context_loc[0], estimator.standardizer.context_scale[0]
    with pytest.raises(InputError, match="standard deviations from the training data"):
        estimator.belief(loc + 2 * MAX_STANDARDIZED * scale)


@pytest.mark.parametrize("scale", [1e-30, 1e30, 1e36])
def test_training_on_extreme_magnitudes_gives_finite_beliefs(tmp_path, scale):
    """Standardization inside the model: data in any unit trains and predicts the same."""
    base = simulate(VehicleConfig.bimodal(), 80, seed=2)
    data = TrajectoryDataset(base.times, base.states * scale, base.observations * scale,
                             base.offsets, base.state_names, base.observation_names)
    path = datasets.save(data, tmp_path / "d.h5")
    summary = train_run(tiny_config(path, {"kind": "history"}, "gru"), tmp_path / "run",
                        progress=False)
    assert math.isfinite(summary["final_train_loss"])
    trajectory = data[0]
    belief = load(tmp_path / "run").belief(trajectory.times[:6], trajectory.observations[:6],
                                          samples=64)
    assert torch.isfinite(belief.log_prob(trajectory.states[6:7, :2])).all()
    mean, cov = belief.mean.numpy(), belief.cov.numpy()
    assert np.isfinite(mean).all() and np.isfinite(cov).all()
    assert np.abs(mean).max() < 1e3 * scale  # in the data's own units


def test_data_beyond_float32_is_refused_before_training(tmp_path):
    base = simulate(VehicleConfig.bimodal(), 40, seed=2)
    data = TrajectoryDataset(base.times, base.states * 1e300, base.observations * 1e300,
                             base.offsets, base.state_names, base.observation_names)
    path = datasets.save(data, tmp_path / "d.h5")
    with pytest.raises(datasets.DatasetError, match="beyond float32's range"):
        train_run(tiny_config(path, {"kind": "history"}, "gru"), tmp_path / "run",
                  progress=False)
    assert not (tmp_path / "run").exists()
