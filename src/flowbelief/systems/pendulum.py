"""A pendulum whose sensor sees only the height of its bob.

State ``(theta, omega)``: the angle from the downward vertical (rad, circular) and the
angular rate (rad/s). One step of ``dt`` seconds is symplectic Euler with viscous damping
``c`` plus independent Gaussian noise (the damping keeps the noise from pumping the
pendulum over the top, where observations a few tenths of a second apart alias)::

    theta' = theta + dt omega                                   + N(0, angle_std^2 dt)
    omega' = omega - dt ((g / L) sin(theta') + c omega)         + N(0, rate_std^2 dt)

The observation is the bob's height below the pivot, ``-L cos(theta) + N(0, sensor_std^2)``.
Gravity and the sensor are symmetric under ``(theta, omega) -> (-theta, -omega)``, and so is
the initial state (``theta`` uniform on the circle, ``omega`` normal): the belief over the
state stays bimodal, whatever is observed. A Kalman filter, one Gaussian, cannot say so.
"""

from __future__ import annotations

__all__ = ["Pendulum"]

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from flowbelief.systems.base import System, normal_log_prob, wrap_angle


@dataclass
class Pendulum(System):
    """The pendulum (parameters: SI units)."""

    gravity: float = 9.81
    length: float = 1.0
    damping: float = 0.2
    initial_rate_std: float = 1.0
    angle_std: float = 0.1
    rate_std: float = 0.3
    sensor_std: float = 0.05

    state_names = ("theta", "omega")
    observation_names = ("height",)
    angles = ("theta",)
    units = {"theta": "rad", "omega": "rad/s", "height": "m"}

    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """``theta ~ U[-pi, pi)``, ``omega ~ N(0, initial_rate_std^2)``."""
        theta = (2 * torch.rand(n, generator=generator, dtype=torch.float64) - 1) * math.pi
        omega = self.initial_rate_std * torch.randn(n, generator=generator, dtype=torch.float64)
        return torch.stack([theta, omega], dim=-1)

    def transition_mean(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """The noise-free step (symplectic Euler)."""
        theta = x[..., 0] + dt * x[..., 1]
        omega = x[..., 1] - dt * (self.gravity / self.length * torch.sin(theta)
                                  + self.damping * x[..., 1])
        return torch.stack([theta, omega], dim=-1)

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """``diag(angle_std^2, rate_std^2) dt``."""
        return torch.diag(torch.tensor([self.angle_std ** 2, self.rate_std ** 2],
                                       dtype=torch.float64)) * dt

    def _step_std(self, dt: float) -> Tensor:
        return torch.tensor([self.angle_std, self.rate_std], dtype=torch.float64) * dt ** 0.5

    def transition(self, x: Tensor, t: float | Tensor, dt: float,
                   generator: torch.Generator) -> Tensor:
        """A draw of the next state."""
        noise = torch.randn(x.shape, generator=generator, dtype=torch.float64)
        return self.transition_mean(x, t, dt) + noise * self._step_std(dt)

    def transition_log_prob(self, x_next: Tensor, x: Tensor, t: float | Tensor,
                            dt: float) -> Tensor:
        """The Gaussian step's density, the angle's residual wrapped (exact up to the
        other wraps' mass, below 1e-100 for ``angle_std^2 dt < 0.1``)."""
        residual = x_next - self.transition_mean(x, t, dt)
        residual = torch.cat([wrap_angle(residual[..., :1]), residual[..., 1:]], dim=-1)
        return normal_log_prob(residual, torch.zeros_like(residual), self._step_std(dt))

    def observation_mean(self, x: Tensor, t: float | Tensor) -> Tensor:
        """The bob's height, ``-L cos(theta)``."""
        return -self.length * torch.cos(x[..., :1])

    def observation_noise(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``sensor_std^2``."""
        return torch.full((1, 1), self.sensor_std ** 2, dtype=torch.float64)

    def observe(self, x: Tensor, t: float | Tensor, generator: torch.Generator) -> Tensor:
        """A draw of the height."""
        noise = torch.randn(x.shape[0], 1, generator=generator, dtype=torch.float64)
        return self.observation_mean(x, t) + self.sensor_std * noise

    def observation_log_prob(self, z: Tensor, x: Tensor, t: float | Tensor) -> Tensor:
        """``log N(z; -L cos(theta), sensor_std^2)``."""
        return normal_log_prob(z, self.observation_mean(x, t), self.sensor_std)
