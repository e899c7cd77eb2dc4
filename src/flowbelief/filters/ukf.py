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

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from torch.distributions import Categorical, Distribution, MixtureSameFamily, MultivariateNormal

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.vehicle.simulator import VehicleConfig

__all__ = [
    "BatchedUKF",
    "Schedule",
    "UKFBaseline",
    "check_number",
    "gap_log_probs",
    "gaussian",
    "gaussian_mixture",
    "model_times",
    "robust_cholesky",
    "vehicle_jacobian",
    "vehicle_transition",
]

TIME_TOLERANCE = 1e-3  # in steps: context times must lie this close to a multiple of dt


# --- the vehicle model as vectorized functions ---------------------------------------------
def model_times(vehicle: VehicleConfig) -> np.ndarray:
    """The simulator's time grid ``(steps + 1,)``, accumulated by repeated ``+ dt`` (float64).

    The bimodal switch compares these accumulated times with ``switch_time``, exactly as the
    simulator does (so transition 55, at ``t = 5.4999...``, is still before the switch).
    """
    times = np.empty(vehicle.steps + 1)
    t = 0.0
    for k in range(vehicle.steps + 1):
        times[k] = t
        t = t + vehicle.dt
    return times


def vehicle_transition(vehicle: VehicleConfig, times: np.ndarray, state: np.ndarray,
                       k: int | np.ndarray, psi: float | np.ndarray) -> np.ndarray:
    """One noise-free step of the bicycle model (the process noise is added by the caller).

    Args:
        vehicle: the model parameters.
        times: ``(steps + 1,)`` the time grid from ``model_times``.
        state: ``[..., 5]`` states ``(x, y, theta, v, phi)`` at step ``k`` (m, rad, m/s, rad).
        k: the step index, an int or an integer array broadcastable to ``state[..., 0]``.
        psi: the branch, broadcastable to ``state[..., 0]`` (ignored for the unimodal
            scenario and before the switch).

    Returns:
        ``[..., 5]`` the state at step ``k + 1``.
    """
    x, y, theta, v, phi = np.moveaxis(state, -1, 0)
    dt = vehicle.dt
    t = times[k]
    if vehicle.variant == "paper-text":
        turn = v * phi
    else:
        turn = v * np.tan(phi) / vehicle.wheel_base
    if vehicle.scenario == "bimodal":
        sign = np.where(t < vehicle.switch_time, 1.0, psi)
    else:
        sign = 1.0
    increment = sign * dt * vehicle.c1 * np.cos(vehicle.c2 * t)
    return np.stack([x + dt * v * np.cos(theta), y + dt * v * np.sin(theta),
                     theta + dt * turn, v, phi + increment], axis=-1)


def vehicle_jacobian(vehicle: VehicleConfig, state: np.ndarray) -> np.ndarray:
    """``[..., 5, 5]`` the Jacobian of ``vehicle_transition`` with respect to the state.

    It does not depend on the step or the branch (they enter additively through ``phi``).
    """
    _, _, theta, v, phi = np.moveaxis(state, -1, 0)
    dt = vehicle.dt
    jac = np.zeros(state.shape + (5,))
    jac[..., 0, 0] = jac[..., 1, 1] = jac[..., 2, 2] = jac[..., 3, 3] = jac[..., 4, 4] = 1.0
    c, s = np.cos(theta), np.sin(theta)
    jac[..., 0, 2] = -dt * v * s
    jac[..., 0, 3] = dt * c
    jac[..., 1, 2] = dt * v * c
    jac[..., 1, 3] = dt * s
    if vehicle.variant == "paper-text":
        jac[..., 2, 3] = dt * phi
        jac[..., 2, 4] = dt * v
    else:
        jac[..., 2, 3] = dt * np.tan(phi) / vehicle.wheel_base
        jac[..., 2, 4] = dt * v / (np.cos(phi) ** 2 * vehicle.wheel_base)
    return jac


