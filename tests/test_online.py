"""Streaming beliefs equal batch beliefs; bad updates are refused clearly."""

import json
import re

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
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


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
    lines = []
    paths = export_estimator(estimator, tmp_path / "model", max_steps=16, progress=lines.append)
    assert lines == ["tracing log_prob with torch.export ...",
                     "tracing sample with torch.export ..."]
    described = json.loads(paths["description"].read_text())
    assert described["context"]["columns"] == [*estimator.observation_names,
                                               estimator.time_name]
    assert described["context"]["max_steps"] == 16 and described["target"]["dim"] == 2
    assert described["target"]["columns"] == list(estimator.task.target)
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
    assert "belief over x, y: the next kept point" in result.output
    assert re.search(r"^  x  -?[\d.e+-]+ m$", result.output, re.M), result.output
    assert "area" in result.output and "m^2" in result.output
    lines = (tmp_path / "s.csv").read_text().splitlines()
    assert len(lines) == 8 and lines[0] == "x,y"
    assert all(len(v) <= 16 and "e+" not in v for v in lines[1].split(","))  # %.9g, not %.18e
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


# --- many tracks ---------------------------------------------------------------------------
def _state_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, list) and x and isinstance(x[0], torch.Tensor):
            assert all(torch.equal(u, v) for u, v in zip(x, y, strict=True)), key
        elif isinstance(x, torch.Tensor):
            assert torch.equal(x, y) or (torch.isnan(x).any() and torch.allclose(
                x.nan_to_num(-1), y.nan_to_num(-1))), key
        else:
            assert x == y, key


@pytest.mark.parametrize("conditioner, task", [
    ("gru", {"kind": "history"}),
    ("lstm", {"kind": "history", "known_time": True}),
    ("transformer", {"kind": "history"}),
])
def test_many_tracks_in_one_call_equal_separate_filters(tmp_path, data, conditioner, task):
    estimator = run(tmp_path, data, conditioner, **task)
    trajectories = datasets.load(data)
    names = ["a", "b", 7]
    many = estimator.stream(tracks=names)
    alone = {name: estimator.stream() for name in names}
    points = torch.as_tensor(trajectories[0].states[:4, :2], dtype=torch.float32)
    steps = {name: 0 for name in names}
    # ragged: a different subset of the tracks updates at each call
    for subset in (["a", "b", 7], ["b"], [7, "a"], ["a", "b", 7], ["b", 7]):
        times, obs, at = [], [], []
        for name in subset:
            traj = trajectories[names.index(name) + 1]
            k = steps[name]
            times.append(traj.times[k])
            obs.append(traj.observations[k])
            at.append(traj.times[k] + 0.7)
            steps[name] += 1
        extra = {"at": at} if task.get("known_time") else {}
        belief = many.update(times, np.stack(obs), track=subset, **extra)
        assert belief.batch_shape == (len(subset),)
        for i, name in enumerate(subset):
            one = alone[name].update(times[i], obs[i],
                                     **({"at": at[i]} if extra else {}))
            assert torch.allclose(belief[i].log_prob(points), one.log_prob(points), atol=1e-5)
    assert many.count() == [steps[n] for n in names]
    assert many.count("b") == steps["b"] == len(alone["b"])


@pytest.mark.parametrize("conditioner", ["gru", "transformer"])
def test_missing_observations_keep_the_history(tmp_path, data, conditioner):
    estimator = run(tmp_path, data, conditioner, kind="history")
    traj = datasets.load(data)[4]
    points = torch.as_tensor(traj.states[:5, :2], dtype=torch.float32)
    stream = estimator.stream(tracks=2)
    with pytest.raises(InputError, match="track 0 has no observation yet"):
        stream.update(0.1, None, track=0)
    stream.update([traj.times[0]] * 2, np.stack([traj.observations[0]] * 2))
    before = stream.belief(track=1).log_prob(points)
    later = traj.times[0]
    for missing in (None, [np.nan, np.nan], np.ma.masked_all(2)):
        later += 0.05
        belief = stream.update(later, missing, track=1)
        assert torch.allclose(belief.log_prob(points), before, atol=1e-6)
    assert stream.count(1) == 1
    with pytest.raises(InputError, match="strictly increase"):  # the clock moved on
        stream.update(later - 0.01, traj.observations[1], track=1)
    # a masked row in a batch: that track keeps its history, the other one is updated
    z = np.ma.array(np.stack([traj.observations[1], traj.observations[1]]),
                    mask=[[False, False], [True, True]])
    both = stream.update(later + 0.05, z)
    assert torch.allclose(both[1].log_prob(points), before, atol=1e-6)
    assert stream.count() == [2, 1]
    with pytest.raises(InputError, match="partly NaN"):
        stream.update(later + 0.1, [np.nan, 1.0], track=1)


def test_predict_is_the_known_time_belief(tmp_path, data):
    estimator = run(tmp_path, data, "lstm", kind="history", known_time=True)
    traj = datasets.load(data)[5]
    points = torch.as_tensor(traj.states[:5, :2], dtype=torch.float32)
    stream = estimator.stream()
    for k in range(4):
        stream.update(traj.times[k], traj.observations[k], at=traj.times[k] + 0.5)
    for dt in (0.3, 1.5):
        predicted = stream.predict(traj.times[3] + dt)
        batch = estimator.belief(traj.times[:4], traj.observations[:4], at=traj.times[3] + dt)
        assert torch.allclose(predicted.log_prob(points), batch.log_prob(points), atol=1e-5)
    with pytest.raises(InputError, match="later than its last observation"):
        stream.predict(traj.times[3])
    assert len(stream) == 4  # predict changes nothing
    other = run(tmp_path, data, "gru", kind="filter").stream()
    other.update(0.0, [0.0, 0.0])
    with pytest.raises(InputError, match="predict\\(t\\) needs a model trained with a target "
                                         "time.*current state.*belief\\(\\)"):
        other.predict(1.0)
    assert other.belief().batch_shape == ()


