"""The constant-velocity Kalman filter: filterpy's numbers, the true noise levels recovered
by maximum likelihood, calibrated beliefs on its own model, and the estimator contract."""

import math

import numpy as np
import pytest
import torch
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.evaluation.scoring import score
from flowbelief.filters.cv_kalman import (
    CVKalmanFilter,
    CVParameters,
    _gap_distribution,
    cv_filter,
    fit_parameters,
)

TRUE = CVParameters(q=(0.5, 2.0), r=(0.1, 0.4), position_mean=(1.0, -3.0),
                    position_var=(4.0, 1.0), velocity_mean=(2.0, 0.0), velocity_var=(1.0, 0.25))


def cv_dataset(params=TRUE, trajectories=300, length=(20, 60), seed=0, irregular=True,
               states=True):
    """Trajectories drawn from the constant-velocity model itself (exact discretization)."""
    rng = np.random.default_rng(seed)
    d = params.dim
    q, r = np.array(params.q), np.array(params.r)
    times, obs, pos, lengths = [], [], [], []
    for _ in range(trajectories):
        n = int(rng.integers(*length))
        steps = rng.uniform(0.05, 0.25, n - 1) if irregular else np.full(n - 1, 0.1)
        t = np.concatenate([[0.0], np.cumsum(steps)])
        p = rng.normal(params.position_mean, np.sqrt(params.position_var))
        v = rng.normal(params.velocity_mean, np.sqrt(params.velocity_var))
        path = [p.copy()]
        for dt in steps:
            cov = np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
            w = rng.multivariate_normal(np.zeros(2), cov, size=d) * np.sqrt(q)[:, None]
            p, v = p + dt * v + w[:, 0], v + w[:, 1]
            path.append(p.copy())
        path = np.array(path)
        times.append(t)
        pos.append(path)
        obs.append(path + rng.normal(0, np.sqrt(r), path.shape))
        lengths.append(n)
    names = [f"z{i}" for i in range(d)]
    return TrajectoryDataset(
        times=np.concatenate(times), observations=np.concatenate(obs),
        states=np.concatenate(pos) if states else np.zeros((sum(lengths), 0)),
        offsets=np.concatenate([[0], np.cumsum(lengths)]),
        observation_names=names, state_names=[f"p{i}" for i in range(d)] if states else [],
        metadata={"layout": "imported"})


