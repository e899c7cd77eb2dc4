"""The unscented Kalman filter baseline, and the model helpers both baselines share.

The UKF is model-aware: its state is ``(x, y, theta, v, phi, psi)`` with the bimodal branch
``psi`` as an extra state (prior mean 0, variance 1: the moments of the discrete
``psi in {-1, +1}``; paper-text variant: variance 1/3, the moments of ``U[-1, 1]``), the
true process noise (``sigma_v`` on ``v``, ``sigma_phi`` on ``phi``, plus a tiny jitter on
every state for numerical stability) and a measurement update at each observation. It
starts from the known initial state at ``t = 0`` and predicts step by step (``dt``); a
context restricted to its last ``K`` points (``task.window``) is handled the same way:
the filter propagates the known initial state without measurements up to the first
context point (that *is* the prior at that time) and only then starts updating.

Tasks and what the UKF returns (physical units, metres):

- ``filter``: the filtered position at the last observation (a Gaussian).
- ``history`` with ``known_time``: the prediction at the target time (a Gaussian).
- ``history``: the time of the next kept point is unknown; its gap ``g >= 1`` (steps after
  the last observation) has probability proportional to ``q (1 - q)^(g - 1)``
  (``q = keep_prob``), truncated at the end of the trajectory. The belief is the Gaussian
  mixture over gaps of the predictions at each gap (``moment_matched=True``: its moment
  matched single Gaussian).
- ``temporal``: the prediction at the time ``t`` of the context, no measurement.

``BatchedUKF`` is filterpy's ``UnscentedKalmanFilter`` algorithm (Merwe scaled sigma
points from ``filterpy.kalman.MerweScaledSigmaPoints``, sigma points redrawn after each
predict, the same unscented transform and update) vectorized over a batch of independent
filters; the tests check it against filterpy's own class step by step, and against the
closed-form Kalman filter on a linear-Gaussian model. ``backend="filterpy"`` runs filterpy's
class itself, one filter per history (slow; for checking).

References:
    Wan, van der Merwe. The unscented Kalman filter for nonlinear estimation (2000).
    Labbe. FilterPy, https://github.com/rlabbe/filterpy
"""

from __future__ import annotations

__all__ = [
    "BatchedUKF",
    "UnscentedFilter",
    "UKFOptions",
    "build_ukf",
    "load_ukf",
]

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.filters.classical import (
    ClassicalEstimator,
    ModelBasedFilter,
    build_model_based,
    load_classical,
)
from flowbelief.filters.gaussian import (
    gaussian,
    gaussian_mixture,
    kalman_update,
    moment_match,
    robust_cholesky,
)
from flowbelief.filters.system_kalman import SystemKalmanFilter
from flowbelief.filters.system_model import is_system_record, system_options
from flowbelief.filters.time_grid import TimeGrid, gap_log_probs
from flowbelief.registry import Spec
from flowbelief.validation import check_number
from flowbelief.vehicle.model import VehicleConfig, VehicleModel


