"""A streamed belief equals the batch belief over the same history, for every conditioner:
500 irregular steps with missing observations, to 1e-5 nats (float32)."""

import numpy as np
import pytest
import torch

from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig
from flowbelief.models import native
from flowbelief.models.conditioners import CONDITIONERS, ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

STEPS = 500
CHECKED = (0, 1, 2, 37, 38, 120, 250, 376, STEPS - 1)  # some fall on missing observations


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("exact") / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 200, seed=3), path)
    return path


def _estimator(directory, data, conditioner, encoder="none", **task):
    config = RunConfig(
        data=DataConfig(path=str(data)), task=TaskConfig(**task),
        model=ModelSpec(conditioner=ConditionerConfig(kind=conditioner, d_model=16, heads=2,
                                                      encoder_layers=1, decoder_layers=1,
                                                      ff=16, step_encoder=encoder,
                                                      ring_size=3 if encoder == "ring" else 0),
                        flow=FlowConfig(transforms=2)),
        train=TrainConfig(iterations=20, batch_size=64, eval_every=20))
    train_run(config, directory, progress=False)
    return load(directory)


def _track(data, steps=STEPS, seed=0):
    """``(times [T], observations [T, 2], missing [T])``: irregular times (0.05 to 1.5 s
    apart), a random walk from a real first observation, about 15 % missing."""
    rng = np.random.default_rng(seed)
    start = datasets.load(data)[0].observations[0]
    times = 0.3 + np.cumsum(rng.uniform(0.05, 1.5, steps))
    observations = start + np.cumsum(rng.normal(0.0, 0.8, (steps, 2)), 0)
    missing = rng.random(steps) < 0.15
    missing[:2] = False
    missing[[k for k in (38, 376) if k < steps]] = True
    return times, observations, missing


@pytest.mark.parametrize(("conditioner", "encoder"),
                         [(kind, "none") for kind in CONDITIONERS] + [("gru", "mlp"),
                                                                      ("lstm", "mlp"),
                                                                      ("rnn", "ring")])
def test_streamed_belief_is_the_batch_belief(tmp_path, data, conditioner, encoder):
    estimator = _estimator(tmp_path / conditioner, data, conditioner, encoder, kind="history")
    times, observations, missing = _track(data)
    stream = estimator.stream(samples=256)
    # recurrent nets step on the kernels that run whole histories (where they are built);
    # a step encoder's matrix product of one step rounds otherwise than a whole history's
    exact = (not stream.recurrent or native.available()) and encoder == "none"
    rng = np.random.default_rng(1)
    for k in range(STEPS):
        streamed = stream.update(times[k], None if missing[k] else observations[k])
        if k not in CHECKED:
            continue
        seen = ~missing[: k + 1]
        batch = estimator.belief(times[: k + 1][seen], observations[: k + 1][seen],
                                 samples=stream.samples)
        last = observations[: k + 1][seen][-1]
        points = torch.as_tensor(last + rng.normal(0.0, 2.0, (8, 2)), dtype=torch.float32)
        streamed_logp, batch_logp = streamed.log_prob(points), batch.log_prob(points)
        difference = (streamed_logp - batch_logp).abs().max()
        assert difference <= 1e-5, f"step {k}: {float(difference):.2e} nats apart"
        if exact:  # the same arithmetic both ways: the same numbers, not just close ones
            assert torch.equal(streamed_logp, batch_logp), f"step {k}: {difference:.2e}"
        assert torch.allclose(streamed.mean, batch.mean, rtol=0, atol=1e-5), f"step {k}"
    assert len(stream) == int((~missing).sum())


def test_a_restored_stream_stays_exact(tmp_path, data):
    """A recurrent stream saved half-way and restored goes on with the batch's numbers."""
    estimator = _estimator(tmp_path / "gru", data, "gru", kind="history")
    times, observations, missing = _track(data, steps=120, seed=2)
    stream = estimator.stream()
    for k in range(60):
        stream.update(times[k], None if missing[k] else observations[k])
    restored = estimator.stream()
    restored.load_state_dict(stream.state_dict())
    for k in range(60, 120):
        belief = restored.update(times[k], None if missing[k] else observations[k])
    seen = ~missing
    batch = estimator.belief(times[seen], observations[seen])
    points = torch.as_tensor(observations[seen][-1] + np.zeros((1, 2)), dtype=torch.float32)
    assert (belief.log_prob(points) - batch.log_prob(points)).abs().max() <= 1e-5
