"""Streaming beliefs equal batch beliefs; bad updates are refused clearly."""

import numpy as np
import pytest
import torch

from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig
from flowbelief.models.base import InputError
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.vehicle.simulator import VehicleConfig, simulate


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("online") / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 200, seed=5), path)
    return path


def run(tmp_path, data, conditioner, flow=FlowConfig(transforms=2), **task):  # noqa: B008
    config = RunConfig(
        data=DataConfig(path=str(data)), task=TaskConfig(**task),
        model=ModelSpec(conditioner=ConditionerConfig(kind=conditioner, d_model=16, heads=2,
                                                      encoder_layers=1, ff=16),
                        flow=flow),
        train=TrainConfig(iterations=5, batch_size=64, eval_every=5))
    directory = tmp_path / f"{conditioner}-{task}-{flow.residual_blocks}"
    train_run(config, directory, progress=False)
    return load(directory)


@pytest.mark.parametrize("conditioner, task", [
    ("gru", {"kind": "history"}),
    ("lstm", {"kind": "filter"}),
    ("transformer", {"kind": "history"}),
    ("lstm", {"kind": "history", "window": 4}),
])
def test_stream_equals_batch(tmp_path, data, conditioner, task):
    estimator = run(tmp_path, data, conditioner, **task)
    stream = estimator.stream()
    assert stream.recurrent == (conditioner != "transformer" and "window" not in task)
    traj = datasets.load(data)[7]
    points = torch.as_tensor(traj.states[:, :2], dtype=torch.float32)
    for k in range(len(traj.times)):
        streamed = stream.update(traj.times[k], traj.observations[k])
        batch = estimator.belief(traj.times[: k + 1], traj.observations[: k + 1])
        assert torch.allclose(streamed.log_prob(points), batch.log_prob(points), atol=1e-5)
    assert len(stream) == len(traj.times)
    stream.reset()
    assert len(stream) == 0
    again = stream.update(traj.times[0], traj.observations[0])
    first = estimator.belief(traj.times[:1], traj.observations[:1])
    assert torch.allclose(again.log_prob(points), first.log_prob(points), atol=1e-5)


def test_windowed_and_bounded_streams_keep_only_what_they_see(tmp_path, data):
    traj = datasets.load(data)[3]
    points = torch.as_tensor(traj.states[:, :2], dtype=torch.float32)
    windowed = run(tmp_path, data, "transformer", kind="history", window=4)
    stream = windowed.stream()
    whole = run(tmp_path, data, "transformer", kind="history")
    bounded = whole.stream(max_history=3)
    for k in range(len(traj.times)):
        streamed = stream.update(traj.times[k], traj.observations[k])
        assert len(stream.times) == min(k + 1, 4)  # memory and cost bounded by the window
        batch = windowed.belief(traj.times[: k + 1], traj.observations[: k + 1])
        assert torch.allclose(streamed.log_prob(points), batch.log_prob(points), atol=1e-5)
        last = bounded.update(traj.times[k], traj.observations[k])
        lo = max(0, k - 2)
        reference = whole.belief(traj.times[lo: k + 1], traj.observations[lo: k + 1])
        assert torch.allclose(last.log_prob(points), reference.log_prob(points), atol=1e-5)
    assert len(stream) == len(traj.times)
    with pytest.raises(InputError, match="max_history"):
        whole.stream(max_history=0)


def test_stream_refuses_bad_updates(tmp_path, data):
    stream = run(tmp_path, data, "rnn", kind="history").stream()
    stream.update(1.0, [0.0, 0.0])
    for t, obs, message in [(1.0, [0, 0], "strictly increase"), (0.5, [0, 0], "increase"),
                            (2.0, [np.nan, 0], "NaN"), (2.0, [0, 0, 0], "2 values"),
                            (np.inf, [0, 0], "infinite")]:
        with pytest.raises(InputError, match=message):
            stream.update(t, obs)
    assert len(stream) == 1  # refused updates leave the history untouched


