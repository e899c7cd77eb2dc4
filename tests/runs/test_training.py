import copy
import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import train_interrupted

from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig
from flowbelief.errors import RunError
from flowbelief.files import read_checkpoint, save_torch
from flowbelief.models.base import InputError
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.optimizer import FlatAdam
from flowbelief.runs.pipeline import evaluate_run, train_run
from flowbelief.runs.training import TrainingError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "bimodal.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 400, seed=11), path)
    return path


def small_config(path, iterations=40, seed=0, **train):
    """A small, fast run: the paper's sizes (GRU(4), MADEs of 4) and optimizer (Adam 1e-3,
    constant), three blocks."""
    train = {"lr": 1e-3, "schedule": "constant", **train}
    return RunConfig(
        data=DataConfig(path=str(path)),
        task=TaskConfig(kind="history"),
        model=ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4),
                        flow=FlowConfig(transforms=3, hidden=(4,))),
        train=TrainConfig(iterations=iterations, batch_size=128, seed=seed, eval_every=10,
                          val_size=500, **train),
    )


def weights(run_dir):
    return read_checkpoint(run_dir / "model.pt")["state_dict"]


def test_train_writes_a_complete_run_and_learns(tmp_path, data_file):
    summary = train_run(small_config(data_file, iterations=150), tmp_path / "run",
                        progress=False)
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"config.toml", "model.pt", "checkpoint.pt", "loss.csv", "metrics.json",
            "standardizer.json"} <= files
    log = np.genfromtxt(tmp_path / "run" / "loss.csv", delimiter=",", names=True)
    # a row every log_every (25) steps and at every validation (eval_every = 10)
    assert len(log) == 18 and np.isfinite(log["val_log_likelihood"]).sum() == 15
    assert log["train_loss"][-1] < log["train_loss"][0] - 1.0
    assert summary["best_val_log_likelihood"] == pytest.approx(
        np.nanmax(log["val_log_likelihood"]))


def test_same_seed_same_model(tmp_path, data_file):
    train_run(small_config(data_file, seed=3), tmp_path / "a", progress=False)
    train_run(small_config(data_file, seed=3), tmp_path / "b", progress=False)
    train_run(small_config(data_file, seed=4), tmp_path / "c", progress=False)
    a, b, c = weights(tmp_path / "a"), weights(tmp_path / "b"), weights(tmp_path / "c")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_interrupted_run_resumes_to_the_same_model(tmp_path, data_file, monkeypatch):

    config = small_config(data_file, iterations=50)
    train_run(config, tmp_path / "straight", progress=False)

    train_interrupted(config, tmp_path / "resumed", 27, monkeypatch)
    assert not (tmp_path / "resumed" / "metrics.json").exists()
    with pytest.raises(RunError, match="--resume"):
        train_run(config, tmp_path / "resumed", progress=False)
    train_run(config, tmp_path / "resumed", resume=True, progress=False)
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "resumed")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "resumed" / "loss.csv").read_text() .count("\n") == \
        (tmp_path / "straight" / "loss.csv").read_text().count("\n")


def test_training_records_cpu_time_apart_from_waiting(tmp_path, data_file, monkeypatch):
    """``train_cpu_time_s`` is the process's CPU time: waiting (here a 50 ms sleep in every
    step, as a stopped or core-starved process waits) counts in the wall-clock
    ``train_time_s`` only."""
    import time

    import flowbelief.runs.pipeline as pipeline

    original = pipeline.fit
    monkeypatch.setattr(pipeline, "fit", lambda *args, **kwargs: original(
        *args, callback=lambda iteration, loss: time.sleep(0.05), **kwargs))
    summary = train_run(small_config(data_file, iterations=10), tmp_path / "r",
                        progress=False)
    assert 0 < summary["train_cpu_time_s"] < summary["train_time_s"] - 0.3


def test_cpu_time_carries_across_a_resume_and_is_unknown_from_older_checkpoints(
        tmp_path, data_file, monkeypatch):
    config = small_config(data_file, iterations=50)
    for name in ("new", "old"):
        train_interrupted(config, tmp_path / name, 27, monkeypatch)
    checkpoint = read_checkpoint(tmp_path / "new" / "checkpoint.pt")
    spent = checkpoint["state"]["cpu_elapsed"]
    assert spent > 0
    del checkpoint["state"]["cpu_elapsed"]  # as a checkpoint written before it was recorded
    save_torch(checkpoint, tmp_path / "old" / "checkpoint.pt")
    resumed = train_run(config, tmp_path / "new", resume=True, progress=False)
    assert resumed["train_cpu_time_s"] > spent
    older = train_run(config, tmp_path / "old", resume=True, progress=False)
    assert older["train_cpu_time_s"] is None and older["train_time_s"] > 0


def test_finished_run_is_not_overwritten(tmp_path, data_file):
    config = small_config(data_file, iterations=10)
    train_run(config, tmp_path / "r", progress=False)
    with pytest.raises(RunError, match="--force"):
        train_run(config, tmp_path / "r", progress=False)
    train_run(config, tmp_path / "r", force=True, progress=False)


