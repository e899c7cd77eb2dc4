"""Paired comparisons of two runs on the same pairs, with trajectory-clustered errors."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets
from flowbelief.errors import RunError
from flowbelief.evaluation.metrics import clustered_mean_and_se, mean_and_se
from flowbelief.runs.pipeline import paired_gap
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def test_clustered_se_closed_forms():
    rng = np.random.default_rng(0)
    v = rng.normal(size=50)
    # one value per group: the ordinary standard error
    assert np.allclose(clustered_mean_and_se(v, np.arange(50)), mean_and_se(v))
    # each group's value repeated k times: the standard error of the group means
    groups = np.repeat(np.arange(50), 4)
    mean, se = clustered_mean_and_se(np.repeat(v, 4), groups)
    assert np.isclose(mean, v.mean()) and np.isclose(se, mean_and_se(v)[1])
    assert np.isnan(clustered_mean_and_se(v, np.zeros(50))[1])
    with pytest.raises(ValueError, match="no values"):
        clustered_mean_and_se(np.array([]), np.array([]))
    with pytest.raises(ValueError, match="groups has shape"):
        clustered_mean_and_se(v, np.arange(3))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("paired")
    data = root / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 80, seed=4), data)
    runner = CliRunner()
    for name, args in [("flow", ["--conditioner", "gru", "--iterations", "3",
                                 "--batch-size", "64", "--set", "train.eval_every=3"]),
                       ("pf", ["--model", "pf", "--set", "model.options.particles=200"]),
                       ("filter-pf", ["--model", "pf", "--task", "filter",
                                      "--set", "model.options.particles=200"])]:
        result = runner.invoke(main, ["train", "--data", str(data), *args, "--out",
                                      str(root / name), "-q"])
        assert result.exit_code == 0, result.output
    return root


def test_evaluate_against_gives_the_paired_difference(runs):
    result = CliRunner().invoke(main, ["evaluate", str(runs / "flow"), "--against",
                                       str(runs / "pf"), "--json", "--coverage-contexts",
                                       "50"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    paired = out["against"]
    assert paired["model"] == "pf" and paired["n"] == out["n"]
    # the mean difference is the difference of the means over the same pairs
    assert np.isclose(paired["difference"], out["log_likelihood"] - paired["log_likelihood"],
                      atol=1e-6)
    assert 0 < paired["difference_se"] < abs(paired["difference"]) + 10
    table = CliRunner().invoke(main, ["evaluate", str(runs / "flow"), "--against",
                                      str(runs / "pf"), "--coverage-contexts", "50"])
    assert table.exit_code == 0 and "paired difference" in table.output


def test_evaluate_against_another_task_is_refused(runs):
    result = CliRunner().invoke(main, ["evaluate", str(runs / "flow"), "--against",
                                       str(runs / "filter-pf"), "--coverage-contexts", "50"])
    assert result.exit_code != 0
    assert "another task" in result.output and "task.kind = 'filter'" in result.output


def test_paired_gap_matches_pairs_by_target_row(tmp_path):
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"
    np.savez(a, target_index=np.array([5, 1, 9, 7]), trajectory=np.array([0, 0, 1, 2]),
             log_prob=np.array([1.0, 2.0, 3.0, 4.0]))
    np.savez(b, target_index=np.array([1, 5, 7, 8]), trajectory=np.array([0, 0, 2, 3]),
             log_prob=np.array([0.5, 0.0, 1.0, 9.0]))
    gap = paired_gap(a, b)  # common rows 1, 5, 7: differences 1.5, 1.0, 3.0
    assert gap["n"] == 3 and np.isclose(gap["difference"], 5.5 / 3)
    assert np.isclose(gap["difference_se"],
                      clustered_mean_and_se(np.array([1.5, 1.0, 3.0]), np.array([0, 0, 2]))[1])
    np.savez(c, target_index=np.array([100]), trajectory=np.array([0]),
             log_prob=np.array([0.0]))
    with pytest.raises(RunError, match="share no scored pair"):
        paired_gap(a, c)