@pytest.mark.parametrize("residual_blocks", [0, 2])  # zuko's MADE, the published one
def test_export_gives_the_same_numbers(tmp_path, data, residual_blocks):
    from flowbelief.export import SampleProgram, export_estimator

    estimator = run(tmp_path, data, "gru", FlowConfig(transforms=2,
                                                      residual_blocks=residual_blocks),
                    kind="history")
    paths = export_estimator(estimator, tmp_path / "model", max_steps=16)
    log_prob = torch.export.load(paths["log_prob"]).module()
    sample = torch.export.load(paths["sample"]).module()
    context = torch.zeros(3, 16, 3)
    context[:, :7] = torch.randn(3, 7, 3) * 10
    context[:, :7, 2] = torch.arange(7.0)
    lengths = torch.tensor([7, 5, 2])
    points = torch.randn(40, 3, 2) * 20
    with torch.no_grad():
        assert torch.allclose(log_prob(context, lengths, points),
                              estimator.model(context, lengths).log_prob(points), atol=1e-5)
        noise = torch.randn(9, 3, 2)
        assert torch.allclose(sample(context, lengths, noise),
                              SampleProgram(estimator.model)(context, lengths, noise), atol=1e-5)


def test_predict_command(tmp_path, data):
    from click.testing import CliRunner

    from flowbelief.cli import main

    estimator = run(tmp_path, data, "lstm", kind="history")
    traj = datasets.load(data)[2]
    history = tmp_path / "h.csv"
    history.write_text("time,obs_x,obs_y\n" + "".join(
        f"{t},{x},{y}\n" for t, (x, y) in zip(traj.times[:6], traj.observations[:6],
                                               strict=True)))
    runner = CliRunner()
    result = runner.invoke(main, ["predict", str(estimator.run_dir), "--history", str(history),
                                  "--samples", "7", "--out", str(tmp_path / "s.csv"),
                                  "--plot", str(tmp_path / "p.png")])
    assert result.exit_code == 0, result.output
    assert "mean:" in result.output and "HPD region 0.95: area" in result.output
    assert len((tmp_path / "s.csv").read_text().splitlines()) == 8
    assert (tmp_path / "p.png").stat().st_size > 1000
    bad = tmp_path / "bad.csv"
    for text, message in [("time,obs_x\n1,2\n", "3 columns"), ("time,obs_x,obs_y\n", "empty"),
                          ("time,obs_x,obs_y\n1,2,3\n1,2,3\n", "strictly increase"),
                          ("time,obs_x,obs_y\n1,a,3\n", "not a number"),
                          ("time,obs_x,obs_y\n1,nan,3\n", "NaN")]:
        bad.write_text(text)
        result = runner.invoke(main, ["predict", str(estimator.run_dir), "--history", str(bad)])
        assert result.exit_code != 0 and message in result.output, (text, result.output)
        assert "Traceback" not in result.output


@pytest.mark.slow
def test_compiled_stream_gives_the_eager_beliefs(tmp_path, data):
    estimator = run(tmp_path, data, "lstm", kind="history")
    compiled = estimator.stream(samples=50, compile=True)  # compiles here, not later
    eager = estimator.stream(samples=50)
    traj = datasets.load(data)[2]
    points = torch.as_tensor(traj.states[:, :2], dtype=torch.float32)
    for k in range(len(traj.times)):
        fast = compiled.update(traj.times[k], traj.observations[k])
        slow = eager.update(traj.times[k], traj.observations[k])
        assert torch.allclose(fast.log_prob(points), slow.log_prob(points),
                              rtol=1e-5, atol=1e-4)
        assert torch.allclose(fast.log_prob(points[:1]), slow.log_prob(points[:1]),
                              rtol=1e-5, atol=1e-4)
        assert torch.allclose(fast.sample(20, seed=k), slow.sample(20, seed=k), atol=1e-4)
    assert torch.allclose(fast.mean, slow.mean, atol=1e-4)  # Monte-Carlo moments too
    windowed = run(tmp_path, data, "lstm", kind="history", window=4)
    with pytest.raises(InputError, match="compile=True"):
        windowed.stream(compile=True)
