"""The reference run's per-pair scores, kept for the next paired comparison on the same pairs."""

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import build_task
from flowbelief.evaluation import scoring
from flowbelief.runs import pair_scores
from flowbelief.runs.estimator import load
from flowbelief.runs.pair_scores import CACHE_DIR, reference_log_prob
from flowbelief.runs.pipeline import data_part, evaluate_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pair-scores")
    data = root / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=5), data)
    for name, args in [("flow", ["--iterations", "2", "--batch-size", "32",
                                 "--set", "train.eval_every=2"]),
                       ("pf", ["--model", "pf", "--set", "model.options.particles=100"])]:
        result = CliRunner().invoke(main, ["train", "--data", str(data), *args, "--out",
                                           str(root / name), "-q"])
        assert result.exit_code == 0, result.output
    return root


def counting(monkeypatch):
    """Count the reference's scoring passes."""
    calls = []
    original = scoring.target_log_prob

    def count(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(pair_scores, "target_log_prob", count)
    return calls


def against(runs, **kwargs):
    return evaluate_run(runs / "flow", against=runs / "pf", coverage_contexts=20,
                        write=False, **kwargs)["against"]


def test_the_second_comparison_reuses_the_reference_scores(runs, monkeypatch):
    for old in (runs / "pf" / CACHE_DIR).glob("*"):
        old.unlink()
    calls = counting(monkeypatch)
    first = against(runs)
    assert len(calls) == 1 and len(list((runs / "pf" / CACHE_DIR).glob("*.npz"))) == 1
    second = against(runs)
    assert len(calls) == 1  # read back, not recomputed
    assert second == first
    # other pairs (a subset) are other scores: computed and kept beside the first
    subset = against(runs, max_pairs=40)
    assert len(calls) == 2 and subset["n"] == 40
    assert len(list((runs / "pf" / CACHE_DIR).glob("*.npz"))) == 2


def test_the_cached_scores_equal_a_fresh_computation(runs):
    pf = load(runs / "pf")
    data = build_task(data_part(pf.config, "test"), pf.config.task)
    fresh = scoring.target_log_prob(pf.predict, data)
    assert np.array_equal(reference_log_prob(pf, runs / "pf", data), fresh)
    assert np.array_equal(reference_log_prob(pf, runs / "pf", data), fresh)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "foreign"])
def test_a_damaged_or_foreign_cache_file_is_recomputed(runs, monkeypatch, damage):
    expected = against(runs)
    (cache,) = [p for p in (runs / "pf" / CACHE_DIR).glob("*.npz")
                if np.load(p)["log_prob"].shape == (expected["n"],)]
    if damage == "garbage":
        cache.write_bytes(b"not an npz file")
    elif damage == "truncated":
        cache.write_bytes(cache.read_bytes()[:100])
    else:  # another run's file under this name: its key differs
        np.savez(cache, key=np.array("someone else"), log_prob=np.zeros(expected["n"]))
    calls = counting(monkeypatch)
    assert against(runs) == expected
    assert len(calls) == 1
    assert str(np.load(cache)["key"]) == cache.stem  # rewritten with the right scores


def test_a_directory_that_cannot_be_written_costs_only_the_reuse(runs, monkeypatch):
    expected = against(runs)
    for old in (runs / "pf" / CACHE_DIR).glob("*"):
        old.unlink()

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pair_scores.np, "savez", full_disk)
    with pytest.warns(UserWarning, match="not kept for reuse"):
        assert against(runs) == expected
    assert not list((runs / "pf" / CACHE_DIR).glob("*"))  # nothing half-written
