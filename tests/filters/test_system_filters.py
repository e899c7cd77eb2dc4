"""The filters of any system: on the linear-Gaussian system the UKF and the EKF are the
exact Kalman filter and the particle filter matches it within its Monte-Carlo error; the
particle filter's density integrates to one; bad systems, targets and tasks are refused."""

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from flowbelief.data.tasks import build_task
from flowbelief.filters.system_kalman import SystemKalmanFilter
from flowbelief.filters.system_model import WrappedNormal, true_model
from flowbelief.filters.system_pf import SystemParticleFilter
from flowbelief.schema import ConfigError
from flowbelief.systems import make_system, record
from flowbelief.systems.linear import LinearGaussian
from flowbelief.systems.simulate import Schedule, simulate
from flowbelief.tasks import TaskConfig


def _data(name: str, n: int, task: TaskConfig, schedule: Schedule | None = None,
          **parameters: float) -> tuple[dict, object]:
    schedule = schedule or Schedule(dt=0.1, horizon=3.0, keep_prob=0.2)
    dataset = simulate(record(name, make_system(name, parameters)), schedule, n, seed=0)
    return true_model(dataset.metadata), build_task(dataset, task)


def _exact_kalman(system: LinearGaussian, schedule: Schedule, context: np.ndarray,
                  length: int, target_step: int) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's KalmanFilter over one history, to ``target_step``."""
    dt = schedule.dt
    kf = KalmanFilter(dim_x=2, dim_z=1)
    mean, cov = system.initial_moments()
    kf.x, kf.P = mean.numpy().copy(), cov.numpy().copy()
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.Q = system.process_noise(None, 0.0, dt).numpy()
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[system.sensor_std ** 2]])
    steps = {int(round(float(context[i, 1]) / dt)): float(context[i, 0]) for i in range(length)}
    for k in range(target_step + 1):
        if k > 0:
            kf.predict()
        if k in steps:
            kf.update(np.array([steps[k]]))
    return kf.x.copy(), kf.P.copy()