# --- from a Batch to a schedule of steps ---------------------------------------------------
@dataclass
class Schedule:
    """Which observation each history has at which step, and where its target lies.

    Attributes:
        steps: the last step of the time grid (``150``); steps are ``0..steps``.
        obs_step: ``[B, L]`` int64 step of each context observation, ``-1`` beyond lengths.
        obs: ``[B, L, M]`` observations (m), zeros beyond lengths.
        lengths: ``[B]`` number of observations per history (0 allowed when the target step
            is known, e.g. the temporal task).
        target: ``[B]`` the target's step, or ``-1`` when it is the next kept point after the
            last observation at an unknown gap (the history task).
    """

    steps: int
    obs_step: np.ndarray
    obs: np.ndarray
    lengths: np.ndarray
    target: np.ndarray

    def __post_init__(self) -> None:
        self.obs_step = np.asarray(self.obs_step, dtype=np.int64)
        self.obs = np.asarray(self.obs, dtype=np.float64)
        self.lengths = np.asarray(self.lengths, dtype=np.int64)
        self.target = np.asarray(self.target, dtype=np.int64)
        b = self.lengths.shape[0]
        if self.obs_step.ndim != 2 or self.obs_step.shape[0] != b:
            raise ValueError(f"obs_step must have shape [{b}, L], got {self.obs_step.shape}")
        if self.obs.ndim != 3 or self.obs.shape[:2] != self.obs_step.shape:
            raise ValueError(f"obs must have shape {self.obs_step.shape + ('M',)}, "
                             f"got {self.obs.shape}")
        if self.target.shape != (b,):
            raise ValueError(f"target must have shape [{b}], got {self.target.shape}")
        if b == 0:
            raise ValueError("the batch is empty")
        width = self.obs_step.shape[1]
        if np.any(self.lengths < 0) or np.any(self.lengths > width):
            raise ValueError(f"lengths must lie in [0, {width}], got {self.lengths.tolist()}")
        valid = np.arange(width) < self.lengths[:, None]
        steps = np.where(valid, self.obs_step, 0)
        if np.any((steps < 0) | (steps > self.steps)):
            raise ValueError(f"observation steps must lie in [0, {self.steps}]")
        if np.any(np.diff(steps, axis=1)[valid[:, 1:]] <= 0):
            raise ValueError("observation times must increase strictly within a history")
        self.obs_step = np.where(valid, self.obs_step, -1)
        last = self.last
        unknown = self.target < 0
        if np.any(unknown & (self.lengths == 0)):
            raise ValueError("a history with an unknown target time needs an observation")
        if np.any(unknown & (last >= self.steps)):
            raise ValueError("the last observation is at the end of the trajectory: there is "
                             "no next kept point to predict")
        known = ~unknown
        if np.any(known & ((self.target < last) | (self.target > self.steps))):
            raise ValueError(f"target steps must lie between the last observation and "
                             f"{self.steps}")

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def last(self) -> np.ndarray:
        """``[B]`` step of the last observation (``-1`` where there is none)."""
        idx = np.maximum(self.lengths - 1, 0)
        last = self.obs_step[np.arange(len(self)), idx]
        return np.where(self.lengths > 0, last, -1)

    @property
    def end(self) -> np.ndarray:
        """``[B]`` the last step a filter must reach (the target, or the grid's end)."""
        return np.where(self.target >= 0, self.target, self.steps)

    @property
    def obs_at(self) -> np.ndarray:
        """``[B, steps + 1]`` index into ``obs`` of the observation at each step, or -1."""
        table = np.full((len(self), self.steps + 1), -1, dtype=np.int64)
        rows, cols = np.nonzero(self.obs_step >= 0)
        table[rows, self.obs_step[rows, cols]] = cols
        return table

    def take(self, rows: np.ndarray) -> Schedule:
        """The schedule of the histories ``rows``."""
        return Schedule(self.steps, self.obs_step[rows], self.obs[rows], self.lengths[rows],
                        self.target[rows])

    @classmethod
    def from_batch(cls, batch: Batch, vehicle: VehicleConfig, task: TaskConfig) -> Schedule:
        """Read a task ``Batch`` (physical units) into steps of the vehicle's time grid.

        Raises:
            ValueError: the batch does not fit the task (shapes, times off the grid, ...).
        """
        context = torch.as_tensor(batch.context).detach().double().cpu().numpy()
        lengths = torch.as_tensor(batch.lengths).detach().cpu().numpy().astype(np.int64)
        if context.ndim != 3 or lengths.shape != (context.shape[0],):
            raise ValueError(f"expected context [B, T, F] and lengths [B], got "
                             f"{context.shape} and {lengths.shape}")
        b, width, features = context.shape
        if task.kind == "temporal":
            if features != 1 or width < 1:
                raise ValueError(f"the temporal task needs a context [B, 1, 1] holding the "
                                 f"time, got {context.shape}")
            target = _to_steps(context[:, 0, 0], vehicle, "context time")
            return cls(vehicle.steps, np.full((b, 1), -1), np.zeros((b, 1, 2)),
                       np.zeros(b, dtype=np.int64), target)
        if features != 3:
            raise ValueError(f"the {task.kind} task needs context features (obs_x, obs_y, t), "
                             f"got {features} features")
        if np.any(lengths < 1) or np.any(lengths > width):
            raise ValueError(f"lengths must lie in [1, {width}], got {lengths.tolist()}")
        valid = np.arange(width) < lengths[:, None]
        steps = np.where(valid, _to_steps(np.where(valid, context[..., 2], 0.0), vehicle,
                                          "context time"), -1)
        obs = np.where(valid[..., None], context[..., :2], 0.0)
        last = steps[np.arange(b), lengths - 1]
        if task.kind == "filter":
            target = last
        elif task.known_time:
            if batch.query is None:
                raise ValueError("known_time: the batch needs query [B, 1] holding the "
                                 "target time")
            query = torch.as_tensor(batch.query).detach().double().cpu().numpy()
            if query.shape != (b, 1):
                raise ValueError(f"query must have shape [{b}, 1], got {query.shape}")
            target = _to_steps(query[:, 0], vehicle, "target time")
            if np.any(target <= last):
                raise ValueError("the target time must come after the last observation")
        else:
            target = np.full(b, -1)
        return cls(vehicle.steps, steps, obs, lengths, target)