@pytest.mark.parametrize("conditioner", ["lstm", "transformer"])
def test_state_dict_restarts_without_replaying(tmp_path, data, conditioner):
    estimator = run(tmp_path, data, conditioner, kind="history")
    traj = datasets.load(data)[6]
    points = torch.as_tensor(traj.states[:5, :2], dtype=torch.float32)
    stream = estimator.stream(tracks=["x", "y"])
    for k in range(3):
        stream.update(traj.times[k], np.stack([traj.observations[k]] * 2))
    path = tmp_path / "stream.pt"
    torch.save(stream.state_dict(), path)
    restarted = estimator.stream(tracks=1)  # any tracks: the state replaces them
    restarted.load_state_dict(torch.load(path, weights_only=True))
    assert restarted.tracks == ["x", "y"]
    for k in range(3, 6):
        a = stream.update(traj.times[k], traj.observations[k], track="y")
        b = restarted.update(traj.times[k], traj.observations[k], track="y")
        assert torch.allclose(a.log_prob(points), b.log_prob(points), atol=1e-6)
    _state_equal(stream.state_dict(), restarted.state_dict())
    foreign = run(tmp_path, data, "gru", kind="history").stream()
    with pytest.raises(InputError, match="another model"):
        foreign.load_state_dict(stream.state_dict())
    with pytest.raises(InputError, match="not a streaming filter's state"):
        restarted.load_state_dict({"hidden": []})


def test_reset_one_track_and_bad_input_leave_every_track_untouched(tmp_path, data):
    estimator = run(tmp_path, data, "gru", kind="history")
    traj = datasets.load(data)[8]
    stream = estimator.stream(tracks=3)
    stream.update(traj.times[0], np.stack([traj.observations[0]] * 3))
    stream.update(traj.times[1], np.stack([traj.observations[1]] * 2), track=[0, 2])
    saved = stream.state_dict()
    later = traj.times[2]
    bad_calls = [
        (dict(t=later, z=traj.observations[2], track="nope"), "unknown track 'nope'"),
        (dict(t=[later, traj.times[1]], z=np.stack([traj.observations[2]] * 2), track=[1, 2]),
         "track 2: times must strictly increase"),  # track 1 alone would be fine
        (dict(t=later, z=np.zeros((2, 3)), track=[0, 1]), "2 tracks take shape \\(2, 2\\)"),
        (dict(t=[later] * 2, z=np.zeros((2, 2)), track=[0, 0]), "named twice"),
        (dict(t=later, z=np.array([[0.0, 0.0], [1e9 * 1e9, 0.0]]), track=[0, 1]),
         "standard deviations"),
        (dict(t=[later, np.nan], z=np.zeros((2, 2)), track=[0, 1]), "NaN"),
    ]
    for kwargs, message in bad_calls:
        with pytest.raises(InputError, match=message):
            stream.update(**kwargs)
        _state_equal(stream.state_dict(), saved)
    stream.reset(1)
    assert stream.count() == [2, 0, 2]
    with pytest.raises(InputError, match="unknown track 5"):
        stream.reset(5)
    with pytest.raises(TypeError, match="count\\(track\\)"):
        len(stream)
    stream.add_tracks(["new"])
    assert stream.count("new") == 0
    with pytest.raises(InputError, match="unique"):
        stream.add_tracks([0])


def test_streaming_on_a_device_follows_the_model(tmp_path, data):
    """The device path end to end on the CPU's meta device: every tensor the filter and its
    beliefs make lives where the model does (values aside: meta tensors have none)."""
    estimator = run(tmp_path, data, "lstm", kind="history")
    on_meta = load(estimator.run_dir, device="meta")
    assert on_meta.device.type == "meta"
    assert next(on_meta.model.parameters()).device.type == "meta"
    stream = on_meta.stream(tracks=2)
    belief = stream.update(0.5, np.zeros((2, 2)))
    assert belief.device.type == "meta" and belief.sample(3).device.type == "meta"
    assert belief.log_prob(torch.zeros(4, 1, 2)).shape == (4, 2)
    single = on_meta.belief(np.array([0.0, 0.5]), np.zeros((2, 2)))
    assert single.device.type == "meta" and single.sample(2).shape == (2, 2)
    with pytest.raises(Exception, match="no CUDA|unknown device"):
        load(estimator.run_dir, device="cuda:7" if not torch.cuda.is_available() else "gpu")


def test_the_streaming_filter_does_not_import_the_run_loader():
    """``runs.estimator`` builds streaming filters (``TrainedEstimator.stream``); ``online`` reads a
    loaded run through its ``Run`` protocol and the contract, so the two do not loop."""
    import ast
    import inspect

    from flowbelief import online

    tree = ast.parse(inspect.getsource(online))
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not {m for m in imported if m and m.startswith("flowbelief.runs")}
