import json
import math

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints

from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.filters.time_grid import TimeGrid, gap_log_probs
from flowbelief.filters.ukf import BatchedUKF, UnscentedFilter
from flowbelief.vehicle.model import VehicleConfig, VehicleModel
from flowbelief.vehicle.simulator import nominal_trajectory, simulate_states

from .conftest import batch_of


def test_transition_reproduces_the_simulator():
    for vehicle in (VehicleConfig(), VehicleConfig.bimodal()):
        model = VehicleModel(vehicle)
        for branch in (1.0, -1.0):
            sim_times, states = nominal_trajectory(vehicle, branch=branch)
            np.testing.assert_array_equal(model.times, sim_times)
            state = states[0, :5]
            for k in range(vehicle.steps):
                state = model.transition(state, k, branch)
                np.testing.assert_allclose(state, states[k + 1, :5], rtol=0, atol=1e-12)


def test_batched_ukf_equals_the_kalman_filter_on_a_linear_model():
    rng = np.random.default_rng(0)
    n, m, b = 4, 2, 3
    a = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    h = rng.normal(size=(m, n))
    q = 0.05 * np.eye(n) + 0.01
    r = np.diag([0.3, 0.5])
    points = MerweScaledSigmaPoints(n, alpha=0.5, beta=2.0, kappa=0.0)
    ukf = BatchedUKF(points, lambda s: s @ a.T, lambda s: s @ h.T)
    x = rng.normal(size=(b, n))
    cov = np.repeat(np.eye(n)[None], b, axis=0)
    kfs = []
    for i in range(b):
        kf = KalmanFilter(dim_x=n, dim_z=m)
        kf.x, kf.P, kf.F, kf.H, kf.Q, kf.R = x[i].copy(), np.eye(n), a, h, q, r
        kfs.append(kf)
    for _ in range(6):
        x, cov = ukf.predict(x, cov, q)
        z = rng.normal(size=(b, m))
        x, cov, loglik = ukf.update(x, cov, z, r)
        for i, kf in enumerate(kfs):
            kf.predict()
            kf.update(z[i])
            np.testing.assert_allclose(x[i], kf.x, rtol=0, atol=1e-10)
            np.testing.assert_allclose(cov[i], kf.P, rtol=0, atol=1e-10)
            assert loglik[i] == pytest.approx(kf.log_likelihood, abs=1e-10)


@pytest.mark.parametrize("kind,known", [("filter", False), ("history", False), ("history", True)])
def test_numpy_backend_equals_filterpy_ukf(bimodal_tiny, kind, known):
    vehicle = VehicleConfig.bimodal()
    task = TaskConfig(kind=kind, known_time=known)
    batch = batch_of(bimodal_tiny, task, n=3)
    schedule = TimeGrid.from_batch(batch, vehicle, task)
    fast = UnscentedFilter(vehicle, task).run(schedule)
    slow = UnscentedFilter(vehicle, task, backend="filterpy").run(schedule)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("task", [TaskConfig(kind="history"),
                                  TaskConfig(kind="history", known_time=True),
                                  TaskConfig(kind="filter"),
                                  TaskConfig(kind="history", window=5)])
def test_contract(bimodal_tiny, task):
    vehicle = VehicleConfig.bimodal()
    batch = batch_of(bimodal_tiny, task)
    belief = UnscentedFilter(vehicle, task).predict(batch)
    b = len(batch)
    assert belief.batch_shape == (b,) and belief.event_shape == (2,)
    logp = belief.log_prob(batch.target.double())
    assert logp.shape == (b,) and torch.isfinite(logp).all()
    samples = belief.sample((7,))
    assert samples.shape == (7, b, 2)
    assert belief.log_prob(samples).shape == (7, b)


