"""A pendulum's trajectories made by hand, for the tests of circular targets: its angle
``theta`` (radians, unwrapped: it runs past +-pi when the pendulum turns over) is named in
``metadata["angles"]``; observed as ``obs_theta`` (the noisy wrapped angle, which would be
the target's reference were it not circular) and ``cos_theta``."""

from __future__ import annotations

import numpy as np

from flowbelief.data.trajectories import TrajectoryDataset

STEP = 0.1  # seconds between points


def pendulum(count: int = 200, length: int = 12, seed: int = 0, angles: bool = True
             ) -> TrajectoryDataset:
    """``count`` trajectories of ``length`` points of a frictionless pendulum (``theta'' =
    -sin theta``, Euler steps), started anywhere with speeds that often turn it over;
    ``angles``: whether ``metadata["angles"]`` names ``theta``."""
    rng = np.random.default_rng(seed)
    theta = np.empty((count, length))
    omega = np.empty((count, length))
    theta[:, 0] = rng.uniform(-np.pi, np.pi, count)
    omega[:, 0] = rng.normal(0.0, 2.0, count)
    for k in range(1, length):
        omega[:, k] = omega[:, k - 1] - STEP * np.sin(theta[:, k - 1]) \
            + rng.normal(0.0, 0.05, count)
        theta[:, k] = theta[:, k - 1] + STEP * omega[:, k]
    seen = np.angle(np.exp(1j * (theta + rng.normal(0.0, 0.05, theta.shape))))
    observations = np.stack([seen, np.cos(theta) + rng.normal(0.0, 0.05, theta.shape)], -1)
    return TrajectoryDataset(
        times=np.tile(np.arange(length) * STEP, count),
        states=np.stack([theta, omega], -1).reshape(-1, 2),
        observations=observations.reshape(-1, 2),
        offsets=np.arange(count + 1) * length,
        state_names=("theta", "omega"), observation_names=("obs_theta", "cos_theta"),
        metadata={"angles": ["theta"]} if angles else {})
