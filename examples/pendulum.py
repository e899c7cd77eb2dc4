"""Your own system in one file: a pendulum seen only through its bob's height. The belief
over (theta, omega) stays bimodal (the sensor cannot tell theta from -theta); compare the
flow with the particle filter, the UKF and the EKF.  python examples/pendulum.py --out DIR"""
import math
from dataclasses import dataclass

import torch

from flowbelief.systems import System, normal_log_prob, wrap_angle


@dataclass
class Pendulum(System):
    length: float = 1.0
    q: float = 0.1     # noise std per sqrt(s): angle (q) and rate (3 q)
    r: float = 0.05    # height sensor std (m)
    state_names, observation_names, angles = ("theta", "omega"), ("height",), ("theta",)

    def initial(self, n, gen):
        return torch.stack([(2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1)
                            * math.pi, torch.randn(n, generator=gen, dtype=torch.float64)], -1)
    def transition_mean(self, x, t, dt):
        theta = x[:, 0] + dt * x[:, 1]
        return torch.stack([theta, x[:, 1] - dt * 9.81 / self.length * torch.sin(theta)], -1)
    def std(self, dt):
        return torch.tensor([self.q, 3 * self.q], dtype=torch.float64) * dt ** 0.5
    def process_noise(self, x, t, dt):
        return torch.diag(self.std(dt) ** 2)
    def transition(self, x, t, dt, gen):
        return self.transition_mean(x, t, dt) + self.std(dt) * torch.randn(
            x.shape, generator=gen, dtype=torch.float64)
    def transition_log_prob(self, x1, x, t, dt):
        d = x1 - self.transition_mean(x, t, dt)
        return normal_log_prob(torch.stack([wrap_angle(d[:, 0]), d[:, 1]], -1), 0 * d, self.std(dt))
    def observation_mean(self, x, t):
        return -self.length * torch.cos(x[:, :1])
    def observation_noise(self, x, t):
        return torch.full((1, 1), self.r ** 2, dtype=torch.float64)
    def observe(self, x, t, gen):
        return self.observation_mean(x, t) + self.r * torch.randn(
            x.shape[0], 1, generator=gen, dtype=torch.float64)
    def observation_log_prob(self, z, x, t):
        return normal_log_prob(z, self.observation_mean(x, t), self.r)


if __name__ == "__main__":
    from examples_workflow import compare
    compare(f"{__file__}:Pendulum", target="theta,omega")
