"""Property-based tests of the public Python API: whatever a user passes, the answer is a
correct result or an error of flowbelief's own classes that names the problem; never an
error from inside numpy or torch, never a hang."""

import dataclasses
import re

import numpy as np
import pytest
import torch
from hypothesis import event, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flowbelief.config import ConfigError, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

from .helpers import RELIABLE, any_arrays, examples, histories, junk, numbers, time_limit

HISTORY_WORDS = r"times|observations|history|context|standard deviations|float32|observation"


def well_formed(times, observations, limit=1e4):
    return (len(times) >= 1 and observations.shape == (len(times), 2)
            and np.all(np.diff(times) > 0) and np.isfinite(observations).all()
            and np.abs(observations).max() <= limit and np.abs(times).max() <= limit)


def assert_usable(belief):
    """A belief whose samples, their densities and the moments are finite."""
    draws = belief.sample(4, seed=0)
    assert torch.isfinite(draws).all()
    assert torch.isfinite(belief.log_prob(draws)).all()
    assert torch.isfinite(belief.mean).all() and torch.isfinite(belief.cov).all()


@RELIABLE
@given(history=histories())
def test_history_beliefs_are_finite_or_refused_with_a_reason(estimators, history):
    times, observations = history
    with time_limit(20):
        try:
            belief = estimators["history"].belief(times, observations, samples=64)
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert not well_formed(times, observations), error
            assert re.search(HISTORY_WORDS, str(error)), error
            return
    assert_usable(belief)


@RELIABLE
@given(times=st.one_of(any_arrays(), junk), observations=st.one_of(any_arrays(), junk))
def test_any_dtype_or_shape_is_refused_cleanly(estimators, times, observations):
    with time_limit(20):
        try:
            belief = estimators["history"].belief(times, observations, samples=64)
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert re.search(HISTORY_WORDS + "|empty|numbers", str(error)), error
            return
    assert_usable(belief)


@RELIABLE
@given(t=st.one_of(numbers, junk, any_arrays(max_dims=1)))
def test_temporal_beliefs_at_any_time(estimators, t):
    with time_limit(20):
        try:
            belief = estimators["temporal"].belief(t, samples=64)
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert re.search(r"time|context|standard deviations|float32|number", str(error))
            return
    assert_usable(belief)


@RELIABLE
@given(at=st.one_of(numbers, junk))
def test_known_time_models_check_at(estimators, at):
    trajectory = datasets.load(estimators["known"].config.data.path)[0]
    times, observations = trajectory.times[:6], trajectory.observations[:6]
    with time_limit(20):
        try:
            belief = estimators["known"].belief(times, observations, at=at, samples=64)
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert re.search(r"\bat\b|query|target time", str(error)), error
            return
    assert_usable(belief)


@RELIABLE
@given(many=st.one_of(st.lists(histories(max_length=5), max_size=4), junk),
       at=st.one_of(st.none(), st.lists(numbers, max_size=4)))
def test_batched_beliefs_name_the_bad_history(estimators, many, at):
    with time_limit(20):
        try:
            belief = estimators["history"].beliefs(many, at=at, samples=64)
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert re.search(HISTORY_WORDS + r"|histories|history \d|\bat\b", str(error)), error
            return
    assert at is None and belief.batch_size == len(many)
    assert_usable(belief)


@pytest.fixture(scope="module")
def belief(estimators):
    trajectory = datasets.load(estimators["history"].config.data.path)[3]
    return estimators["history"].beliefs(
        [(trajectory.times[:5], trajectory.observations[:5]),
         (trajectory.times[:2], trajectory.observations[:2])], samples=256)


@examples(60)
@given(method=st.sampled_from(["sample", "log_prob", "hpd_threshold", "hpd_contains", "grid",
                               "bounds", "hpd_area"]),
       first=st.one_of(junk, st.integers(-3, 40), any_arrays(max_side=3), numbers),
       second=st.one_of(junk, st.tuples(numbers, numbers), st.floats(0.01, 0.99)),
       third=st.one_of(st.none(), st.integers(-2, 8), junk))
def test_belief_methods_check_their_arguments(belief, method, first, second, third):
    calls = {
        "sample": lambda: belief.sample(first, seed=third if third is not None else 0),
        "log_prob": lambda: belief.log_prob(first),
        "hpd_threshold": lambda: belief.hpd_threshold(first),
        "hpd_contains": lambda: belief.hpd_contains(first, second),
        "grid": lambda: belief.grid(first, second, n=third if third is not None else 5),
        "bounds": lambda: belief.bounds(first),
        "hpd_area": lambda: belief.hpd_area(second, (0.0, 1.0), (0.0, 1.0),
                                            n=third if third is not None else 5),
    }
    with time_limit(20):
        try:
            out = calls[method]()
        except InputError as error:
            event(f"refused: {type(error).__name__}")
            assert str(error)
            return
    values = out[2] if method == "grid" else out
    if isinstance(values, torch.Tensor | np.ndarray):
        assert not np.isnan(np.asarray(values, dtype=float)).any()


@RELIABLE
@given(updates=st.lists(st.tuples(st.one_of(st.floats(0, 20), numbers, junk),
                                  st.one_of(hnp.arrays(np.float64, 2,
                                                       elements=st.floats(-60, 60)),
                                            any_arrays(max_side=3), junk)),
                        min_size=1, max_size=6))