# --- filterpy's UKF, vectorized over a batch ----------------------------------------------
class BatchedUKF:
    """filterpy's unscented Kalman filter for a batch of ``B`` independent filters.

    Each ``predict`` draws Merwe scaled sigma points from ``(x, P)``, passes them through
    ``fx`` and recombines them with the unscented transform plus ``Q``; each ``update``
    draws sigma points from the prior, passes them through ``hx`` and applies the Kalman
    update, as ``filterpy.kalman.UnscentedKalmanFilter`` does (sigma points from the
    upper Cholesky factor of ``(lambda + n) P``).

    Args:
        points: the sigma-point parameters and weights (``Wm``, ``Wc``, ``alpha``,
            ``kappa``, ``n``).
        fx: ``fx(sigmas [B, 2n+1, n], **fx_args) -> [B, 2n+1, n]``.
        hx: ``hx(sigmas [B, 2n+1, n]) -> [B, 2n+1, m]``.
    """

    def __init__(self, points: MerweScaledSigmaPoints, fx: Callable[..., np.ndarray],
                 hx: Callable[[np.ndarray], np.ndarray]) -> None:
        self.points = points
        self.fx = fx
        self.hx = hx
        self.n = int(points.n)
        self.wm = np.asarray(points.Wm, dtype=np.float64)
        self.wc = np.asarray(points.Wc, dtype=np.float64)
        self.scale = float(points.alpha) ** 2 * (self.n + float(points.kappa))  # lambda + n

    def sigma_points(self, x: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """``[B, 2n+1, n]``: ``x``, then ``x + U[k]``, then ``x - U[k]`` (rows of ``U``)."""
        lower = robust_cholesky(self.scale * cov)
        rows = np.swapaxes(lower, -1, -2)  # rows of the upper factor U = L^T
        return np.concatenate([x[:, None], x[:, None] + rows, x[:, None] - rows], axis=1)

    def transform(self, sigmas: np.ndarray, noise: np.ndarray | float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The unscented transform: mean ``[B, d]`` and covariance ``[B, d, d]`` (+ noise)."""
        mean = np.einsum("k,bkd->bd", self.wm, sigmas)
        diff = sigmas - mean[:, None]
        cov = np.einsum("k,bki,bkj->bij", self.wc, diff, diff) + noise
        return mean, cov

    def predict(self, x: np.ndarray, cov: np.ndarray, noise: np.ndarray, **fx_args: object
                ) -> tuple[np.ndarray, np.ndarray]:
        """Prior ``(x [B, n], P [B, n, n])`` one step later, process noise ``Q`` ``[n, n]``."""
        return self.transform(self.fx(self.sigma_points(x, cov), **fx_args), noise)

    def update(self, x: np.ndarray, cov: np.ndarray, z: np.ndarray, noise: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Posterior after measurements ``z [B, m]`` with noise ``R [m, m]``.

        Returns:
            ``x [B, n]``, ``P [B, n, n]`` and the log-likelihood ``[B]`` of ``z`` (nats).
        """
        sigmas = self.sigma_points(x, cov)
        sigmas_h = self.hx(sigmas)
        zp, s = self.transform(sigmas_h, noise)
        pxz = np.einsum("k,bki,bkj->bij", self.wc, sigmas - x[:, None], sigmas_h - zp[:, None])
        return kalman_update(x, cov, z - zp, pxz, s)


# --- the baseline ---------------------------------------------------------------------------
BACKENDS = ("numpy", "filterpy")
SYSTEM_OPTIONS = ("alpha", "beta", "kappa", "jitter")  # the options of a system's UKF


@dataclass(frozen=True)
class UKFOptions:
    """The UKF's options (``[model.options]``, and ``UnscentedFilter``'s keywords), checked
    here; see ``UnscentedFilter`` for each.

    Raises:
        ValueError: a value out of its range, named.
    """

    alpha: float = 0.1
    beta: float = 2.0
    kappa: float = 0.0
    jitter: float = 1e-10
    psi_variance: float | None = None
    moment_matched: bool = False
    backend: str = "numpy"

    def __post_init__(self) -> None:
        check_number("alpha", self.alpha, low=0.0, high=1.0, low_open=True)
        check_number("beta", self.beta, low=0.0)
        check_number("kappa", self.kappa, low=-6.0, low_open=True)
        check_number("jitter", self.jitter, low=0.0, low_open=True)
        if self.psi_variance is not None:
            check_number("psi_variance", self.psi_variance, low=0.0)
        if not isinstance(self.moment_matched, bool):
            raise ValueError(f"moment_matched must be a bool, got {self.moment_matched!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")


class UnscentedFilter(ModelBasedFilter):
    """Model-aware unscented Kalman filter over ``(x, y, theta, v, phi, psi)``.

    Args:
        vehicle: the true model (the dataset's ``VehicleConfig``).
        task: the task (``history``, with or without ``known_time``; ``filter``;
            ``temporal``); the target must be ``("x", "y")``.
        alpha, beta, kappa: Merwe sigma-point parameters (``0 < alpha <= 1``,
            ``beta >= 0``, ``kappa > -6``).
        jitter: variance added each step to every state's process noise and to the
            initial covariance (units squared), for numerical stability (``> 0``).
        psi_variance: prior variance of ``psi`` (default: 1 for the published bimodal
            scenario, 1/3 for the paper-text one, 0 for unimodal), ``>= 0``.
        moment_matched: history task with unknown time: return the single Gaussian with
            the moments of the mixture over gaps instead of the mixture.
        backend: ``"numpy"`` (vectorized over the batch) or ``"filterpy"`` (filterpy's
            ``UnscentedKalmanFilter``, one per history; slow, for checking).

    Example:
        >>> from flowbelief.vehicle.model import VehicleConfig
        >>> from flowbelief.vehicle.simulator import simulate
        >>> from flowbelief.data.tasks import TaskConfig, build_task
        >>> vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="filter")
        >>> batch = build_task(simulate(vehicle, 5, seed=1), task).batch()
        >>> belief = UnscentedFilter(vehicle, task).predict(batch)
        >>> belief.log_prob(batch.target.double()).shape == (len(batch),)
        True
    """

    name = "ukf"

    def __init__(self, vehicle: VehicleConfig, task: TaskConfig, *, alpha: float = 0.1,
                 beta: float = 2.0, kappa: float = 0.0, jitter: float = 1e-10,
                 psi_variance: float | None = None, moment_matched: bool = False,
                 backend: str = "numpy") -> None:
        if not isinstance(vehicle, VehicleConfig):
            raise ValueError(f"vehicle must be a VehicleConfig, got {type(vehicle).__name__}")
        if not isinstance(task, TaskConfig):
            raise ValueError(f"task must be a TaskConfig, got {type(task).__name__}")
        if tuple(task.target) not in ((), ("x", "y")):  # () is the default, the position
            raise ValueError(f"the UKF predicts the position ('x', 'y'), got target "
                             f"{task.target}")
        UKFOptions(alpha, beta, kappa, jitter, psi_variance, moment_matched, backend)
        if psi_variance is None:
            if vehicle.scenario == "unimodal":
                psi_variance = 0.0
            else:
                psi_variance = 1.0 / 3.0 if vehicle.variant == "paper-text" else 1.0
        self.vehicle = vehicle
        self.task = task
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.jitter = float(jitter)
        self.psi_variance = float(psi_variance)
        self.moment_matched = moment_matched
        self.backend = backend
        self.model = VehicleModel(vehicle)
        self.points = MerweScaledSigmaPoints(6, alpha=self.alpha, beta=self.beta,
                                             kappa=self.kappa)
        self.process_noise = np.diag([0.0, 0.0, 0.0, vehicle.sigma_v ** 2,
                                      vehicle.sigma_phi ** 2, 0.0]) + self.jitter * np.eye(6)
        self.obs_noise = vehicle.obs_sigma ** 2 * np.eye(2)
        if vehicle.obs_sigma == 0:
            raise ValueError("the UKF needs observation noise (obs_sigma > 0)")
        psi0 = 1.0 if vehicle.scenario == "unimodal" else 0.0
        self.initial_mean = np.array([vehicle.x0, vehicle.y0, vehicle.theta0, vehicle.v0,
                                      vehicle.phi0, psi0])
        self.initial_cov = np.diag([0.0] * 5 + [self.psi_variance]) + self.jitter * np.eye(6)

    # --- the model as filterpy wants it ----------------------------------------------------
    def fx(self, sigmas: np.ndarray, k: int | np.ndarray) -> np.ndarray:
        """Sigma points ``[..., 6]`` at step ``k`` -> step ``k + 1`` (``psi`` unchanged)."""
        moved = self.model.transition(sigmas[..., :5], k, sigmas[..., 5])
        return np.concatenate([moved, sigmas[..., 5:]], axis=-1)

    @staticmethod
    def hx(sigmas: np.ndarray) -> np.ndarray:
        """Observed position ``[..., 2]`` of states ``[..., 6]``."""
        return sigmas[..., :2]

    # --- the contract ----------------------------------------------------------------------
    def predict(self, batch: Batch) -> Distribution:
        """The belief over the target position for each history of ``batch``.

        Args:
            batch: a task batch (context ``[B, T, 3]`` of ``(obs_x, obs_y, t)`` in metres and
                seconds, or ``[B, 1, 1]`` holding ``t`` for the temporal task).

        Returns:
            A distribution with batch shape ``[B]`` and event shape ``[2]`` (metres,
            float64): ``MultivariateNormal``, or for the history task with an unknown
            target time ``MixtureSameFamily`` over the gaps (unless ``moment_matched``).
        """
        schedule = TimeGrid.from_batch(batch, self.vehicle, self.task)
        means, covs = self.run(schedule)
        if np.any(schedule.target < 0):  # the target's time is unknown: mix over gaps
            logits = gap_log_probs(schedule.last, schedule.steps, self.vehicle.keep_prob)
            if self.moment_matched:
                mean, cov = moment_match(logits, means, covs)
                return gaussian(mean, cov)
            return gaussian_mixture(logits, means, covs)
        return gaussian(means[:, 0], covs[:, 0])

    def run(self, schedule: TimeGrid) -> tuple[np.ndarray, np.ndarray]:
        """Filter every history of ``schedule``.

        Returns:
            Position means ``[B, G, 2]`` and covariances ``[B, G, 2, 2]`` (m, m^2): at the
            target step (``G = 1``) or, for unknown targets, at each gap ``g = 1..G`` after
            the last observation (entries past a history's end are zero).
        """
        if self.backend == "filterpy":
            engine: _Engine = _FilterpyEngine(self, len(schedule))
        else:
            engine = _NumpyEngine(self, len(schedule))
        return _run_schedule(engine, schedule)

    def options(self) -> dict:
        """The keyword options the filter was made with (saved by ``config()``)."""
        return {"alpha": self.alpha, "beta": self.beta, "kappa": self.kappa,
                "jitter": self.jitter, "psi_variance": self.psi_variance,
                "moment_matched": self.moment_matched, "backend": self.backend}


# --- driving a batch of filters along a schedule --------------------------------------------
class _Engine:
    """A batch of ``B`` UKFs over the 6-state model (numpy or filterpy implementation)."""

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        raise NotImplementedError

    def predict(self, count: int, k: int) -> None:
        raise NotImplementedError

    def position(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class _NumpyEngine(_Engine):
    def __init__(self, owner: UnscentedFilter, size: int) -> None:
        self.owner = owner
        self.ukf = BatchedUKF(owner.points, owner.fx, owner.hx)
        self.x = np.repeat(owner.initial_mean[None], size, axis=0)
        self.cov = np.repeat(owner.initial_cov[None], size, axis=0)

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        x, cov, _ = self.ukf.update(self.x[rows], self.cov[rows], z, self.owner.obs_noise)
        self.x[rows], self.cov[rows] = x, cov

    def predict(self, count: int, k: int) -> None:
        self.x[:count], self.cov[:count] = self.ukf.predict(
            self.x[:count], self.cov[:count], self.owner.process_noise, k=k)

    def position(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.x[rows, :2], self.cov[rows, :2, :2]


class _FilterpyEngine(_Engine):
    def __init__(self, owner: UnscentedFilter, size: int) -> None:
        def fx(state: np.ndarray, dt: float, k: int) -> np.ndarray:
            return owner.fx(state, k)

        self.filters = []
        for _ in range(size):
            points = MerweScaledSigmaPoints(6, alpha=owner.alpha, beta=owner.beta,
                                            kappa=owner.kappa)
            ukf = UnscentedKalmanFilter(dim_x=6, dim_z=2, dt=owner.vehicle.dt, hx=owner.hx,
                                        fx=fx, points=points)
            ukf.x = owner.initial_mean.copy()
            ukf.P = owner.initial_cov.copy()
            ukf.Q = owner.process_noise.copy()
            ukf.R = owner.obs_noise.copy()
            # filterpy updates from the sigma points of its last predict; before any
            # predict (an observation at t = 0) draw them from the initial state
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            self.filters.append(ukf)

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        for row, obs in zip(rows, z, strict=True):
            self.filters[row].update(obs)
            # a later update without predict would reuse stale sigma points: never happens
            # here (one observation per step), but keep filterpy's state consistent
            ukf = self.filters[row]
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)

    def predict(self, count: int, k: int) -> None:
        for ukf in self.filters[:count]:
            ukf.predict(k=k)

    def position(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        means = np.stack([self.filters[r].x[:2] for r in rows]) if len(rows) else np.zeros((0, 2))
        covs = (np.stack([self.filters[r].P[:2, :2] for r in rows]) if len(rows)
                else np.zeros((0, 2, 2)))
        return means, covs


def _run_schedule(engine: _Engine, schedule: TimeGrid) -> tuple[np.ndarray, np.ndarray]:
    """Drive ``engine`` (rows in the schedule's order) step by step; collect predictions."""
    order = np.argsort(-schedule.end, kind="stable")  # active rows form a prefix
    sched = schedule.take(order)
    end, last, target = sched.end, sched.last, sched.target
    obs_at = sched.obs_at
    unknown = target < 0
    width = 1 if not unknown.any() else int((sched.steps - last[unknown]).max())
    means = np.zeros((len(sched), width, 2))
    covs = np.zeros((len(sched), width, 2, 2))
    active = len(sched)
    for k in range(int(end.max()) + 1):
        while active and end[active - 1] < k:
            active -= 1
        rows = np.nonzero(obs_at[:active, k] >= 0)[0]
        if rows.size:
            engine.update(rows, sched.obs[rows, obs_at[rows, k]])
        hit = np.nonzero(target[:active] == k)[0]
        if hit.size:
            means[hit, 0], covs[hit, 0] = engine.position(hit)
        gap = np.nonzero(unknown[:active] & (last[:active] < k))[0]
        if gap.size:
            g = k - last[gap] - 1
            means[gap, g], covs[gap, g] = engine.position(gap)
        count = int(np.count_nonzero(end[:active] > k))
        if count:
            engine.predict(count, k)
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    return means[inverse], covs[inverse]


def build_ukf(spec: Spec, data: TaskData, standardizer: Standardizer,
              vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
              ) -> ClassicalEstimator:
    """The UKF with the dataset's true model for the task ``data`` (the registry's builder;
    ``spec.options`` read as ``UKFOptions``): the vehicle's, or a system's
    (``system_kalman``)."""
    if not is_system_record(vehicle):
        return build_model_based("ukf", UnscentedFilter, UKFOptions, spec.options, data,
                                 standardizer, vehicle)
    values = system_options("ukf", UKFOptions, spec.options, SYSTEM_OPTIONS)
    return ClassicalEstimator("ukf", SystemKalmanFilter(vehicle, data.config, "ukf", **values),
                              standardizer)


def load_ukf(checkpoint: dict, standardizer: Standardizer | None = None) -> ClassicalEstimator:
    """The UKF saved as ``checkpoint`` (the registry's loader)."""
    made = (SystemKalmanFilter.from_config if "model" in checkpoint["config"]
            else UnscentedFilter.from_config)
    return load_classical("ukf", made, checkpoint, standardizer)