def test_temporal_task_unimodal(unimodal_small):
    vehicle, task = VehicleConfig(), TaskConfig(kind="temporal")
    data = build_task(unimodal_small, task)
    batch = data.batch(torch.arange(200))
    belief = UnscentedFilter(vehicle, task).predict(batch)
    assert belief.batch_shape == (200,)
    assert torch.isfinite(belief.log_prob(batch.target.double())).all()
    # the predicted mean at t = 13 s is the mean of simulated positions (not the nominal one)
    times, states = simulate_states(vehicle, 2000, np.random.default_rng(0))
    k = int(round(13.0 / vehicle.dt))
    at13 = UnscentedFilter(vehicle, task).predict(
        type(batch)(torch.full((1, 1, 1), float(times[k])), torch.ones(1, dtype=torch.long),
                    None, torch.zeros(1, 2)))
    np.testing.assert_allclose(at13.mean[0].numpy(), states[:, k, :2].mean(axis=0), atol=1.0)


def test_gap_probabilities_truncate_at_the_end():
    steps, q = 150, 0.1
    last = np.array([10, 147, 149])
    logp = gap_log_probs(last, steps, q)
    assert logp.shape == (3, 140)
    for row, n in enumerate(last):
        gaps = np.arange(1, steps - n + 1)
        expected = q * (1 - q) ** (gaps - 1)
        expected /= expected.sum()
        np.testing.assert_allclose(np.exp(logp[row, : gaps.size]), expected, rtol=1e-12)
        assert np.all(np.isneginf(logp[row, gaps.size:]))
    np.testing.assert_allclose(np.exp(gap_log_probs(np.array([3]), 10, 1.0))[0],
                               [1.0] + [0.0] * 6)


def test_mixture_weights_are_the_gap_probabilities(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="history")
    batch = batch_of(bimodal_tiny, task)
    belief = UnscentedFilter(vehicle, task).predict(batch)
    probs = belief.mixture_distribution.probs
    torch.testing.assert_close(probs.sum(-1), torch.ones(len(batch), dtype=torch.float64))
    last = TimeGrid.from_batch(batch, vehicle, task).last
    expected = np.exp(gap_log_probs(last, vehicle.steps, vehicle.keep_prob))
    np.testing.assert_allclose(probs.numpy(), expected, atol=1e-12)


def test_moment_matched_gaussian_has_the_mixture_moments(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="history")
    batch = batch_of(bimodal_tiny, task, n=20)
    mixture = UnscentedFilter(vehicle, task).predict(batch)
    single = UnscentedFilter(vehicle, task, moment_matched=True).predict(batch)
    torch.testing.assert_close(single.mean, mixture.mean)
    torch.testing.assert_close(single.variance, mixture.variance)


def test_config_round_trip(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="filter", window=5)
    ukf = UnscentedFilter(vehicle, task, alpha=0.2, moment_matched=True)
    data = json.loads(json.dumps(ukf.config()))
    again = UnscentedFilter.from_config(data)
    assert again.config() == ukf.config()
    batch = batch_of(bimodal_tiny, task, n=10)
    target = batch.target.double()
    torch.testing.assert_close(again.predict(batch).log_prob(target),
                               ukf.predict(batch).log_prob(target))


@pytest.mark.parametrize("options", [{"alpha": 0.0}, {"alpha": 1.5}, {"beta": -1.0},
                                     {"kappa": -7.0}, {"jitter": 0.0}, {"jitter": math.nan},
                                     {"psi_variance": -1.0}, {"moment_matched": 1},
                                     {"backend": "torch"}, {"alpha": "0.1"}])
def test_bad_options_raise(options):
    with pytest.raises(ValueError):
        UnscentedFilter(VehicleConfig.bimodal(), TaskConfig(), **options)


def test_bad_inputs_raise(bimodal_tiny):
    vehicle = VehicleConfig.bimodal()
    with pytest.raises(ValueError, match="position"):
        UnscentedFilter(vehicle, TaskConfig(target=("x", "v")))
    with pytest.raises(ValueError, match="TaskConfig"):
        UnscentedFilter(vehicle, "history")
    task = TaskConfig(kind="filter")
    batch = batch_of(bimodal_tiny, task, n=4)
    batch.context[0, 0, 2] += 0.03  # off the time grid
    with pytest.raises(ValueError, match="multiple of dt"):
        UnscentedFilter(vehicle, task).predict(batch)
    batch = batch_of(bimodal_tiny, TaskConfig(kind="history", known_time=True), n=4)
    batch.query = None
    with pytest.raises(ValueError, match="query"):
        UnscentedFilter(vehicle, TaskConfig(kind="history", known_time=True)).predict(batch)