def test_a_refused_stream_update_changes_nothing(estimators, updates):
    estimator = estimators["history"]
    stream = estimator.stream(samples=64)
    accepted = []
    with time_limit(30):
        for t, observation in updates:
            try:
                latest = stream.update(t, observation)
            except InputError as error:
                event(f"refused: {type(error).__name__}")
                assert str(error) and len(stream) == len(accepted)
                continue
            accepted.append((float(t), np.asarray(observation, dtype=float)))
    if accepted:
        times = np.array([a for a, _ in accepted])
        observations = np.stack([b for _, b in accepted])
        batch = estimator.belief(times, observations, samples=64)
        point = batch.sample(3, seed=1)
        assert torch.allclose(latest.log_prob(point), batch.log_prob(point), atol=1e-3)


# --- datasets, simulation, configuration ----------------------------------------------------
@RELIABLE
@given(times=st.one_of(any_arrays(2), junk), states=st.one_of(any_arrays(2), junk),
       observations=st.one_of(any_arrays(2), junk), offsets=st.one_of(any_arrays(1), junk))
def test_datasets_refuse_malformed_arrays(times, states, observations, offsets):
    try:
        dataset = TrajectoryDataset(times, states, observations, offsets)
    except DatasetError as error:
        event(f"refused: {type(error).__name__}")
        assert re.search(r"times|states|observations|offsets", str(error)), error
        return
    assert dataset.num_points == dataset.times.shape[0]


@st.composite
def ragged_datasets(draw):
    """Valid datasets with empty and one-point trajectories and extreme magnitudes."""
    lengths = draw(st.lists(st.integers(0, 4), min_size=1, max_size=6))
    n = sum(lengths)
    scale = draw(st.sampled_from([1e-30, 1.0, 1e30]))
    times = np.concatenate([np.cumsum(draw(hnp.arrays(np.float64, k, elements=st.floats(
        0.1, 1.0)))) for k in lengths]) if n else np.zeros(0)
    values = hnp.arrays(np.float64, (n, 2), elements=st.floats(-100, 100))
    return TrajectoryDataset(times, draw(values) * scale, draw(values) * scale,
                             np.concatenate([[0], np.cumsum(lengths)]),
                             state_names=("x", "y"), observation_names=("obs_x", "obs_y"),
                             metadata={"note": draw(st.text(max_size=8))})


@RELIABLE
@given(dataset=ragged_datasets())
def test_any_valid_dataset_survives_a_file_round_trip(tmp_path_factory, dataset):
    path = tmp_path_factory.mktemp("roundtrip") / "d.h5"
    back = datasets.load(datasets.save(dataset, path))
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(back, name), getattr(dataset, name))
    assert back.metadata == dataset.metadata
    parts = dataset.split((0.5, 0.25, 0.25), seed=1)
    assert sum(len(p) for p in parts) == len(dataset)
    try:
        build_task(dataset, TaskConfig(kind="history", min_history=1))
    except DatasetError as error:
        event(f"refused: {type(error).__name__}")
        assert "no (context, target) pair" in str(error)


VEHICLE_FIELDS = [f.name for f in dataclasses.fields(VehicleConfig)
                  if f.name not in ("scenario", "variant")]


@examples(40)
@given(overrides=st.dictionaries(st.sampled_from(VEHICLE_FIELDS),
                                 st.one_of(numbers, st.sampled_from([1e-3, 0.05, 1.0, 5.0])),
                                 max_size=3),
       n=st.one_of(st.integers(-2, 4), junk), seed=st.one_of(st.integers(-2, 3), junk))
def test_simulate_refuses_impossible_parameters(overrides, n, seed):
    with time_limit(30):
        try:
            config = VehicleConfig.bimodal(**overrides)
            dataset = simulate(config, n, seed=seed)
        except ValueError as error:
            event(f"refused: {type(error).__name__}")
            names = "|".join(VEHICLE_FIELDS + ["trajectories", "seed", "steps", "overflowed",
                                               "points"])
            assert re.search(names, str(error)), error
            return
    assert np.isfinite(dataset.states).all() and len(dataset) == n


SECTIONS = {"data": ["path", "split", "split_seed"],
            "task": ["kind", "window", "known_time", "min_history", "target", "min_time"],
            "model": ["kind", "conditioner", "flow", "options"],
            "train": [f.name for f in dataclasses.fields(TrainConfig)]}
values = st.one_of(junk, st.integers(-3, 3), st.sampled_from(["lstm", "maf", "history", "x"]))


@examples(60)
@given(config=st.dictionaries(
    st.one_of(st.sampled_from(list(SECTIONS)), st.text(max_size=4)),
    st.one_of(st.dictionaries(st.one_of(st.sampled_from(sum(SECTIONS.values(), [])),
                                        st.text(max_size=4)),
                              st.one_of(values, st.dictionaries(st.sampled_from(
                                  ["kind", "hidden", "transforms", "wat"]), values,
                                  max_size=2)), max_size=3),
              values), max_size=3))
def test_configurations_are_checked_key_by_key(config):
    try:
        RunConfig.from_dict(config)
    except ConfigError as error:
        event(f"refused: {type(error).__name__}")
        assert str(error)
        return


@pytest.mark.parametrize("key", ["iterations", "batch_size", "eval_every", "val_size"])
@pytest.mark.parametrize("value", [0, -1, -(10**12)])
def test_zero_and_negative_counts_are_refused(key, value):
    with pytest.raises(ConfigError, match=f"train.{key}"):
        RunConfig.from_dict({"train": {key: value}})