def test_nan_loss_stops_cleanly_and_keeps_last_checkpoint(tmp_path, data_file, monkeypatch):
    import flowbelief.runs.training as training

    original = training.training_loss
    calls = {"n": 0}

    def poisoned(model, batch):
        calls["n"] += 1
        loss = original(model, batch)
        return loss * float("nan") if calls["n"] > 25 else loss

    monkeypatch.setattr(training, "training_loss", poisoned)
    with pytest.raises(TrainingError, match="became nan at iteration 26"):
        train_run(small_config(data_file, iterations=40), tmp_path / "nan", progress=False)
    checkpoint = read_checkpoint(tmp_path / "nan" / "checkpoint.pt")
    assert checkpoint["state"]["iteration"] == 20
    assert all(torch.isfinite(v).all() for v in weights(tmp_path / "nan").values()
               if v.is_floating_point())
    calls["n"] = 0
    summary = train_run(small_config(data_file, iterations=40, on_nonfinite="skip"),
                        tmp_path / "skip", progress=False)
    assert summary["skipped_batches"] == 15


def test_evaluate_and_load(tmp_path, data_file):
    train_run(small_config(data_file, iterations=60), tmp_path / "run", progress=False)
    result = evaluate_run(tmp_path / "run", coverage_contexts=200)
    for key in ("n", "log_likelihood_std", "log_likelihood_std_se", "log_likelihood",
                "coverage"):
        assert key in result
    assert set(result["coverage"]) == {"0.68", "0.95", "0.997"}
    assert json.loads((tmp_path / "run" / "evaluation.json").read_text())["n"] == result["n"]
    scale = json.loads((tmp_path / "run" / "standardizer.json").read_text())["target_scale"]
    assert result["log_likelihood_std"] == pytest.approx(
        result["log_likelihood"] + float(np.log(scale).sum()))

    estimator = load(tmp_path / "run")
    traj = datasets.load(data_file)[0]
    belief = estimator.belief(traj.times[:6], traj.observations[:6])
    assert belief.sample(5).shape == (5, 2)
    assert torch.isfinite(belief.log_prob(traj.states[6:7, :2])).all()
    batched = estimator.beliefs([(traj.times[:6], traj.observations[:6]),
                                 (traj.times[:4], traj.observations[:4])])
    assert batched.batch_shape == (2,) and belief.batch_shape == ()
    assert torch.allclose(batched.log_prob(traj.states[6:7, :2])[0],
                          belief.log_prob(traj.states[6:7, :2]), atol=1e-5)
    for times, obs, message in [
        (traj.times[:0], traj.observations[:0], "empty"),
        (traj.times[:5][::-1], traj.observations[:5], "strictly increase"),
        (traj.times[:5], traj.observations[:5, :1], "shape"),
        (traj.times[:5], np.full((5, 2), np.nan), "NaN"),
    ]:
        with pytest.raises(InputError, match=message):
            estimator.belief(times, obs)


def test_temporal_run_scores_kl(tmp_path):
    path = tmp_path / "uni.h5"
    datasets.save(simulate(VehicleConfig(), 600, seed=2), path)
    config = RunConfig(data=DataConfig(path=str(path)), task=TaskConfig(kind="temporal"),
                       model=ModelSpec(conditioner=ConditionerConfig(kind="identity"),
                                       flow=FlowConfig(transforms=3)),
                       train=TrainConfig(iterations=30, batch_size=256, eval_every=10))
    train_run(config, tmp_path / "t", progress=False)
    result = evaluate_run(tmp_path / "t", kl_draws=3, coverage_contexts=100)
    assert {"kl_t13_mean", "kl_t13_std", "kl_noise_floor_mean"} <= set(result)
    belief = load(tmp_path / "t").belief(13.0)
    assert belief.mean.shape == (2,)


def test_load_errors(tmp_path, data_file):
    with pytest.raises(RunError, match="no such run directory"):
        load(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="config.toml is missing"):
        load(tmp_path / "empty")
    train_run(small_config(data_file, iterations=10), tmp_path / "run", progress=False)
    model = tmp_path / "run" / "model.pt"
    model.write_bytes(model.read_bytes()[:200])
    with pytest.raises(RunError, match="model.pt"):
        load(tmp_path / "run")


def _two_nets():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.ReLU(), torch.nn.Linear(5, 2))
    return net, copy.deepcopy(net)


def _steps(net, optimizer, x, n):
    for _ in range(n):
        optimizer.zero_grad()
        net(x).pow(2).mean().backward()
        optimizer.step()


def test_flat_adam_takes_per_parameter_adams_steps():
    flat_net, net = _two_nets()
    flat, plain = FlatAdam(flat_net, 1e-2), torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.randn(64, 3)
    _steps(flat_net, flat, x, 20)
    _steps(net, plain, x, 20)
    for a, b in zip(flat_net.parameters(), net.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        assert a.grad is not None and a.is_contiguous()
    flat.zero_grad(set_to_none=True)  # in place: the gradients stay views of one buffer
    assert all(p.grad is not None and not p.grad.any() for p in flat_net.parameters())


def test_the_loss_log_has_a_row_every_log_every_steps(tmp_path, data_file):
    import csv

    from click.testing import CliRunner

    from flowbelief.cli import main

    config = small_config(data_file, iterations=60)
    config = dataclasses.replace(config, train=dataclasses.replace(
        config.train, eval_every=30, log_every=10, tensorboard=True))
    train_run(config, tmp_path / "run", progress=False)
    rows = list(csv.DictReader((tmp_path / "run" / "loss.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [10, 20, 30, 40, 50, 60]
    assert [r["val_log_likelihood"] != "" for r in rows] == [False, False, True] * 2
    assert all(float(r["it_per_s"]) > 0 and float(r["lr"]) > 0 for r in rows)
    assert all(np.isfinite(float(r["train_loss"])) for r in rows)
    events = list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    result = CliRunner().invoke(main, ["plot-loss", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    missing = CliRunner().invoke(main, ["plot-loss", str(tmp_path / "nothing")])
    assert missing.exit_code == 1 and "no such file" in missing.output