def filterpy_log_likelihood(times, z, params, dim):
    """filterpy's KalmanFilter, its log_likelihood summed over the updates."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([[params.position_mean[dim]], [params.velocity_mean[dim]]])
    kf.P = np.diag([params.position_var[dim], params.velocity_var[dim]])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[params.r[dim]]])
    total = 0.0
    for k in range(len(times)):
        if k:
            dt = times[k] - times[k - 1]
            kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            kf.Q = Q_continuous_white_noise(2, dt, params.q[dim])
            kf.predict()
        kf.update(z[k])
        total += kf.log_likelihood
    return total, kf


def test_log_likelihood_equals_filterpys():
    data = cv_dataset(trajectories=6, seed=1)
    params = CVParameters(q=(0.3, 1.7), r=(0.2, 0.05), position_mean=(0.5, -2.0),
                          position_var=(3.0, 0.5), velocity_mean=(1.0, 0.3),
                          velocity_var=(2.0, 0.1))
    width = int(data.lengths.max())
    times = torch.zeros(len(data), width, dtype=torch.float64)
    obs = torch.zeros(len(data), width, 2, dtype=torch.float64)
    for m, traj in enumerate(data):
        times[m, :len(traj.times)] = torch.as_tensor(traj.times)
        obs[m, :len(traj.times)] = torch.as_tensor(traj.observations)
    state, loglik = cv_filter(times, obs, torch.as_tensor(data.lengths), params.tensors())
    for m, traj in enumerate(data):
        for dim in range(2):
            total, kf = filterpy_log_likelihood(traj.times, traj.observations[:, dim], params,
                                                dim)
            assert float(loglik[m, dim]) == pytest.approx(total, rel=1e-10, abs=1e-9)
            assert float(state[0][m, dim]) == pytest.approx(kf.x[0, 0], rel=1e-10, abs=1e-9)
            assert float(state[2][m, dim]) == pytest.approx(kf.P[0, 0], rel=1e-8)
            assert float(state[4][m, dim]) == pytest.approx(kf.P[1, 1], rel=1e-8)


def test_maximum_likelihood_recovers_the_true_noise_levels():
    data = cv_dataset(trajectories=200, seed=2)
    fitted, report = fit_parameters(data)
    assert report["converged"] and report["points"] == data.num_points
    np.testing.assert_allclose(fitted.q, TRUE.q, rtol=0.15)
    np.testing.assert_allclose(fitted.r, TRUE.r, rtol=0.10)
    np.testing.assert_allclose(fitted.velocity_mean, TRUE.velocity_mean, atol=0.2)
    np.testing.assert_allclose(fitted.position_mean, TRUE.position_mean, atol=0.3)
    # the fit is at least as likely as the truth, and not by more than sampling allows
    width = int(data.lengths.max())
    times = np.zeros((len(data), width))
    obs = np.zeros((len(data), width, 2))
    for m, traj in enumerate(data):
        times[m, :len(traj.times)], obs[m, :len(traj.times)] = traj.times, traj.observations
    args = (torch.as_tensor(times), torch.as_tensor(obs), torch.as_tensor(data.lengths))
    with torch.no_grad():
        truth = float(cv_filter(*args, TRUE.tensors())[1].sum()) / data.num_points
    assert truth <= report["log_likelihood_per_point"] < truth + 0.01


@pytest.fixture(scope="module")
def fitted_filter():
    """Training and test trajectories of the model, and the parameters fitted on training."""
    train, test = cv_dataset(trajectories=150, seed=3), cv_dataset(trajectories=60, seed=4)
    params, _ = fit_parameters(train)
    return train, test, params


@pytest.mark.parametrize("task", [
    TaskConfig(kind="filter", min_history=1),
    TaskConfig(kind="history", min_history=2),
    TaskConfig(kind="history", min_history=2, known_time=True),
    TaskConfig(kind="history", min_history=2, horizon=3),
    TaskConfig(kind="history", min_history=2, horizon_seconds=0.5, horizon_tolerance=0.05),
    TaskConfig(kind="history", min_history=2, target=("z0", "z1")),
], ids=["filter", "next", "known-time", "3-steps", "0.5s", "forecast"])
def test_calibrated_on_its_own_model(fitted_filter, task):
    """On data from the constant-velocity model, the ML-fitted filter's HPD regions hold
    their nominal mass (the mixture over gaps when the target time is unknown)."""
    train, test, params = fitted_filter
    data = build_task(train, task)
    kalman = CVKalmanFilter.from_task(train, data, params, gaps=8)
    held_out = build_task(test, task)
    result = score(kalman.predict, held_out, data.fit_standardizer(train),
                   coverage_contexts=1500, coverage_samples=200)
    for level, observed in result["coverage"].items():
        assert observed == pytest.approx(float(level), abs=0.035), (level, observed)
    assert math.isfinite(result["log_likelihood"])


def test_backends_agree(fitted_filter):
    train, _, params = fitted_filter
    for task in (TaskConfig(kind="filter", min_history=1),
                 TaskConfig(kind="history", min_history=2, window=6),
                 TaskConfig(kind="history", min_history=2, known_time=True)):
        data = build_task(train, task)
        kalman = CVKalmanFilter.from_task(train, data, params)
        slow = CVKalmanFilter.from_config({**kalman.config(), "backend": "filterpy"})
        batch = data.batch(torch.arange(0, len(data), max(len(data) // 40, 1)))
        points = batch.target.double()
        np.testing.assert_allclose(kalman.predict(batch).log_prob(points).numpy(),
                                   slow.predict(batch).log_prob(points).numpy(), rtol=1e-7)


def test_forecasting_adds_the_measurement_noise(fitted_filter):
    train, _, params = fitted_filter
    state = TaskConfig(kind="history", min_history=2, known_time=True, target=("p0", "p1"))
    forecast = TaskConfig(kind="history", min_history=2, known_time=True, target=("z0", "z1"))
    a = CVKalmanFilter.from_task(train, build_task(train, state), params)
    b = CVKalmanFilter.from_task(train, build_task(train, forecast), params)
    batch = build_task(train, state).batch(torch.arange(20))
    gap = b.predict(batch).variance - a.predict(batch).variance
    np.testing.assert_allclose(gap.numpy(), np.broadcast_to(a.params.r, (20, 2)), rtol=1e-9)


def test_gap_distribution():
    values, weights = _gap_distribution(np.full(50, 0.1) + 1e-12 * np.arange(50), 32)
    assert values == pytest.approx([0.1]) and weights == [1.0]
    values, weights = _gap_distribution(np.array([0.1, 0.2, 0.2, 0.4]), 32)
    assert values == pytest.approx([0.1, 0.2, 0.4]) and weights == pytest.approx([.25, .5, .25])
    draws = np.random.default_rng(0).exponential(1.0, 10_000)
    values, weights = _gap_distribution(draws, 16)
    assert len(values) == 16 and sum(weights) == pytest.approx(1.0)
    assert values[7] == pytest.approx(np.log(32 / 17), rel=0.05)  # the 15/32 quantile


def test_config_round_trip_and_contract(fitted_filter):
    train, _, params = fitted_filter
    data = build_task(train, TaskConfig(kind="history", min_history=2))
    kalman = CVKalmanFilter.from_task(train, data, params, fit_report={"fit_iterations": 3})
    again = CVKalmanFilter.from_config(kalman.config())
    batch = data.batch(torch.arange(30))
    belief = kalman.predict(batch)
    assert belief.batch_shape == (30,) and belief.event_shape == (2,)
    assert torch.equal(belief.log_prob(batch.target), again.predict(batch).log_prob(
        batch.target))
    assert belief.sample((5,)).shape == (5, 30, 2)
    summary = kalman.summary()
    assert summary["fitted"] == "maximum likelihood" and len(summary["q"]) == 2
    assert summary["fit_iterations"] == 3


def test_refusals(fitted_filter):
    train, _, params = fitted_filter
    with pytest.raises(ValueError, match="temporal"):
        CVKalmanFilter(TaskConfig(kind="temporal", target=("p0",)), TRUE, ("z0", "z1"))
    with pytest.raises(ValueError, match="does not pair|not observed"):
        CVKalmanFilter(TaskConfig(kind="filter", target=("p0",)), TRUE, ("z0", "z1"))
    with pytest.raises(ValueError, match="gap_weights"):
        CVKalmanFilter(TaskConfig(kind="history", target=("p0", "p1")), TRUE, ("z0", "z1"),
                         gaps=[0.1, 0.2], gap_weights=[0.5, 0.6])
    kalman = CVKalmanFilter.from_task(train, build_task(train, TaskConfig(kind="filter")),
                                        params)
    with pytest.raises(ValueError, match="expected context"):
        kalman.predict(_bad_batch())
    with pytest.raises(ValueError, match="non-negative|finite"):
        CVParameters(q=(-1.0,), r=(1.0,), position_mean=(0.0,), position_var=(1.0,),
                     velocity_mean=(0.0,), velocity_var=(1.0,))


def _bad_batch():
    from flowbelief.data.tasks import Batch

    return Batch(torch.zeros(2, 3, 5), torch.tensor([3, 2]), None, torch.zeros(2, 2))


def test_train_and_evaluate_through_the_pipeline(tmp_path, fitted_filter):
    from flowbelief.config import RunConfig
    from flowbelief.data import hdf5 as datasets
    from flowbelief.runs.estimator import load
    from flowbelief.runs.pipeline import evaluate_run, train_run

    train, _, _ = fitted_filter
    path = datasets.save(train, tmp_path / "cv.h5")
    config = RunConfig.from_dict({"data": {"path": str(path)},
                                  "task": {"kind": "history", "min_history": 2,
                                           "horizon_seconds": 0.3, "horizon_tolerance": 0.03},
                                  "model": {"kind": "cv-kalman", "options": {"gaps": 8}}})
    summary = train_run(config, tmp_path / "run", progress=False)
    assert summary["trained"] is False and summary["fitted"] == "maximum likelihood"
    np.testing.assert_allclose(summary["r"], TRUE.r, rtol=0.2)
    assert "target = [" in (tmp_path / "run" / "config.toml").read_text()
    result = evaluate_run(tmp_path / "run", coverage_contexts=300)
    assert result["model"] == "cv-kalman" and result["n"] > 100
    estimator = load(tmp_path / "run")
    traj = train[0]
    belief = estimator.belief(traj.times[:5], traj.observations[:5])
    assert belief.mean.shape == (2,) and estimator.observation_names == ("z0", "z1")
    with pytest.raises(ValueError, match="unknown options|gapz|model.options"):
        train_run(RunConfig.from_dict({**config.to_dict(), "model": {
            "kind": "cv-kalman", "options": {"gapz": 8}}}), tmp_path / "bad", progress=False)


def test_windowed_histories_do_not_depend_on_where_the_origin_is(fitted_filter):
    """Far-away coordinates (a 1e6 offset, as in map projections) give the same beliefs."""
    import dataclasses

    train, _, params = fitted_filter
    task = TaskConfig(kind="history", min_history=2, window=5, known_time=True)
    shift = 1e6
    moved = dataclasses.replace(train, observations=train.observations + shift,
                                states=train.states + shift)
    moved_params = dataclasses.replace(params, position_mean=np.add(params.position_mean,
                                                                    shift))
    near = build_task(train, task)
    far = build_task(moved, task)
    a = CVKalmanFilter.from_task(train, near, params)
    b = CVKalmanFilter.from_task(moved, far, moved_params)
    index = torch.arange(0, len(near), 7)
    batch_near, batch_far = near.batch(index), far.batch(index)
    batch_far.context = batch_far.context.double()
    batch_far.context[..., :2] = batch_near.context[..., :2].double() + shift  # float64 exact
    np.testing.assert_allclose(
        b.predict(batch_far).log_prob(batch_near.target.double() + shift).numpy(),
        a.predict(batch_near).log_prob(batch_near.target.double()).numpy(), atol=1e-6)
