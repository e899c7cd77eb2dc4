"""Your own system in one file: a damped pendulum seen only by its bob's height (a bimodal
belief); a flow over its full state against the PF, UKF and EKF (--out DIR --iterations N)."""
import math
from dataclasses import dataclass

import torch

from flowbelief.systems import GaussianSystem


@dataclass
class Pendulum(GaussianSystem):
    length: float = 1.0      # m
    damping: float = 0.2     # 1/s
    noise: float = 0.1       # angle noise per sqrt(s) (rad; three times that on the rate)
    sensor: float = 0.05     # height sensor's standard deviation (m)
    state_names, observation_names, angles = ("theta", "omega"), ("height",), ("theta",)

    def initial(self, n, generator):
        theta = (2 * torch.rand(n, generator=generator, dtype=torch.float64) - 1) * math.pi
        return torch.stack([theta, torch.randn(n, generator=generator, dtype=torch.float64)], -1)

    def transition_mean(self, x, t, dt):
        theta = x[:, 0] + dt * x[:, 1]
        rate = x[:, 1] - dt * (9.81 / self.length * torch.sin(theta) + self.damping * x[:, 1])
        return torch.stack([theta, rate], -1)

    def process_noise(self, x, t, dt):
        return torch.diag(torch.tensor([1.0, 9.0], dtype=torch.float64)) * self.noise ** 2 * dt

    def observation_mean(self, x, t):
        return -self.length * torch.cos(x[:, :1])

    def observation_noise(self, x, t):
        return torch.tensor([[self.sensor ** 2]], dtype=torch.float64)


if __name__ == "__main__":  # imported by path in the filters' processes: this does not run
    from flowbelief.experiments.systems import main
    main(f"{__file__}:Pendulum", __doc__)