def _to_steps(times: np.ndarray, vehicle: VehicleConfig, what: str) -> np.ndarray:
    ratio = np.asarray(times, dtype=np.float64) / vehicle.dt
    steps = np.round(ratio)
    # float32 times carry ~1e-7 relative error: allow that beside the grid tolerance
    if not np.all(np.isfinite(ratio)) or np.any(np.abs(ratio - steps) > TIME_TOLERANCE):
        raise ValueError(f"every {what} must be a multiple of dt = {vehicle.dt} s")
    if np.any(steps < 0) or np.any(steps > vehicle.steps):
        raise ValueError(f"every {what} must lie in [0, {vehicle.horizon}] s")
    return steps.astype(np.int64)


def gap_log_probs(last: np.ndarray, steps: int, keep_prob: float) -> np.ndarray:
    """Log-probabilities of the gap to the next kept point, truncated at the grid's end.

    Each state is kept independently with probability ``q = keep_prob``, so given that a next
    kept point exists, its gap ``g >= 1`` after the last observation at step ``n`` has
    probability ``q (1 - q)^(g - 1)`` normalized over ``g = 1 .. steps - n``.

    Args:
        last: ``[B]`` step of the last observation (``< steps``).
        steps: the last step of the grid.
        keep_prob: ``q`` in ``(0, 1]``.

    Returns:
        ``[B, G]`` with ``G = steps - min(last)``; column ``g - 1`` is gap ``g``; ``-inf``
        beyond each history's end. Each row's probabilities sum to one.
    """
    last = np.asarray(last, dtype=np.int64)
    if not 0.0 < keep_prob <= 1.0:
        raise ValueError(f"keep_prob must lie in (0, 1], got {keep_prob}")
    if np.any(last < 0) or np.any(last >= steps):
        raise ValueError(f"last observation steps must lie in [0, {steps - 1}]")
    gaps = np.arange(1, steps - int(last.min()) + 1)
    if keep_prob < 1.0:
        logp = math.log(keep_prob) + (gaps - 1) * math.log1p(-keep_prob)
    else:
        logp = np.where(gaps == 1, 0.0, -np.inf)
    logp = np.where(gaps[None, :] <= (steps - last)[:, None], logp[None, :], -np.inf)
    peak = logp.max(axis=1, keepdims=True)
    return logp - (peak + np.log(np.exp(logp - peak).sum(axis=1, keepdims=True)))


