"""A linear-Gaussian state-space model with its exact (Kalman) posterior: the ground truth
that the particle filter is checked against.

Example:
    >>> import numpy as np
    >>> from flowbelief.filters.linear import LinearGaussianModel
    >>> from flowbelief.filters.time_grid import TimeGrid
    >>> model = LinearGaussianModel(np.eye(2), 0.1 * np.eye(2), np.eye(2), np.eye(2),
    ...                             np.zeros(2), steps=3)
    >>> schedule = TimeGrid(3, [[0, 1]], [[[0.0, 0.0], [1.0, 1.0]]], [2], [3])
    >>> means, covs = model.posterior(schedule)  # the position at step 3
    >>> means.shape, covs.shape
    ((1, 1, 2), (1, 1, 2, 2))
"""

from __future__ import annotations

__all__ = ["LinearGaussianModel"]

from typing import TYPE_CHECKING

import numpy as np
from filterpy.kalman import KalmanFilter

if TYPE_CHECKING:
    from flowbelief.filters.time_grid import TimeGrid


class LinearGaussianModel:
    """``x' = A x + L e``, ``y = H x + N(0, R)``, known ``x_0``: a model with an exact
    answer.

    It offers what ``run_particle_filter`` needs of a state-space model (as
    ``flowbelief.vehicle.model.VehicleModel`` does, with a single branch), and its exact
    posterior (``kalman_filter``, ``posterior``, ``log_evidence``).

    Args:
        transition_matrix: ``A`` ``(d, d)``.
        noise_factor: ``L`` ``(d, q)``; the process noise is ``L e``, ``e ~ N(0, I_q)``.
        obs_matrix: ``H`` ``(m, d)``; obs_cov: ``R`` ``(m, m)``, positive definite.
        initial: ``x_0`` ``(d,)``.
        steps: the last step of the time grid.
        target_matrix: ``T`` ``(2, d)``, the target is ``T x`` (default: ``H``, needs m = 2).
    """

    def __init__(self, transition_matrix: np.ndarray, noise_factor: np.ndarray,
                 obs_matrix: np.ndarray, obs_cov: np.ndarray, initial: np.ndarray, steps: int,
                 target_matrix: np.ndarray | None = None) -> None:
        self.transition_matrix = np.asarray(transition_matrix, dtype=np.float64)
        self.dim = self.transition_matrix.shape[0]
        self.noise_factor = np.asarray(noise_factor, dtype=np.float64)
        self.obs_matrix = np.asarray(obs_matrix, dtype=np.float64)
        self.obs_cov = np.asarray(obs_cov, dtype=np.float64)
        self.initial = np.asarray(initial, dtype=np.float64)
        self.steps = int(steps)
        self.target_matrix = (self.obs_matrix if target_matrix is None
                              else np.asarray(target_matrix, dtype=np.float64))
        d = self.dim
        if (self.transition_matrix.shape != (d, d) or self.noise_factor.shape[0] != d
                or self.obs_matrix.shape[1] != d or self.initial.shape != (d,)
                or self.target_matrix.shape != (2, d)
                or self.obs_cov.shape != (self.obs_matrix.shape[0],) * 2):
            raise ValueError("inconsistent shapes of the linear-Gaussian model")
        self.branches = np.zeros(1)
        self.branch_log_prior = np.zeros(1)

    def transition(self, state: np.ndarray, k: int | np.ndarray, branch: np.ndarray
                   ) -> np.ndarray:
        """``A x`` for states ``[..., d]``."""
        return state @ self.transition_matrix.T

    def jacobian(self, state: np.ndarray, k: int | np.ndarray, branch: np.ndarray
                 ) -> np.ndarray:
        """``A`` broadcast to ``[..., d, d]``."""
        return np.broadcast_to(self.transition_matrix, state.shape + (self.dim,))

    def kalman_filter(self) -> KalmanFilter:
        """Filterpy's Kalman filter of this model, at its (known) initial state."""
        kf = KalmanFilter(dim_x=self.dim, dim_z=self.obs_matrix.shape[0])
        kf.x, kf.P = self.initial.copy(), np.zeros((self.dim, self.dim))
        kf.F, kf.H = self.transition_matrix, self.obs_matrix
        kf.Q, kf.R = self.noise_factor @ self.noise_factor.T, self.obs_cov
        return kf

    def posterior(self, schedule: TimeGrid) -> tuple[np.ndarray, np.ndarray]:
        """The exact predictive Gaussians of the target: means ``[B, W, 2]`` and covariances
        ``[B, W, 2, 2]``, at the target step (``W = 1``) or, for targets at an unknown gap,
        at each gap ``1..W`` after the last observation."""
        last, end = schedule.last, schedule.end
        width = 1 if np.all(schedule.target >= 0) else int((self.steps - last).max())
        means = np.zeros((len(schedule), width, 2))
        covs = np.tile(np.eye(2), (len(schedule), width, 1, 1))
        obs_at = schedule.obs_at
        for i in range(len(schedule)):
            kf = self.kalman_filter()
            for k in range(end[i] + 1):
                if obs_at[i, k] >= 0:
                    kf.update(schedule.obs[i, obs_at[i, k]])
                col = 0 if schedule.target[i] >= 0 else k - last[i] - 1
                if schedule.target[i] == k or (schedule.target[i] < 0 and k > last[i]):
                    means[i, col] = self.target_matrix @ kf.x
                    covs[i, col] = self.target_matrix @ kf.P @ self.target_matrix.T
                kf.predict()
        return means, covs

    def log_evidence(self, schedule: TimeGrid) -> np.ndarray:
        """``[B]`` the exact log-likelihood of each history's observations (nats)."""
        out = np.zeros(len(schedule))
        obs_at = schedule.obs_at
        for i in range(len(schedule)):
            kf = self.kalman_filter()
            for k in range(schedule.last[i] + 1):
                if obs_at[i, k] >= 0:
                    kf.update(schedule.obs[i, obs_at[i, k]])
                    out[i] += kf.log_likelihood
                kf.predict()
        return out

