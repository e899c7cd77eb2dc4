import numpy as np
import pytest
import torch

from flowbelief.datasets import DatasetError
from flowbelief.tasks import TaskConfig, build_task, slow_pairs

CONFIGS = [
    TaskConfig(kind="temporal"),
    TaskConfig(kind="history"),
    TaskConfig(kind="history", window=5),
    TaskConfig(kind="history", known_time=True),
    TaskConfig(kind="filter"),
    TaskConfig(kind="filter", window=3, min_history=2),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.kind}-{c.window}-{c.known_time}")
def test_task_matches_slow_reference(bimodal_small, config):
    data = build_task(bimodal_small, config)
    reference = slow_pairs(bimodal_small, config)
    assert len(data) == len(reference)
    batch = data.batch()
    for p in np.random.default_rng(0).choice(len(data), 200, replace=False):
        ctx, target, query = reference[p]
        length = int(batch.lengths[p])
        assert length == len(ctx)
        assert torch.allclose(batch.context[p, :length].double(), torch.tensor(ctx), atol=1e-4)
        assert torch.all(batch.context[p, length:] == 0)
        assert torch.allclose(batch.target[p].double(), torch.tensor(target), atol=1e-4)
        if query is not None:
            assert float(batch.query[p, 0]) == pytest.approx(query[0], abs=1e-5)


def test_history_definition(bimodal_small):
    data = build_task(bimodal_small, TaskConfig(kind="history"))
    lengths = bimodal_small.lengths
    assert len(data) == np.maximum(lengths - 5, 0).sum()
    assert int(data.lengths.min()) == 5
    # the target is never in its own context: its time is later than every context time
    batch = data.batch(torch.arange(50))
    last = batch.context[torch.arange(50), batch.lengths - 1, 2]
    assert torch.all(torch.as_tensor(data.target_time[:50], dtype=torch.float32) > last)


def test_temporal_drops_point_masses(unimodal_small):
    data = build_task(unimodal_small, TaskConfig(kind="temporal"))
    assert data.target_time.min() >= 0.25
    assert data.feature_dim == 1 and int(data.lengths.max()) == 1


def test_standardizer_published_convention(bimodal_small):
    data = build_task(bimodal_small, TaskConfig(kind="history"))
    s = data.fit_standardizer(bimodal_small)
    obs = bimodal_small.observations
    assert np.allclose(s.target_loc, obs.mean(0)) and np.allclose(s.target_scale, obs.std(0))
    assert np.allclose(s.context_loc, [*obs.mean(0), 0.0])
    assert np.allclose(s.context_scale, [*obs.std(0), 1.0])


def test_no_pairs_is_a_clear_error(bimodal_small):
    with pytest.raises(DatasetError, match="yields no"):
        build_task(bimodal_small.subset([0]), TaskConfig(kind="history", min_history=1000))


def test_missing_target_column(bimodal_small):
    with pytest.raises(DatasetError, match="not in this dataset"):
        build_task(bimodal_small, TaskConfig(target=("z",)))


@pytest.mark.parametrize("bad", [{"kind": "forecast"}, {"window": 0}, {"min_history": 0},
                                 {"kind": "filter", "known_time": True}])
def test_bad_task_options(bad):
    with pytest.raises(ValueError):
        TaskConfig(**bad)
