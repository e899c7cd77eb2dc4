"""The unscented and the extended Kalman filter of any system with a Gaussian description
(``transition_mean``, ``process_noise``, ``observation_mean``, ``observation_noise``).

Both start from the initial state's moments (``system_model.initial_moments``) at ``t = 0``,
predict every ``dt`` and update at each observation, batched over histories (float64
torch). Angles are circular throughout: sigma-point means of angles are circular means,
deviations and innovations (bearings too) are wrapped, the state's angles are wrapped after
every predict and update, and the belief is a ``WrappedNormal``.

- ``ukf``: Merwe scaled sigma points (filterpy's ``MerweScaledSigmaPoints`` weights), the
  sigma points redrawn after each predict, as filterpy's ``UnscentedKalmanFilter``.
- ``ekf``: Jacobians of the mean functions by ``torch.func.jacrev`` of the row sum (rows
  are independent), the Joseph-free textbook update.

Tasks: ``filter`` (the state at the last observation), ``history`` with ``known_time``
(the prediction at the target time), ``temporal`` (the prediction at the context's time,
no observation). A history task with an unknown target time is refused (the vehicle's
filters mix over the gap; these do not yet). A system with known inputs: the filter task
only (each predict takes the input recorded with the step it reaches,
``SystemFilter.split``).

References:
    Wan, van der Merwe. The unscented Kalman filter for nonlinear estimation (2000).
    Thrun, Burgard, Fox. Probabilistic Robotics (2005), ch. 3.
"""

from __future__ import annotations

__all__ = ["SystemKalmanFilter"]

import torch
from filterpy.kalman import MerweScaledSigmaPoints
from torch import Tensor
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.filters.system_model import (
    SystemFilter,
    WrappedNormal,
    initial_moments,
    psd_cholesky,
)
from flowbelief.filters.time_grid import TimeGrid
from flowbelief.schema import ConfigError
from flowbelief.systems.base import wrap_angle

METHODS = ("ukf", "ekf")


def _circular_mean(points: Tensor, weights: Tensor, angles: Tensor) -> Tensor:
    """``[B, D]`` the weighted mean of ``points`` ``[B, K, D]`` (``weights`` ``[K]``),
    circular on ``angles``."""
    mean = torch.einsum("k,bkd->bd", weights, points)
    if bool(angles.any()):
        sin = torch.einsum("k,bkd->bd", weights, torch.sin(points))
        cos = torch.einsum("k,bkd->bd", weights, torch.cos(points))
        mean = torch.where(angles, torch.atan2(sin, cos), mean)
    return mean


def _deviations(points: Tensor, mean: Tensor, angles: Tensor) -> Tensor:
    """``points - mean`` with wrapped angles."""
    diff = points - mean
    return torch.where(angles, wrap_angle(diff), diff) if bool(angles.any()) else diff


def check_task(task: TaskConfig, what: str) -> None:
    """Refuse a task the system filters do not answer (``ConfigError``)."""
    if task.time_unknown:
        raise ConfigError(f"the {what} of a system answers the filter, temporal and "
                          "known-time history tasks; this task's target time is unknown "
                          "(set task.known_time = true)")
    if task.joint_steps is not None:
        raise ConfigError(f"the {what} of a system does not predict joint trajectories")


