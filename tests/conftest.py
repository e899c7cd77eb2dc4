import os

import numpy as np
import pytest
import torch

from flowbelief.models.flows import FlowConfig, build_flow
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def pytest_configure(config):
    """Under pytest-xdist (``-n N``, the default: see pyproject.toml) each worker computes on
    one thread, and so do the processes its tests start: N workers already fill N cores,
    and more threads than cores make torch's threads several times slower."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(scope="session")
def bimodal_small():
    return simulate(VehicleConfig.bimodal(), 300, seed=3)


@pytest.fixture(scope="session")
def unimodal_small():
    return simulate(VehicleConfig(), 300, seed=4)


def train_interrupted(config, directory, at: int, monkeypatch) -> None:
    """Run ``train_run`` and interrupt it (as Ctrl-C would) after iteration ``at``."""
    import flowbelief.runs.pipeline as pipeline

    original = pipeline.fit

    def interrupted(*args, **kwargs):
        def stop(iteration, loss):
            if iteration == at:
                raise KeyboardInterrupt

        return original(*args, callback=stop, **kwargs)

    monkeypatch.setattr(pipeline, "fit", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipeline.train_run(config, directory, progress=False)
    monkeypatch.setattr(pipeline, "fit", original)


def random_flow(config: FlowConfig, features: int, context: int, seed: int = 0):
    """A float64 flow with every parameter moved off its initialization."""
    torch.manual_seed(seed)
    flow = build_flow(config, features, context).double()
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return flow
