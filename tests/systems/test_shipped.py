"""The shipped systems: draws agree with their Gaussian descriptions and densities, the
constant-turn step has no NaN at zero turn, the pendulum's symmetry holds."""

import math

import pytest
import torch

from flowbelief.systems import CheckedSystem, make_system
from flowbelief.systems.bearing import BearingOnly
from flowbelief.systems.pendulum import Pendulum


@pytest.mark.parametrize("name", ["pendulum", "bearing-only", "linear-gaussian"])
def test_transition_draws_match_the_gaussian_description(name: str) -> None:
    system = make_system(name)
    gen = torch.Generator().manual_seed(0)
    x = system.initial(1, gen).expand(200_000, -1).clone()
    x[:, 0] = 0.3  # away from the wrap, so the moments are the plain ones
    dt = 0.1
    draws = system.transition(x, 1.0, dt, gen)
    mean = system.transition_mean(x[:1], 1.0, dt)[0]
    cov = system.process_noise(x[:1], 1.0, dt)[0]
    std = cov.diagonal().sqrt()
    assert ((draws.mean(0) - mean).abs() < 5 * std / math.sqrt(len(draws))).all()
    scale = torch.outer(std, std)  # correlations within 0.02, variances within 2 %
    assert torch.allclose(torch.cov(draws.T) / scale, cov / scale, atol=0.02)
    # and the density is the Gaussian's
    if system.transition_density:
        density = system.transition_log_prob(draws[:50], x[:50], 1.0, dt)
        expected = torch.distributions.MultivariateNormal(mean, cov).log_prob(draws[:50])
        torch.testing.assert_close(density, expected, rtol=1e-8, atol=1e-8)


def test_constant_turn_is_finite_and_straight_at_zero_turn() -> None:
    system = BearingOnly()
    x = torch.tensor([[1.0, 2.0, 3.0, -1.0, 0.0], [1.0, 2.0, 3.0, -1.0, 1e-12]],
                     dtype=torch.float64)
    step = system.transition_mean(x, 0.0, 0.5)
    assert torch.isfinite(step).all()
    torch.testing.assert_close(step[0], torch.tensor([2.5, 1.5, 3.0, -1.0, 0.0],
                                                     dtype=torch.float64))
    torch.testing.assert_close(step[0], step[1])
    grads = torch.autograd.functional.jacobian(lambda v: system.transition_mean(v, 0.0, 0.5),
                                               x[:1])
    assert torch.isfinite(grads).all()


def test_constant_turn_keeps_speed() -> None:
    system = BearingOnly()
    x = torch.tensor([[0.0, 0.0, 2.0, 1.0, 0.7]], dtype=torch.float64)
    step = system.transition_mean(x, 0.0, 1.3)
    assert torch.isclose(step[0, 2:4].norm(), x[0, 2:4].norm())


def test_bearings_are_wrapped_residuals() -> None:
    """A bearing just across +-pi from the true one is 0.03 rad off, not 2 pi - 0.03."""
    system = CheckedSystem(BearingOnly())
    x = torch.tensor([[-20.0, 6.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    t = 5.0  # the observer at (0, 5): the bearing to the target is just below pi
    mean = float(system.observation_mean(x, t))
    assert math.pi - 0.3 < mean < math.pi
    across = torch.tensor([[mean + 0.03 - 2 * math.pi]], dtype=torch.float64)
    expected = -0.5 * (0.03 / 0.02) ** 2 - math.log(0.02) - 0.5 * math.log(2 * math.pi)
    assert float(system.observation_log_prob(across, x, t)) == pytest.approx(expected)


def test_pendulum_symmetry() -> None:
    """(theta, omega) -> (-theta, -omega) maps the dynamics and the sensor onto themselves."""
    system = Pendulum()
    x = torch.tensor([[0.4, -1.3], [2.9, 3.0]], dtype=torch.float64)
    torch.testing.assert_close(system.transition_mean(-x, 0.0, 0.1),
                               -system.transition_mean(x, 0.0, 0.1))
    torch.testing.assert_close(system.observation_mean(-x, 0.0), system.observation_mean(x, 0.0))