@pytest.mark.parametrize("known_time", [False, True])
@pytest.mark.parametrize("method", ["ukf", "ekf"])
def test_kalman_family_is_exact_on_the_linear_gaussian_system(method: str,
                                                              known_time: bool) -> None:
    task = (TaskConfig(kind="history", known_time=True, min_history=2) if known_time
            else TaskConfig(kind="filter", min_history=2))
    model, data = _data("linear-gaussian", 40, task)
    batch = data.batch(torch.arange(min(60, len(data))))
    belief = SystemKalmanFilter(model, data.config, method).predict(batch)
    system, schedule = LinearGaussian(), Schedule(dt=0.1, horizon=3.0, keep_prob=0.2)
    for row in range(0, len(batch.lengths), 7):
        length = int(batch.lengths[row])
        context = batch.context[row].double().numpy()
        target_step = int(round(float(batch.query[row, 0] if known_time
                                      else context[length - 1, 1]) / schedule.dt))
        mean, cov = _exact_kalman(system, schedule, context, length, target_step)
        np.testing.assert_allclose(belief.mean[row].numpy(), mean, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(belief.normal.covariance_matrix[row].numpy(), cov,
                                   rtol=1e-7, atol=1e-9)


def test_particle_filter_matches_the_kalman_filter() -> None:
    model, data = _data("linear-gaussian", 60, TaskConfig(kind="filter", min_history=2))
    batch = data.batch(torch.arange(min(100, len(data))))
    exact = SystemKalmanFilter(model, data.config, "ekf").predict(batch).log_prob(
        batch.target.double())
    gaps = []
    for seed in range(2):
        pf = SystemParticleFilter(model, data.config, particles=16384, seed=seed)
        gaps.append(float((pf.predict(batch).log_prob(batch.target.double())
                           - exact).mean()))
    # measured on 100 pairs: -0.08, -0.05 and +0.01 nats at 1,024, 4,096 and 16,384
    # particles (the mixture over the last step is spiky at few particles)
    assert abs(np.mean(gaps)) < 0.03, gaps


def test_particle_density_integrates_to_one_and_agrees_with_its_samples() -> None:
    """The pendulum's filter belief (two modes) over a grid of the cylinder."""
    model, data = _data("pendulum", 20, TaskConfig(kind="filter", min_history=3),
                        Schedule(dt=0.2, horizon=3.0, every=3))
    batch = data.batch(torch.arange(2))
    belief = SystemParticleFilter(model, data.config, particles=4096).predict(batch)
    theta = torch.linspace(-math.pi, math.pi, 161, dtype=torch.float64)[:-1]
    omega = torch.linspace(-8, 8, 121, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(theta, omega, indexing="ij"), -1).reshape(-1, 1, 2)
    density = belief.log_prob(grid.expand(-1, 2, 2)).exp()  # [N, 2]
    mass = density.sum(0) * (theta[1] - theta[0]) * (omega[1] - omega[0])
    # the observation's normalizer is a Monte-Carlo estimate (16 moves per particle):
    # measured 0.995-1.006 over four seeds; 0.93-1.03 with one move per particle
    np.testing.assert_allclose(mass.numpy(), 1.0, atol=0.015)
    draws = belief.sample((4000,))
    assert draws.shape == (4000, 2, 2) and (draws[..., 0].abs() <= math.pi).all()
    # symmetric statistics (the two modes' balance is itself a Monte-Carlo estimate)
    weights = density[:, 0] / density[:, 0].sum()
    for stat in (lambda v: v[..., 1].abs(), lambda v: torch.cos(v[..., 0])):
        expected = float((weights * stat(grid[:, 0])).sum())
        assert float(stat(draws[:, 0]).mean()) == pytest.approx(expected, abs=0.05)


def test_wrapped_normal_is_one_mode_across_pi_and_integrates_to_one() -> None:
    loc = torch.tensor([[math.pi - 0.05, 1.0]], dtype=torch.float64)
    cov = torch.diag(torch.tensor([0.04, 0.25], dtype=torch.float64))[None]
    belief = WrappedNormal(loc, cov, torch.tensor([True, False]))
    near, across = (torch.tensor([[[math.pi - 0.1, 1.0]]], dtype=torch.float64),
                    torch.tensor([[[-math.pi + 0.1, 1.0]]], dtype=torch.float64))
    assert belief.log_prob(across) > belief.log_prob(near) - 1.0  # 0.15 and 0.05 from loc
    theta = torch.linspace(-math.pi, math.pi, 401, dtype=torch.float64)[:-1]
    x = torch.linspace(-4, 6, 401, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(theta, x, indexing="ij"), -1).reshape(-1, 1, 2)
    mass = belief.log_prob(grid).exp().sum() * (theta[1] - theta[0]) * (x[1] - x[0])
    assert float(mass) == pytest.approx(1.0, abs=1e-3)
    assert (belief.sample((1000,))[..., 0].abs() <= math.pi).all()


def test_refusals() -> None:
    model, data = _data("pendulum", 10, TaskConfig(kind="filter", min_history=2))
    with pytest.raises(ConfigError, match="full state"):
        SystemParticleFilter(model, TaskConfig(kind="filter", target=("theta",)))
    with pytest.raises(ConfigError, match="not states of Pendulum"):
        SystemKalmanFilter(model, TaskConfig(kind="filter", target=("height",)))
    with pytest.raises(ConfigError, match="target time is unknown"):
        SystemKalmanFilter(model, TaskConfig(kind="history", target=("theta", "omega")))
    walk = {"system": {"source": "tests.filters.no_such:X"}, "schedule": {}}
    with pytest.raises(ValueError, match="unknown system"):
        SystemKalmanFilter(walk, data.config)


def test_config_round_trip() -> None:
    model, data = _data("linear-gaussian", 10, TaskConfig(kind="filter", min_history=2))
    for made in (SystemKalmanFilter(model, data.config, "ekf", jitter=1e-9),
                 SystemParticleFilter(model, data.config, particles=64, seed=3)):
        again = type(made).from_config(made.config())
        assert again.config() == made.config()


def test_the_gaussian_shortcut_equals_the_system_density() -> None:
    """A transition that is its Gaussian description is scored by one product per history;
    the same particles scored through transition_log_prob give the same densities."""
    model, data = _data("pendulum", 20, TaskConfig(kind="filter", min_history=3),
                        Schedule(dt=0.2, horizon=3.0, every=3))
    batch = data.batch(torch.arange(6))
    pf = SystemParticleFilter(model, data.config, particles=256)
    assert pf.gaussian_transition
    fast = pf.predict(batch)
    pf.gaussian_transition = False
    slow = pf.predict(batch)
    points = torch.cat([batch.target.double()[None], fast.sample((20,))])
    points[1, :, 0] = math.pi - 1e-3  # near the wrap
    torch.testing.assert_close(fast.log_prob(points), slow.log_prob(points), rtol=1e-9,
                               atol=1e-9)
