"""Data-parallel training: 2 processes (gloo, CPU) train the model 1 process trains."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import train_interrupted

from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig, save_config
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig
from flowbelief.files import read_checkpoint
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs import distributed
from flowbelief.runs.pipeline import train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

SRC = Path(__file__).resolve().parents[2] / "src"


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "bimodal.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 200, seed=11), path)
    return path


def config_for(path, iterations=30, batch_size=63, **data):
    # an odd batch: the ranks' shares differ in size (32 and 31)
    return RunConfig(
        data=DataConfig(path=str(path), **data),
        task=TaskConfig(kind="history"),
        model=ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=8),
                        flow=FlowConfig(transforms=2, hidden=(16,))),
        train=TrainConfig(iterations=iterations, batch_size=batch_size, eval_every=10,
                          val_size=200, seed=5),
    )


def torchrun(config, run_dir, *extra, processes=2):
    """``torchrun --standalone --nproc-per-node N -m flowbelief train`` on this checkout."""
    config_file = run_dir.parent / f"{run_dir.name}.toml"
    save_config(config, config_file)
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1"}
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={processes}", "-m", "flowbelief", "train", "--config",
               str(config_file), "--out", str(run_dir), "--quiet", *extra]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def assert_same_model(a, b, atol=1e-5):
    wa = read_checkpoint(a / "model.pt")["state_dict"]
    wb = read_checkpoint(b / "model.pt")["state_dict"]
    assert wa.keys() == wb.keys()
    for key in wa:
        assert torch.allclose(wa[key], wb[key], atol=atol, rtol=1e-4), key


def test_single_process_context():
    ctx = distributed.context("cpu")
    assert (ctx.rank, ctx.world_size, ctx.main, ctx.distributed) == (0, 1, True, False)
    index = torch.arange(7)
    assert torch.equal(ctx.shard(index), index)
    two = distributed.Context(rank=1, world_size=2)
    assert two.shard(index).tolist() == [1, 3, 5]


@pytest.mark.slow
def test_two_processes_train_the_one_process_model(tmp_path, data_file):
    config = config_for(data_file)
    one = train_run(config, tmp_path / "one", progress=False)
    result = torchrun(config, tmp_path / "two")
    assert result.stdout.count("wrote") == 1  # rank 0 alone reports
    assert_same_model(tmp_path / "one", tmp_path / "two")
    two = read_checkpoint(tmp_path / "two" / "checkpoint.pt")["state"]
    log_one = read_checkpoint(tmp_path / "one" / "checkpoint.pt")["state"]["rows"]
    for a, b in zip(log_one, two["rows"], strict=True):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-5)
        if a["val_log_likelihood"] is None:  # a row between validations
            assert b["val_log_likelihood"] is None
        else:
            assert a["val_log_likelihood"] == pytest.approx(b["val_log_likelihood"], rel=1e-5)
    assert one["iterations"] == two["iteration"] == 30
    assert not list((tmp_path / "two").glob(".*.tmp*"))  # no stray temporary files


@pytest.mark.slow
def test_a_run_interrupted_on_one_process_resumes_on_two(tmp_path, data_file, monkeypatch):

    # streamed from the file: 4 blocks of 50 trajectories, 2 cached, windows sliding
    config = config_for(data_file, iterations=30, streaming=True, block_trajectories=50,
                        cache_blocks=2, round_iterations=4)
    train_run(config, tmp_path / "straight", progress=False)
    train_interrupted(config, tmp_path / "resumed", 17, monkeypatch)
    assert read_checkpoint(tmp_path / "resumed" / "checkpoint.pt")["state"]["iteration"] == 10
    torchrun(config, tmp_path / "resumed", "--resume")
    assert_same_model(tmp_path / "straight", tmp_path / "resumed")
    assert (tmp_path / "resumed" / "metrics.json").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_trains_like_cpu(tmp_path, data_file):
    import dataclasses

    config = config_for(data_file, iterations=10)
    train_run(config, tmp_path / "cpu", progress=False)
    cuda = dataclasses.replace(config, train=dataclasses.replace(config.train, device="cuda"))
    summary = train_run(cuda, tmp_path / "cuda", progress=False)
    assert summary["iterations"] == 10 and np.isfinite(summary["best_val_log_likelihood"])
    # the same batches (drawn on the CPU); kernels differ, so only roughly the same weights
    assert_same_model(tmp_path / "cpu", tmp_path / "cuda", atol=1e-2)
