"""Shared data of the classical-filter tests."""

import pytest
import torch

from flowbelief.data.tasks import build_task
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


@pytest.fixture(scope="module")
def bimodal_tiny():
    return simulate(VehicleConfig.bimodal(), 12, seed=5)


def batch_of(dataset, task, n=None):
    """The first ``n`` pairs (default: all) of ``task`` on ``dataset``, as one batch."""
    data = build_task(dataset, task)
    index = None if n is None else torch.arange(min(n, len(data)))
    return data.batch(index)
