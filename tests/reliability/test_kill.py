"""kill -9 during `flowbelief train`: the run directory stays usable, `--resume` continues,
and the final model equals an uninterrupted run with the same seed."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from flowbelief.data import hdf5 as datasets
from flowbelief.files import read_checkpoint
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

ARGS = ["--task", "history", "--conditioner", "gru", "--iterations", "400", "--batch-size",
        "64", "--seed", "3", "--set", "train.eval_every=20", "--set", "model.flow.transforms=2",
        "-q"]


def train(data, out, *extra):
    return [sys.executable, "-m", "flowbelief", "train", "--data", str(data), "--out", str(out),
            *ARGS, *extra]


@pytest.mark.slow
@pytest.mark.parametrize("checkpoints_before_kill", [1, 4])
def test_kill_9_then_resume_equals_uninterrupted(tmp_path, checkpoints_before_kill):
    data = tmp_path / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 200, seed=1), data)
    subprocess.run(train(data, tmp_path / "straight"), check=True, capture_output=True)

    run = tmp_path / "killed"
    process = subprocess.Popen(train(data, run), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:
        log = run / "loss.csv"
        if log.exists() and log.read_text().count("\n") > checkpoints_before_kill:
            break
        time.sleep(0.01)
    killed = process.poll() is None
    if killed:
        os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert killed, "training finished before it could be killed; make the run longer"
    assert not (run / "metrics.json").exists()
    # whatever moment the kill hit, the files on disk are whole
    checkpoint = read_checkpoint(run / "checkpoint.pt")
    assert 0 < checkpoint["state"]["iteration"] < 400
    read_checkpoint(run / "model.pt")
    # a kill between creating and renaming a file leaves only a hidden temporary, never a
    # half-written file under an output's name
    for leftover in run.iterdir():
        if ".tmp" in leftover.name:
            assert leftover.name.startswith("."), leftover.name
    again = subprocess.run(train(data, run), capture_output=True, text=True)
    assert again.returncode != 0 and "--resume" in again.stderr
    subprocess.run(train(data, run, "--resume"), check=True, capture_output=True)
    a = read_checkpoint(tmp_path / "straight" / "model.pt")["state_dict"]
    b = read_checkpoint(run / "model.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
