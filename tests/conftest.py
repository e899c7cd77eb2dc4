import numpy as np
import pytest
import torch

from flowbelief.dynamics import VehicleConfig, simulate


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