# --- Gaussian output ----------------------------------------------------------------------
def robust_cholesky(cov: np.ndarray, jitter: float = 0.0) -> np.ndarray:
    """Lower Cholesky factors ``[..., n, n]`` of symmetrized ``cov + jitter I``.

    Matrices that are not numerically positive definite get their eigenvalues clipped to
    ``1e-12 * max(1, largest)`` first (only those matrices; the others are untouched).
    """
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    if jitter:
        cov = cov + jitter * np.eye(cov.shape[-1])
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        pass
    flat = cov.reshape((-1,) + cov.shape[-2:]).copy()
    out = np.empty_like(flat)
    for i, matrix in enumerate(flat):
        try:
            out[i] = np.linalg.cholesky(matrix)
        except np.linalg.LinAlgError:
            values, vectors = np.linalg.eigh(matrix)
            floor = 1e-12 * max(1.0, float(values.max()))
            fixed = (vectors * np.maximum(values, floor)) @ vectors.T
            out[i] = np.linalg.cholesky(0.5 * (fixed + fixed.T))
    return out.reshape(cov.shape)


def gaussian(mean: np.ndarray, cov: np.ndarray, jitter: float = 0.0) -> MultivariateNormal:
    """A float64 ``MultivariateNormal`` from ``mean [..., D]`` and ``cov [..., D, D]``."""
    tril = robust_cholesky(np.asarray(cov, dtype=np.float64), jitter)
    return MultivariateNormal(torch.as_tensor(mean, dtype=torch.float64),
                              scale_tril=torch.as_tensor(tril))


def gaussian_mixture(logits: np.ndarray, means: np.ndarray, covs: np.ndarray,
                     jitter: float = 0.0) -> MixtureSameFamily:
    """``MixtureSameFamily(Categorical, MultivariateNormal)`` over ``K`` components, float64.

    Args:
        logits: ``[B, K]`` unnormalized log-weights (``-inf`` for absent components).
        means: ``[B, K, D]``; covs: ``[B, K, D, D]`` (absent components may hold anything
            finite).
        jitter: added to every covariance's diagonal (units squared).
    """
    logits = np.asarray(logits, dtype=np.float64)
    absent = ~np.isfinite(logits)
    means = np.where(absent[..., None], 0.0, means)
    covs = np.where(absent[..., None, None], np.eye(means.shape[-1]), covs)
    mix = Categorical(logits=torch.as_tensor(logits))
    return MixtureSameFamily(mix, gaussian(means, covs, jitter))


