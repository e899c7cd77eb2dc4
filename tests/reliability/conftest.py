"""Fixtures of the reliability suite: tiny trained runs, built once per session."""

import pytest

from flowbelief.config import RunConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def tiny_config(data, task, conditioner, iterations=10, **train):
    return RunConfig.from_dict({
        "data": {"path": str(data)}, "task": task,
        "model": {"conditioner": {"kind": conditioner}, "flow": {"transforms": 2}},
        "train": {"iterations": iterations, "batch_size": 32, "eval_every": 5,
                  "val_size": 100, **train}})


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Small bimodal and unimodal data files."""
    root = tmp_path_factory.mktemp("tiny_data")
    paths = {"bimodal": root / "bimodal.h5", "unimodal": root / "unimodal.h5"}
    datasets.save(simulate(VehicleConfig.bimodal(), 120, seed=5), paths["bimodal"])
    datasets.save(simulate(VehicleConfig(), 120, seed=6), paths["unimodal"])
    return paths


@pytest.fixture(scope="session")
def tiny_runs(tiny_data, tmp_path_factory):
    """Finished run directories: a GRU history flow, a temporal flow, a known-time RNN flow
    (ten iterations each: the tests need their contracts, not their accuracy)."""
    root = tmp_path_factory.mktemp("tiny_runs")
    specs = {"history": (tiny_data["bimodal"], {"kind": "history"}, "gru"),
             "temporal": (tiny_data["unimodal"], {"kind": "temporal"}, "identity"),
             "known": (tiny_data["bimodal"], {"kind": "history", "known_time": True}, "rnn")}
    for name, (data, task, conditioner) in specs.items():
        train_run(tiny_config(data, task, conditioner), root / name, progress=False)
    return {name: root / name for name in specs}


@pytest.fixture(scope="session")
def estimators(tiny_runs):
    return {name: load(path) for name, path in tiny_runs.items()}
