"""A linear-Gaussian system, where the Kalman filter is exact: the yardstick every estimator
must match.

State ``(position, velocity)``, a constant-velocity model with independent white noise on
both (variances proportional to ``dt``)::

    x' = F x + w,  F = [[1, dt], [0, 1]],  w ~ N(0, diag(position_std^2, velocity_std^2) dt)

observed as ``position + N(0, sensor_std^2)``; ``x_0 ~ N(0, diag(initial_position_std^2,
initial_velocity_std^2))``.

``ControlledLinear`` is the same system driven by a known input, a commanded acceleration
``a`` (``x' = F x + B a + w``, ``B = [dt^2 / 2, dt]``) that a noisy feedback on the last
measurement makes (``a_k = -gain z_k + N(0, command_std^2)``): the system with inputs where
the Kalman filter is exact.
"""

from __future__ import annotations

__all__ = ["ControlledLinear", "LinearGaussian"]

from dataclasses import dataclass

import torch
from torch import Tensor

from flowbelief.systems.base import GaussianSystem


@dataclass
class LinearGaussian(GaussianSystem):
    """The constant-velocity linear-Gaussian system (SI units)."""

    position_std: float = 0.2
    velocity_std: float = 0.5
    sensor_std: float = 0.5
    initial_position_std: float = 1.0
    initial_velocity_std: float = 1.0

    state_names = ("position", "velocity")
    observation_names = ("measured",)
    units = {"position": "m", "velocity": "m/s", "measured": "m"}

    def initial_moments(self) -> tuple[Tensor, Tensor]:
        """The initial state's mean ``[2]`` and covariance ``[2, 2]`` (it is Gaussian)."""
        return (torch.zeros(2, dtype=torch.float64),
                torch.diag(torch.tensor([self.initial_position_std ** 2,
                                         self.initial_velocity_std ** 2], dtype=torch.float64)))

    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """Draws of the Gaussian initial state."""
        mean, cov = self.initial_moments()
        noise = torch.randn(n, 2, generator=generator, dtype=torch.float64)
        return mean + noise * cov.diagonal().sqrt()

    def transition_mean(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """``F x``."""
        return torch.stack([x[..., 0] + dt * x[..., 1], x[..., 1]], dim=-1)

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """``diag(position_std^2, velocity_std^2) dt``."""
        return torch.diag(torch.tensor([self.position_std ** 2, self.velocity_std ** 2],
                                       dtype=torch.float64)) * dt

    def observation_mean(self, x: Tensor, t: float | Tensor) -> Tensor:
        """The position."""
        return x[..., :1]

    def observation_noise(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``sensor_std^2``."""
        return torch.full((1, 1), self.sensor_std ** 2, dtype=torch.float64)


@dataclass
class ControlledLinear(LinearGaussian):
    """``LinearGaussian`` driven by a known commanded acceleration (SI units)."""

    gain: float = 0.5
    command_std: float = 0.5

    input_names = ("acceleration",)
    units = {**LinearGaussian.units, "acceleration": "m/s^2"}

    def inputs(self, t: float | Tensor, past_inputs: Tensor, past_observations: Tensor,
               generator: torch.Generator) -> Tensor:
        """``[n, 1]`` the command over the next step: a noisy feedback on the last
        measurement ``past_observations[:, -1]``."""
        noise = torch.randn(past_observations.shape[0], 1, generator=generator,
                            dtype=torch.float64)
        return -self.gain * past_observations[:, -1] + self.command_std * noise

    def transition_mean(self, x: Tensor, t: float | Tensor, dt: float,
                        u: Tensor) -> Tensor:
        """``F x + B u``."""
        moved = super().transition_mean(x, t, dt)
        return moved + u * torch.tensor([0.5 * dt * dt, dt], dtype=torch.float64)

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float,
                      u: Tensor) -> Tensor:
        """As the uncontrolled system's: the command is known exactly."""
        return super().process_noise(x, t, dt)