def _moment_match(logw: np.ndarray, means: np.ndarray, covs: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[B, D]`` and covariance ``[B, D, D]`` of the mixture ``[B, K]`` (log-weights)."""
    w = np.exp(logw - logw.max(axis=1, keepdims=True))
    w = w / w.sum(axis=1, keepdims=True)
    mean = np.einsum("bk,bkd->bd", w, means)
    diff = means - mean[:, None]
    cov = np.einsum("bk,bkij->bij", w, covs + diff[..., :, None] * diff[..., None, :])
    return mean, cov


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
        s_inv = np.linalg.inv(s)
        gain = pxz @ s_inv
        resid = z - zp
        x = x + np.einsum("bij,bj->bi", gain, resid)
        cov = cov - gain @ s @ np.swapaxes(gain, -1, -2)
        _, logdet = np.linalg.slogdet(2 * math.pi * s)
        loglik = -0.5 * (np.einsum("bi,bij,bj->b", resid, s_inv, resid) + logdet)
        return x, cov, loglik


# --- the baseline ---------------------------------------------------------------------------
BACKENDS = ("numpy", "filterpy")


class ModelBasedBaseline:
    """Config round trip shared by the model-based baselines: ``options()`` lists the
    keyword options; ``config()`` and ``from_config`` serialize and rebuild."""

    name = "baseline"
    vehicle: VehicleConfig
    task: TaskConfig

    def options(self) -> dict:  # pragma: no cover - every baseline defines it
        raise NotImplementedError

    def summary(self) -> dict:
        """What the run reports in place of a training summary: nothing for a model-based
        filter."""
        return {}

    def config(self) -> dict:
        """Plain data that ``from_config`` rebuilds this baseline from."""
        return {"baseline": self.name, "vehicle": self.vehicle.to_dict(),
                "task": self.task.to_dict(), "options": self.options()}

    @classmethod
    def from_config(cls, data: dict) -> ModelBasedBaseline:
        """Rebuild a baseline from ``config()`` output."""
        if data.get("baseline", cls.name) != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(VehicleConfig.from_dict(data["vehicle"]), TaskConfig.from_dict(data["task"]),
                   **data.get("options", {}))


class UKFBaseline(ModelBasedBaseline):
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
        >>> from flowbelief.vehicle.simulator import VehicleConfig, simulate
        >>> from flowbelief.data.tasks import TaskConfig, build_task
        >>> vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="filter")
        >>> batch = build_task(simulate(vehicle, 5, seed=1), task).batch()
        >>> belief = UKFBaseline(vehicle, task).predict(batch)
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
        check_number("alpha", alpha, low=0.0, high=1.0, low_open=True)
        check_number("beta", beta, low=0.0)
        check_number("kappa", kappa, low=-6.0, low_open=True)
        check_number("jitter", jitter, low=0.0, low_open=True)
        if psi_variance is None:
            if vehicle.scenario == "unimodal":
                psi_variance = 0.0
            else:
                psi_variance = 1.0 / 3.0 if vehicle.variant == "paper-text" else 1.0
        check_number("psi_variance", psi_variance, low=0.0)
        if not isinstance(moment_matched, bool):
            raise ValueError(f"moment_matched must be a bool, got {moment_matched!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.vehicle = vehicle
        self.task = task
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.jitter = float(jitter)
        self.psi_variance = float(psi_variance)
        self.moment_matched = moment_matched
        self.backend = backend
        self.times = model_times(vehicle)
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
        moved = vehicle_transition(self.vehicle, self.times, sigmas[..., :5], k, sigmas[..., 5])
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
        schedule = Schedule.from_batch(batch, self.vehicle, self.task)
        means, covs = self.run(schedule)
        if self.task.kind == "history" and not self.task.known_time:
            logits = gap_log_probs(schedule.last, schedule.steps, self.vehicle.keep_prob)
            if self.moment_matched:
                mean, cov = _moment_match(logits, means, covs)
                return gaussian(mean, cov)
            return gaussian_mixture(logits, means, covs)
        return gaussian(means[:, 0], covs[:, 0])

    def run(self, schedule: Schedule) -> tuple[np.ndarray, np.ndarray]:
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
        return {"alpha": self.alpha, "beta": self.beta, "kappa": self.kappa,
                "jitter": self.jitter, "psi_variance": self.psi_variance,
                "moment_matched": self.moment_matched, "backend": self.backend}


def check_number(name: str, value: object, low: float | None = None,
                 high: float | None = None, low_open: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number in the given range."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value}")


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
    def __init__(self, owner: UKFBaseline, size: int) -> None:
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
    def __init__(self, owner: UKFBaseline, size: int) -> None:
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


def _run_schedule(engine: _Engine, schedule: Schedule) -> tuple[np.ndarray, np.ndarray]:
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
