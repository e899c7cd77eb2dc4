"""The filters of a system with known inputs: on the controlled linear-Gaussian system the
UKF and the EKF are filterpy's Kalman filter with its control matrix ``B``, the particle
filter matches it within its Monte-Carlo error, and the tasks that would need future inputs
are refused."""

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from flowbelief.data.tasks import build_task
from flowbelief.filters.system_kalman import SystemKalmanFilter
from flowbelief.filters.system_model import true_model
from flowbelief.filters.system_pf import SystemParticleFilter
from flowbelief.schema import ConfigError
from flowbelief.systems import make_system, record
from flowbelief.systems.linear import ControlledLinear
from flowbelief.systems.simulate import Schedule, simulate
from flowbelief.tasks import TaskConfig

SCHEDULE = Schedule(dt=0.1, horizon=2.0, every=1)


def _data(n: int, task: TaskConfig) -> tuple[dict, object]:
    dataset = simulate(record("linear-controlled", make_system("linear-controlled", None)),
                       SCHEDULE, n, seed=0)
    return true_model(dataset.metadata), build_task(dataset, task)


def _exact_kalman(context: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's KalmanFilter with control over one history ``[T, (z, u, t)]``: each
    predict takes the input recorded with the step it reaches."""
    system, dt = ControlledLinear(), SCHEDULE.dt
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    mean, cov = system.initial_moments()
    kf.x, kf.P = mean.numpy().copy(), cov.numpy().copy()
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.B = np.array([[0.5 * dt * dt], [dt]])
    kf.Q = system.process_noise(None, 0.0, dt, None).numpy()
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[system.sensor_std ** 2]])
    for k in range(length):
        if k > 0:
            kf.predict(u=np.array([context[k, 1]]))
        kf.update(np.array([context[k, 0]]))
    return kf.x.copy(), kf.P.copy()


def test_the_files_record_each_steps_input_after_its_observation() -> None:
    dataset = simulate(record("linear-controlled", make_system("linear-controlled", None)),
                       SCHEDULE, 3, seed=0)
    assert dataset.observation_names == ("measured", "acceleration")
    assert dataset.metadata["inputs"] == ["acceleration"]
    assert np.diff(dataset.offsets).tolist() == [SCHEDULE.steps + 1] * 3  # every step
    first = dataset.offsets[:-1]
    assert (dataset.observations[first, 1] == 0).all()  # no input before t = 0
    # u_{k-1} (row k) is the noisy feedback on z_{k-1}: correlated with -z_{k-1}
    later = np.setdiff1d(np.arange(len(dataset.times)), first)
    r = np.corrcoef(dataset.observations[later, 1], dataset.observations[later - 1, 0])[0, 1]
    assert r < -0.5
    again = simulate(record("linear-controlled", make_system("linear-controlled", None)),
                     SCHEDULE, 3, seed=0)
    np.testing.assert_array_equal(again.observations, dataset.observations)


@pytest.mark.parametrize("method", ["ukf", "ekf"])
def test_kalman_family_with_inputs_is_the_exact_kalman_filter(method: str) -> None:
    model, data = _data(20, TaskConfig(kind="filter", min_history=1))
    batch = data.batch(torch.arange(0, len(data), 9))
    belief = SystemKalmanFilter(model, data.config, method).predict(batch)
    for row in range(len(batch.lengths)):
        length = int(batch.lengths[row])
        mean, cov = _exact_kalman(batch.context[row].double().numpy(), length)
        np.testing.assert_allclose(belief.mean[row].numpy(), mean, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(belief.normal.covariance_matrix[row].numpy(), cov,
                                   rtol=1e-7, atol=1e-9)


def test_the_inputs_matter() -> None:
    """Dropping the inputs (zeros) makes the exact filter's belief worse on average."""
    model, data = _data(20, TaskConfig(kind="filter", min_history=5))
    batch = data.batch(torch.arange(len(data)))
    ekf = SystemKalmanFilter(model, data.config, "ekf")
    with_inputs = ekf.predict(batch).log_prob(batch.target.double()).mean()
    batch.context[..., 1] = 0.0
    without = ekf.predict(batch).log_prob(batch.target.double()).mean()
    assert float(with_inputs - without) > 0.1


def test_particle_filter_with_inputs_matches_the_kalman_filter() -> None:
    model, data = _data(30, TaskConfig(kind="filter", min_history=2))
    batch = data.batch(torch.arange(0, len(data), 6))
    exact = SystemKalmanFilter(model, data.config, "ekf").predict(batch).log_prob(
        batch.target.double())
    pf = SystemParticleFilter(model, data.config, particles=16384, seed=0)
    assert pf.gaussian_transition
    belief = pf.predict(batch)
    gap = float((belief.log_prob(batch.target.double()) - exact).mean())
    assert abs(gap) < 0.05, gap
    pf.gaussian_transition = False  # the generic density, through transition_log_prob
    points = batch.target.double()[None]
    torch.testing.assert_close(pf.predict(batch).log_prob(points), belief.log_prob(points),
                               rtol=1e-9, atol=1e-9)


def test_tasks_that_need_future_inputs_are_refused() -> None:
    model, _ = _data(4, TaskConfig(kind="filter"))
    for task in (TaskConfig(kind="history", known_time=True), TaskConfig(kind="temporal")):
        with pytest.raises(ConfigError, match="future inputs"):
            SystemKalmanFilter(model, task, "ekf")
        with pytest.raises(ConfigError, match="future inputs"):
            SystemParticleFilter(model, task)


def test_a_schedule_that_drops_steps_is_refused() -> None:
    entry = record("linear-controlled", make_system("linear-controlled", None))
    with pytest.raises(ValueError, match="observe every step"):
        simulate(entry, Schedule(dt=0.1, horizon=1.0, keep_prob=0.5), 2)