class SystemKalmanFilter(SystemFilter):
    """The UKF or EKF of a system (see the module docstring).

    Args:
        model: ``{"system": record, "schedule": ...}`` (``system_model.true_model``).
        task: the task; its target columns must be states of the system.
        method: ``ukf`` or ``ekf``.
        alpha, beta, kappa: Merwe sigma-point parameters (``ukf``).
        jitter: added to every predicted covariance's diagonal (numerical stability).

    Raises:
        ConfigError: a system without a Gaussian description, or an unsupported task.
    """

    def __init__(self, model: dict, task: TaskConfig, method: str = "ukf", alpha: float = 0.1,
                 beta: float = 2.0, kappa: float = 0.0, jitter: float = 1e-10) -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.name = method
        super().__init__(model, task)
        if not self.system.gaussian:
            raise ConfigError(
                f"model.kind = {method!r} needs the Gaussian description of {self.system.name} "
                "(transition_mean, process_noise, observation_mean, observation_noise); the "
                "particle filter (pf) needs only transition_log_prob")
        check_task(task, method)
        self.method, self.alpha, self.beta, self.kappa, self.jitter = (method, alpha, beta,
                                                                      kappa, jitter)
        points = MerweScaledSigmaPoints(self.system.state_dim, alpha, beta, kappa)
        self.wm = torch.as_tensor(points.Wm, dtype=torch.float64)
        self.wc = torch.as_tensor(points.Wc, dtype=torch.float64)
        self.spread = alpha ** 2 * (self.system.state_dim + kappa)  # n + lambda

    @classmethod
    def from_config(cls, data: dict) -> SystemKalmanFilter:
        """Rebuild from ``config()`` (either method)."""
        if data.get("baseline") not in METHODS:
            raise ValueError(f"not a ukf or ekf configuration: {data.get('baseline')!r}")
        return cls(data["model"], TaskConfig.from_dict(data["task"]),
                   method=data["baseline"], **data.get("options", {}))

    def options(self) -> dict:
        """The keyword options (saved by ``config()``)."""
        return {"alpha": self.alpha, "beta": self.beta, "kappa": self.kappa,
                "jitter": self.jitter}

    # --- one step -------------------------------------------------------------------------
    def _sigma_points(self, mean: Tensor, cov: Tensor) -> Tensor:
        """``[B, 2 Dx + 1, Dx]`` Merwe's sigma points."""
        root = psd_cholesky(self.spread * cov).transpose(-1, -2)  # rows: U of U^T U
        return torch.cat([mean[:, None], mean[:, None] + root, mean[:, None] - root], dim=1)

    def _jacobian(self, function: str, mean: Tensor, *args: object) -> Tensor:
        """``[B, out, Dx]`` the Jacobian of the raw system's ``function`` at each row."""
        raw = getattr(self.system.system, function)
        with torch.inference_mode(False), torch.enable_grad():  # evaluation runs in inference
            point = mean.clone()
            args = tuple(a.clone() if isinstance(a, Tensor) else a for a in args)
            jac = torch.func.jacrev(lambda x: raw(x, *args).sum(0))(point)  # [out, B, Dx]
        if not torch.isfinite(jac).all():
            raise ConfigError(f"{self.system.name}.{function}() has a non-finite Jacobian")
        return jac.permute(1, 0, 2)

    def _predict(self, mean: Tensor, cov: Tensor, t: float, dt: float,
                 u: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One predict over ``dt`` from ``t`` (``u`` ``[B, Du]``: the step's inputs)."""
        angles = self.system.state_angles
        noise = self.system.process_noise(mean, t, dt, u)
        if self.method == "ekf":  # the raw system is called without u where it has none
            jac = self._jacobian("transition_mean", mean, t, dt, *(() if u is None else (u,)))
            new = self.system.transition_mean(mean, t, dt, u)
            cov = jac @ cov @ jac.transpose(-1, -2) + noise
        else:
            sigmas = self._sigma_points(mean, cov)
            b, k, d = sigmas.shape
            spread = None if u is None else u.repeat_interleave(k, 0)
            moved = self.system.transition_mean(sigmas.reshape(b * k, d), t, dt,
                                                spread).reshape(b, k, d)
            new = _circular_mean(moved, self.wm, angles)
            dev = _deviations(moved, new[:, None], angles)
            cov = torch.einsum("k,bki,bkj->bij", self.wc, dev, dev) + noise
        new = torch.where(angles, wrap_angle(new), new)
        cov = 0.5 * (cov + cov.transpose(-1, -2)) + self.jitter * torch.eye(cov.shape[-1],
                                                                             dtype=cov.dtype)
        return new, cov

    def _update(self, mean: Tensor, cov: Tensor, z: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        angles, z_angles = self.system.state_angles, self.system.observation_angles
        noise = self.system.observation_noise(mean, t)
        if self.method == "ekf":
            jac = self._jacobian("observation_mean", mean, t)
            predicted = self.system.observation_mean(mean, t)
            s = jac @ cov @ jac.transpose(-1, -2) + noise
            cross = cov @ jac.transpose(-1, -2)
        else:
            sigmas = self._sigma_points(mean, cov)
            b, k, d = sigmas.shape
            seen = self.system.observation_mean(sigmas.reshape(b * k, d),
                                                t.repeat_interleave(k)).reshape(b, k, -1)
            predicted = _circular_mean(seen, self.wm, z_angles)
            dz = _deviations(seen, predicted[:, None], z_angles)
            dx = _deviations(sigmas, mean[:, None], angles)
            s = torch.einsum("k,bki,bkj->bij", self.wc, dz, dz) + noise
            cross = torch.einsum("k,bki,bkj->bij", self.wc, dx, dz)
        innovation = _deviations(z, predicted, z_angles)
        gain = torch.linalg.solve(s, cross.transpose(-1, -2)).transpose(-1, -2)
        mean = mean + (gain @ innovation[..., None])[..., 0]
        mean = torch.where(angles, wrap_angle(mean), mean)
        cov = cov - gain @ s @ gain.transpose(-1, -2)
        root = psd_cholesky(0.5 * (cov + cov.transpose(-1, -2)))  # wrapped deviations can
        return mean, root @ root.transpose(-1, -2)  # leave it slightly indefinite

    # --- the belief -----------------------------------------------------------------------
    def run(self, grid: TimeGrid) -> tuple[Tensor, Tensor]:
        """The full state's mean ``[B, Dx]`` and covariance ``[B, Dx, Dx]`` at each
        history's target step."""
        b = len(grid)
        mean0, cov0 = initial_moments(self.system)
        mean = mean0.expand(b, -1).clone()
        cov = cov0.expand(b, -1, -1).clone()
        out_mean, out_cov = mean.clone(), cov.clone()
        obs_at = torch.as_tensor(grid.obs_at)
        obs, inputs = self.split(grid)
        end = torch.as_tensor(grid.end)
        dt = self.schedule.dt
        for k in range(int(end.max()) + 1):
            if k > 0:
                mean, cov = self._predict(mean, cov, (k - 1) * dt, dt,
                                          None if inputs is None else inputs[:, k])
            seen = obs_at[:, k] >= 0
            if bool(seen.any()):
                rows = torch.nonzero(seen)[:, 0]
                z = obs[rows, obs_at[rows, k]]
                t = torch.full((len(rows),), k * dt, dtype=torch.float64)
                mean[rows], cov[rows] = self._update(mean[rows], cov[rows], z, t)
            done = end == k
            out_mean[done], out_cov[done] = mean[done], cov[done]
        return out_mean, out_cov

    def predict(self, batch: Batch) -> Distribution:
        """The belief over the target columns for each history of ``batch`` (a
        ``WrappedNormal`` with batch shape ``[B]``, float64)."""
        grid = TimeGrid.from_batch(batch, self.schedule, self.task, self.system.recorded_dim)
        with torch.no_grad():
            mean, cov = self.run(grid)
        index = torch.as_tensor(self.targets)
        return WrappedNormal(mean[:, index], cov[:, index][:, :, index], self.target_angles)
