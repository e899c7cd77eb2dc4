"""A damped pendulum whose sensor sees only the height of its bob.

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

from flowbelief.systems.base import GaussianSystem


@dataclass
class Pendulum(GaussianSystem):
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
        """The noise-free step (symplectic Euler, damped)."""
        theta = x[..., 0] + dt * x[..., 1]
        omega = x[..., 1] - dt * (self.gravity / self.length * torch.sin(theta)
                                  + self.damping * x[..., 1])
        return torch.stack([theta, omega], dim=-1)

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """``diag(angle_std^2, rate_std^2) dt``."""
        return torch.diag(torch.tensor([self.angle_std ** 2, self.rate_std ** 2],
                                       dtype=torch.float64)) * dt

    def observation_mean(self, x: Tensor, t: float | Tensor) -> Tensor:
        """The bob's height, ``-L cos(theta)``."""
        return -self.length * torch.cos(x[..., :1])

    def observation_noise(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``sensor_std^2``."""
        return torch.full((1, 1), self.sensor_std ** 2, dtype=torch.float64)
