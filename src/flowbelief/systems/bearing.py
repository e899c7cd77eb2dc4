"""Bearing-only tracking of a constant-turn target from a moving observer.

State ``(px, py, vx, vy, turn)``: the target's position (m), velocity (m/s) and turn rate
(rad/s). One step of ``dt`` seconds is the exact constant-turn motion plus independent
Gaussian noise (``sin(w dt) / w`` and ``(1 - cos(w dt)) / w`` written through ``sinc``, so
a straight path, ``w = 0``, is no special case)::

    p' = p + [[s, -c], [c, s]] v,  v' = R(w dt) v,  w' = w,
    s = sin(w dt) / w,  c = (1 - cos(w dt)) / w

The observer circles the origin (radius ``observer_radius``, period ``observer_period``),
a known path: its bearing to the target, ``atan2(py - oy, px - ox)`` plus
``N(0, bearing_std^2)``, is circular. Range is never measured, so the belief is
banana-shaped along the line of sight until the observer's motion resolves it: the
classic case where a linearizing filter fails.
"""

from __future__ import annotations

__all__ = ["BearingOnly"]

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from flowbelief.systems.base import GaussianSystem


@dataclass
class BearingOnly(GaussianSystem):
    """The bearing-only tracking system (SI units)."""

    initial_range: float = 20.0
    initial_position_std: float = 4.0
    initial_speed_std: float = 1.0
    initial_turn_std: float = 0.1
    position_std: float = 0.05
    velocity_std: float = 0.1
    turn_std: float = 0.01
    bearing_std: float = 0.02
    observer_radius: float = 5.0
    observer_period: float = 20.0

    state_names = ("px", "py", "vx", "vy", "turn")
    observation_names = ("bearing",)
    angles = ("bearing",)
    units = {"px": "m", "py": "m", "vx": "m/s", "vy": "m/s", "turn": "rad/s",
             "bearing": "rad"}

    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """The target near ``(initial_range, 0)``, velocity and turn rate normal."""
        noise = torch.randn(n, 5, generator=generator, dtype=torch.float64)
        scale = torch.tensor([self.initial_position_std] * 2 + [self.initial_speed_std] * 2
                             + [self.initial_turn_std], dtype=torch.float64)
        return noise * scale + torch.tensor([self.initial_range, 0.0, 0.0, 0.0, 0.0],
                                            dtype=torch.float64)

    def observer(self, t: float | Tensor) -> Tensor:
        """``[..., 2]`` the observer's position at ``t``."""
        phase = 2 * math.pi * torch.as_tensor(t, dtype=torch.float64) / self.observer_period
        return self.observer_radius * torch.stack([torch.cos(phase), torch.sin(phase)], -1)

    def transition_mean(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """The exact constant-turn step."""
        px, py, vx, vy, w = x.unbind(-1)
        angle = w * dt
        s = dt * torch.sinc(angle / math.pi)                            # sin(w dt) / w
        c = dt * torch.sin(angle / 2) * torch.sinc(angle / (2 * math.pi))  # (1 - cos) / w
        cos, sin = torch.cos(angle), torch.sin(angle)
        return torch.stack([px + s * vx - c * vy, py + c * vx + s * vy,
                            cos * vx - sin * vy, sin * vx + cos * vy, w], dim=-1)

    def _step_std(self, dt: float) -> Tensor:
        return torch.tensor([self.position_std] * 2 + [self.velocity_std] * 2
                            + [self.turn_std], dtype=torch.float64) * dt ** 0.5

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float) -> Tensor:
        """Independent noise per component, variance proportional to ``dt``."""
        return torch.diag(self._step_std(dt) ** 2)

    def observation_mean(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n, 1]`` the noise-free bearing from the observer."""
        offset = x[..., :2] - self.observer(t)
        return torch.atan2(offset[..., 1], offset[..., 0])[..., None]

    def observation_noise(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``bearing_std^2``."""
        return torch.full((1, 1), self.bearing_std ** 2, dtype=torch.float64)
