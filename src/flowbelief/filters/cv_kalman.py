"""A constant-velocity Kalman filter: the classical baseline for data without a known model.

Each observation column ``d`` is the noisy position of its own constant-velocity model
(white-noise acceleration; Bar-Shalom et al. 2001, sec. 6.2.2), state ``(p_d, v_d)``::

    x_{k+1} = F(dt) x_k + w_k,    F(dt) = [[1, dt], [0, 1]],
    w_k ~ N(0, q_d [[dt^3/3, dt^2/2], [dt^2/2, dt]]),
    z_k = p_d + e_k,              e_k ~ N(0, r_d),

with ``dt`` the time between observations (irregular sampling needs nothing else) and the
prior ``N((m_p, m_v), diag(s_p, s_v))`` of each trajectory's first observation. The six
parameters of every dimension (``q``, ``r`` and the prior) are fitted by maximum likelihood
on the training trajectories: the exact log-likelihood of their observations, the sum of the
innovation terms ``log N(z_k; p_k|k-1, P_k|k-1 + r)``, maximized by L-BFGS-B
(``scipy.optimize``) over log-variances with exact gradients (the filter runs in torch,
float64, batched over trajectories and dimensions). A task with a ``window`` shows
histories that start anywhere in a trajectory: they start from the spread of position and
velocity over all training points (ten times wider) instead, so the filter, like the
learned models, knows only the window. It is filterpy's ``KalmanFilter``
algorithm, written for a batch; ``backend="filterpy"`` runs filterpy's class itself, one
filter per history and dimension (slow; the tests check the two agree).

What the belief is over (physical units, a Gaussian, ``evaluate`` scores it like any
model): the ``i``-th target column belongs to one observation dimension (itself when it is
an observation column, ``obs_<name>`` or else the ``i``-th observation when it is a state);
observation targets (forecasting) get the measurement noise ``r`` added, state targets are
the noise-free position. The target time:

- ``filter`` task: the last observation's (the filtered estimate).
- ``history`` with ``known_time``: the given time; with ``horizon_seconds``: the last
  observation's time plus the horizon.
- ``history`` otherwise (the next point, or ``horizon`` steps on): its time is unknown; the
  belief is the mixture over the time gaps seen in the training data (up to ``gaps``
  equal-probability quantiles of them; one component for regular sampling).

References:
    Bar-Shalom, Li, Kirubarajan. Estimation with Applications to Tracking and Navigation
    (2001).
    Labbe. FilterPy, https://github.com/rlabbe/filterpy
"""

from __future__ import annotations

__all__ = [
    "CVKalmanFilter",
    "CVKalmanOptions",
    "CVParameters",
    "build_cv_kalman",
    "cv_filter",
    "cv_predict",
    "fit_parameters",
    "load_cv_kalman",
    "target_dims",
]

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy import optimize
from torch import Tensor
from torch.distributions import (
    Categorical,
    Distribution,
    Independent,
    MultivariateNormal,
    Normal,
)

from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.evaluation.blocks import BoundedMixture
from flowbelief.filters.classical import ClassicalEstimator, build_fitted, load_classical
from flowbelief.filters.ukf import check_number
from flowbelief.registry import Spec

BACKENDS = ("torch", "filterpy")
FIELDS = ("q", "r", "position_mean", "position_var", "velocity_mean", "velocity_var")


@dataclass(frozen=True)
class CVParameters:
    """The constant-velocity model of ``D`` observation dimensions, each field ``(D,)``.

    Attributes:
        q: white-noise acceleration intensity (units^2 / s^3).
        r: measurement noise variance (units^2).
        position_mean, position_var: prior of the first observation's position.
        velocity_mean, velocity_var: prior of the first observation's velocity (units / s).
    """

    q: tuple[float, ...]
    r: tuple[float, ...]
    position_mean: tuple[float, ...]
    position_var: tuple[float, ...]
    velocity_mean: tuple[float, ...]
    velocity_var: tuple[float, ...]

    def __post_init__(self) -> None:
        sizes = set()
        for name in FIELDS:
            values = tuple(float(v) for v in np.atleast_1d(getattr(self, name)))
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{name} must be finite, got {values}")
            if name in ("q", "r", "position_var", "velocity_var") and min(values) < 0:
                raise ValueError(f"{name} must be non-negative, got {values}")
            object.__setattr__(self, name, values)
            sizes.add(len(values))
        if len(sizes) != 1:
            raise ValueError(f"every parameter needs one value per dimension, got sizes "
                             f"{sorted(sizes)}")

    @property
    def dim(self) -> int:
        """The number of observation dimensions."""
        return len(self.q)

    def tensors(self) -> dict[str, Tensor]:
        """``{field: (D,) float64 tensor}``."""
        return {k: torch.tensor(getattr(self, k), dtype=torch.float64) for k in FIELDS}

    def take(self, dims: list[int]) -> CVParameters:
        """The parameters of dimensions ``dims`` (in that order)."""
        return CVParameters(**{k: [getattr(self, k)[d] for d in dims] for k in FIELDS})

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return {k: list(getattr(self, k)) for k in FIELDS}


# --- the filter, batched over histories and dimensions ------------------------------------
def cv_predict(state: tuple[Tensor, ...], dt: Tensor, q: Tensor) -> tuple[Tensor, ...]:
    """Predict ``state`` ``dt`` ahead (``dt`` broadcastable to the state's ``[..., D]``).

    Args:
        state: ``(p, v, P11, P12, P22)`` means and covariance entries, each ``[..., D]``.
        dt: time steps (``>= 0``).
        q: ``(D,)`` acceleration intensities.
    """
    p, v, p11, p12, p22 = state
    return (p + dt * v, v,
            p11 + 2 * dt * p12 + dt ** 2 * p22 + q * dt ** 3 / 3,
            p12 + dt * p22 + q * dt ** 2 / 2,
            p22 + q * dt)


def _update(state: tuple[Tensor, ...], z: Tensor, r: Tensor, mask: Tensor | float = 1.0
            ) -> tuple[tuple[Tensor, ...], Tensor]:
    """Measurement update with ``z [..., D]``; returns the posterior and ``log N(z)``.

    Where ``mask`` is 0 the update is a no-op and the log-likelihood 0 (padding).
    """
    p, v, p11, p12, p22 = state
    s = p11 + r
    y = (z - p) * mask
    k1, k2 = p11 * mask / s, p12 * mask / s
    keep = (r * mask + s * (1 - mask)) / s  # 1 - k1, without cancellation when P11 >> r
    loglik = -0.5 * (torch.log(2 * math.pi * s) + y * y / s) * mask
    return (p + k1 * y, v + k2 * y, p11 * keep, p12 * keep, p22 - k2 * p12), loglik


def cv_filter(times: Tensor, observations: Tensor, lengths: Tensor,
              params: dict[str, Tensor]) -> tuple[tuple[Tensor, ...], Tensor]:
    """Filter every history to its last observation.

    Args:
        times: ``[B, T]`` observation times, increasing within each history.
        observations: ``[B, T, D]`` positions (padding beyond ``lengths`` is never read).
        lengths: ``[B]`` observations per history (``>= 1``).
        params: ``CVParameters.tensors()`` (differentiable).

    Returns:
        The state at each history's last observation, ``(p, v, P11, P12, P22)`` each
        ``[B, D]``, and the log-likelihood of each history's observations ``[B, D]``.
    """
    b, t, d = observations.shape
    shape = (b, d)
    valid = torch.arange(t) < lengths[:, None]  # [B, T]
    mask = valid.to(times.dtype)[..., None]  # [B, T, 1]
    # beyond a history's end: no time passes (predict is a no-op) and nothing is observed
    step = torch.zeros_like(times)
    step[:, 1:] = torch.where(valid[:, 1:], times[:, 1:] - times[:, :-1], 0.0)
    step = step[..., None]
    state = (params["position_mean"].expand(shape), params["velocity_mean"].expand(shape),
             params["position_var"].expand(shape), torch.zeros(shape, dtype=times.dtype),
             params["velocity_var"].expand(shape))
    state, loglik = _update(state, observations[:, 0], params["r"])
    for k in range(1, int(lengths.max()) if b else 1):
        state, term = _update(cv_predict(state, step[:, k], params["q"]), observations[:, k],
                              params["r"], mask[:, k])
        loglik = loglik + term
    return state, loglik


# --- maximum likelihood -------------------------------------------------------------------
def _padded(dataset: TrajectoryDataset, columns: list[int], max_length: int | None = None
            ) -> tuple[Tensor, Tensor, Tensor]:
    """Times ``[M, T]``, observations ``[M, T, D]`` and lengths ``[M]`` of every trajectory
    (the first ``max_length`` points of each, if given)."""
    lengths = dataset.lengths if max_length is None else np.minimum(dataset.lengths,
                                                                     max_length)
    width = int(lengths.max())
    rows = dataset.offsets[:-1, None] + np.arange(width)
    valid = np.arange(width) < lengths[:, None]
    rows = np.where(valid, rows, 0)
    times = torch.as_tensor(np.where(valid, dataset.times[rows], 0.0))
    obs = dataset.observations[:, columns][rows] * valid[..., None]
    return times, torch.as_tensor(obs), torch.as_tensor(lengths)


def _initial_guess(dataset: TrajectoryDataset, columns: list[int]) -> tuple[CVParameters,
                                                                            float]:
    """Moment estimates, and the typical step ``dt``, that ``fit_parameters`` refines.

    ``q`` is the reference ``var(second differences) / dt^3`` (them as all process noise)
    and ``r`` the reference ``var(first differences) / 2`` (them as all measurement noise):
    the optimum lies below both, and ``fit_parameters`` searches a grid under them first (a
    start in the wrong place can end in the worse optimum of a straight line through noisy
    observations). The priors are the moments of the first observations and velocities.
    """
    obs = dataset.observations[:, columns]
    scale = np.maximum(obs.var(axis=0), 1e-12)
    first = obs[dataset.offsets[:-1]]
    step = np.diff(dataset.times)
    inside = np.ones(step.shape[0], dtype=bool)
    inside[dataset.offsets[1:-1] - 1] = False
    if not inside.any():  # single points only
        return CVParameters(scale, scale, first.mean(0), scale, np.zeros(len(columns)),
                            scale), 1.0
    dt = float(np.median(step[inside]))
    diff = np.diff(obs, axis=0)
    r = np.maximum(diff[inside].var(axis=0) / 2, 1e-12 * scale)
    triple = inside[:-1] & inside[1:]
    second = (diff[1:] - diff[:-1])[triple]
    q = np.maximum(second.var(axis=0) if len(second) > 1 else scale, 1e-12 * scale) / dt ** 3
    starts = dataset.offsets[:-1][dataset.lengths > 1]
    gap = (dataset.times[starts + 1] - dataset.times[starts])[:, None]
    velocity = (obs[starts + 1] - obs[starts]) / gap
    position_var = np.maximum(first.var(0), 1e-6 * scale)
    velocity_var = np.maximum(velocity.var(0), 1e-6 * scale / dt ** 2)
    return CVParameters(q, r, first.mean(0), position_var, velocity.mean(0), velocity_var), dt


def fit_parameters(dataset: TrajectoryDataset, columns: list[int] | None = None,
                   max_trajectories: int | None = 2000, max_length: int | None = 1000,
                   seed: int = 0, max_iter: int = 200) -> tuple[CVParameters, dict]:
    """Maximum-likelihood constant-velocity parameters of observation ``columns``.

    The filter steps through time, so the cost grows with the longest trajectory; a prefix
    of a trajectory is a sample of the same model, so long ones are cut for the fit.

    Args:
        dataset: the training trajectories.
        columns: observation columns (default: all).
        max_trajectories: fit on a seeded random subset of at most this many (None: all).
        max_length: fit on the first this many points of each trajectory (None: all).
        seed: the subset's seed.
        max_iter: L-BFGS-B iterations.

    Returns:
        The fitted parameters and a report: ``log_likelihood_per_point`` (the mean
        log-likelihood of an observed point, nats, all dimensions together), ``points``,
        ``trajectories``, ``fit_iterations``, ``converged``, ``seconds``.
    """
    begin = time.perf_counter()
    columns = list(range(dataset.observations.shape[1])) if columns is None else list(columns)
    if max_trajectories is not None and len(dataset) > max_trajectories:
        pick = np.random.default_rng(seed).choice(len(dataset), max_trajectories, replace=False)
        dataset = dataset.subset(np.sort(pick))
    times, obs, lengths = _padded(dataset, columns, max_length)
    guess, _ = _initial_guess(dataset, columns)
    with torch.no_grad():  # q, then r, on log grids below the references, best per dimension
        for name, grid in (("q", 10.0 ** np.linspace(-8, 0, 17)),
                           ("r", 10.0 ** np.linspace(-5, 0, 11))):
            start = guess.tensors()
            scores = np.stack([cv_filter(times, obs, lengths, {**start, name: start[name] * g}
                                         )[1].sum(0).numpy() for g in grid])
            best = grid[np.argmax(np.where(np.isfinite(scores), scores, -np.inf), axis=0)]
            guess = dataclasses.replace(guess, **{name: np.asarray(getattr(guess, name)) * best})
    points = int(lengths.sum())
    logs = ("q", "r", "position_var", "velocity_var")
    x0 = np.concatenate([np.log(np.asarray(getattr(guess, k))) if k in logs
                         else np.asarray(getattr(guess, k)) for k in FIELDS])
    d = len(columns)

    def unpack(x: Tensor) -> dict[str, Tensor]:
        parts = dict(zip(FIELDS, x.reshape(len(FIELDS), d), strict=True))
        return {k: torch.exp(v) if k in logs else v for k, v in parts.items()}

    def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
        xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        _, loglik = cv_filter(times, obs, lengths, unpack(xt))
        loss = -loglik.sum() / points
        if not torch.isfinite(loss):
            return 1e10, np.zeros_like(x)
        (grad,) = torch.autograd.grad(loss, xt)
        return float(loss.detach()), grad.numpy()

    bound = 60.0  # log-variances: e^-60 .. e^60 keeps the arithmetic finite
    x0 = np.clip(x0, -bound, bound)
    bounds = [(-bound, bound) if k in logs else (None, None)
              for k in FIELDS for _ in range(d)]
    # a relative gain below 1e-7 per iteration is far below the sampling noise of the fit
    result = optimize.minimize(objective, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                               options={"maxiter": max_iter, "ftol": 1e-7})
    with torch.no_grad():
        fitted = unpack(torch.as_tensor(result.x))
    params = CVParameters(**{k: v.numpy() for k, v in fitted.items()})
    report = {"log_likelihood_per_point": -float(result.fun), "points": points,
              "trajectories": len(dataset), "fit_iterations": int(result.nit),
              "converged": bool(result.success),
              "seconds": round(time.perf_counter() - begin, 3)}
    return params, report


# --- the baseline ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CVKalmanOptions:
    """The options of ``CVKalmanFilter.fit`` (``[model.options]``), see there.

    Raises:
        ValueError: ``gaps`` not a positive integer, or an unknown ``backend``.
    """

    gaps: int = 32
    max_trajectories: int | None = 2000
    max_length: int | None = 1000
    seed: int = 0
    max_iter: int = 200
    backend: str = "torch"

    def __post_init__(self) -> None:
        if isinstance(self.gaps, bool) or not isinstance(self.gaps, int) or self.gaps < 1:
            raise ValueError(f"gaps must be a positive integer, got {self.gaps!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")


class CVKalmanFilter:
    """Constant-velocity Kalman filter per observation dimension, noise fitted by ML.

    Build it with ``CVKalmanFilter.fit(dataset, task_data)``, or from saved parameters.

    Args:
        task: the task (``history`` or ``filter``), resolved (its target named).
        params: one ``CVParameters`` entry per observation dimension.
        observation_names: the context's observation columns, in order.
        gaps: ``(K,)`` target-time gaps after the last observation (history task with an
            unknown target time) and ``gap_weights`` ``(K,)`` their probabilities.
        window_prior: with a ``window``: ``{position_mean, position_var, velocity_mean,
            velocity_var}``, one value per observation column each, the prior of a
            history's first point (``from_task`` takes the training points' spread).
        backend: ``"torch"`` (batched) or ``"filterpy"`` (filterpy's ``KalmanFilter``, one
            per history and dimension; slow, for checking).
        fit_report: how the parameters were fitted (kept in the checkpoint).
    """

    name = "cv-kalman"

    def __init__(self, task: TaskConfig, params: CVParameters,
                 observation_names: tuple[str, ...] | list[str], *,
                 gaps: list[float] | tuple[float, ...] = (), gap_weights:
                 list[float] | tuple[float, ...] = (), window_prior: dict | None = None,
                 backend: str = "torch", fit_report: dict | None = None,
                 step: float | None = None) -> None:
        if not isinstance(task, TaskConfig):
            raise ValueError(f"task must be a TaskConfig, got {type(task).__name__}")
        self.observation_names = tuple(observation_names)
        if params.dim != len(self.observation_names):
            raise ValueError(f"{params.dim} parameter sets for {len(self.observation_names)} "
                             "observation columns")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.task = task
        self.params = params
        self.backend = backend
        self.fit_report = dict(fit_report or {})
        self.dims, self.noisy = target_dims(task, self.observation_names)
        self.window_prior = ({k: [float(x) for x in window_prior[k]] for k in FIELDS[2:]}
                             if window_prior else None)
        self.step = None if step is None else float(step)
        if task.joint_steps is not None:
            if self.step is None:
                raise ValueError("the trajectory task needs the targets' time step (step; "
                                 "from_task takes it from the task or the data)")
            check_number("step", self.step, low=0.0, low_open=True)
        self.gaps = tuple(float(g) for g in gaps)
        self.gap_weights = tuple(float(w) for w in gap_weights)
        if task.time_unknown:
            if not self.gaps or len(self.gaps) != len(self.gap_weights):
                raise ValueError("an unknown target time needs gaps and gap_weights of one "
                                 "length (fit() takes them from the training data)")
            for g in self.gaps:
                check_number("gap", g, low=0.0, low_open=True)
            if any(w < 0 for w in self.gap_weights) or not math.isclose(
                    sum(self.gap_weights), 1.0, rel_tol=1e-6):
                raise ValueError(f"gap_weights must be probabilities summing to 1, got "
                                 f"{self.gap_weights}")

    @classmethod
    def fit(cls, dataset: TrajectoryDataset, data: TaskData, *, gaps: int = 32,
            max_trajectories: int | None = 2000, max_length: int | None = 1000,
            seed: int = 0, max_iter: int = 200, backend: str = "torch") -> CVKalmanFilter:
        """Fit the noise levels and priors on the training ``dataset`` by maximum likelihood,
        and the target-time gaps on its task ``data``.

        Args:
            dataset: the training trajectories.
            data: the task built on them (``build_task``): gives the task and the gaps.
            gaps: the most mixture components for an unknown target time (``>= 1``).
            max_trajectories, max_length, seed, max_iter: see ``fit_parameters``.
            backend: see the class.
        """
        CVKalmanOptions(gaps, max_trajectories, max_length, seed, max_iter, backend)
        target_dims(data.config, data.feature_names[:-1])  # refuse before fitting
        params, report = fit_parameters(dataset, None, max_trajectories, max_length, seed,
                                        max_iter)
        return cls.from_task(dataset, data, params, gaps=gaps, backend=backend,
                             fit_report=report)

    @classmethod
    def from_task(cls, dataset: TrajectoryDataset, data: TaskData, params: CVParameters, *,
                  gaps: int = 32, backend: str = "torch", fit_report: dict | None = None
                  ) -> CVKalmanFilter:
        """The filter with given ``params`` for the task ``data`` built on ``dataset``
        (whose target-time gaps it takes; the parameters do not depend on the task)."""
        last = dataset.times[(data.starts + data.lengths - 1).numpy()]  # float64 times
        values, weights = _gap_distribution(data.target_time - last, gaps)
        prior = _spread(dataset) if data.config.window is not None else None
        step = None
        if data.config.joint_steps is not None:
            step = data.config.step_spacing(dataset)
            step = 1.0 if step is None else step  # no time step in the data at all
        return cls(data.config, params, data.feature_names[:-1], gaps=values,
                   gap_weights=weights, window_prior=prior, backend=backend,
                   fit_report=fit_report, step=step)

    # --- the contract ----------------------------------------------------------------------
    def predict(self, batch: Batch) -> Distribution:
        """The Gaussian (or mixture over time gaps) belief over the target of each history.

        Args:
            batch: context ``[B, T, O + 1]`` of ``(observations..., t)`` in physical units.

        Returns:
            Batch shape ``[B]``, event shape ``[D]`` (float64, physical units):
            ``Independent(Normal)``, or ``MixtureSameFamily`` over the time gaps.
        """
        context = torch.as_tensor(batch.context).detach().double().cpu()
        lengths = torch.as_tensor(batch.lengths).detach().cpu().long()
        o = len(self.observation_names)
        if context.ndim != 3 or context.shape[-1] != o + 1 or lengths.shape != \
                context.shape[:1]:
            raise ValueError(f"expected context [B, T, {o + 1}] (observations "
                             f"{list(self.observation_names)}, then t) and lengths [B], got "
                             f"{tuple(context.shape)} and {tuple(lengths.shape)}")
        if len(lengths) and (lengths.min() < 1 or lengths.max() > context.shape[1]):
            raise ValueError(f"lengths must lie in [1, {context.shape[1]}]")
        times = context[..., -1]
        b = context.shape[0]
        last = times[torch.arange(b), lengths - 1]
        params = self.params.take(self.dims)
        if self.task.window is not None:
            if not self.window_prior:
                raise ValueError("a task with a window needs window_prior (from_task makes it)")
            params = dataclasses.replace(params, **{k: [v[d] for d in self.dims]
                                                    for k, v in self.window_prior.items()})
        if self.backend == "filterpy":
            state = _filterpy_filter(times.numpy(), context[..., self.dims].numpy(),
                                     lengths.numpy(), params)
        else:
            state, _ = cv_filter(times, context[..., self.dims], lengths, params.tensors())
        tensors = params.tensors()
        noise = tensors["r"] * torch.tensor(self.noisy, dtype=torch.float64)
        if self.task.target_at_last_observation:
            mean, var = state[0], state[2] + noise
            return Independent(Normal(mean, var.sqrt()), 1)
        if self.task.joint_steps is not None:
            return self._trajectory(state, tensors["q"], noise)
        if self.task.known_time or self.task.seconds_ahead is not None:
            if self.task.known_time:
                if batch.query is None or tuple(batch.query.shape) != (b, 1):
                    raise ValueError(f"known_time: the batch needs query [{b}, 1] holding the "
                                     "target time")
                dt = torch.as_tensor(batch.query).double()[:, 0] - last
            else:
                dt = torch.full((b,), self.task.seconds_ahead, dtype=torch.float64)
            if bool((dt < 0).any()):
                raise ValueError("the target time must not come before the last observation")
            moved = cv_predict(state, dt[:, None], tensors["q"])
            return Independent(Normal(moved[0], (moved[2] + noise).sqrt()), 1)
        gaps = torch.tensor(self.gaps, dtype=torch.float64)
        spread = tuple(s[:, None] for s in state)  # [B, 1, D] against gaps [K, 1]
        moved = cv_predict(spread, gaps[:, None], tensors["q"])
        logits = torch.log(torch.tensor(self.gap_weights, dtype=torch.float64)).expand(b, -1)
        components = Independent(Normal(moved[0], (moved[2] + noise).sqrt()), 1)
        return BoundedMixture(Categorical(logits=logits), components)

    def _trajectory(self, state: tuple[Tensor, ...], q: Tensor, noise: Tensor
                    ) -> Distribution:
        """The joint Gaussian of the next ``H`` positions at ``k * step`` (step-major
        ``[B, H * D]``): ``Cov(p_i, p_j) = P11_i + (tau_j - tau_i) P12_i`` for ``i <= j``,
        the predicted covariances at ``tau_i``; coordinates independent; the measurement
        noise added on the diagonal when the target is the observations themselves."""
        steps = self.task.joint_steps
        tau = self.step * torch.arange(1, steps + 1, dtype=torch.float64)  # [H]
        spread = tuple(x[:, None] for x in state)  # [B, 1, D] against tau [H, 1]
        p, _, p11, p12, _ = cv_predict(spread, tau[:, None], q)  # each [B, H, D]
        b, _, d = p.shape
        gap = (tau[None, :] - tau[:, None]).clamp_min(0.0)  # [i, j]: tau_j - tau_i, i <= j
        upper = p11[:, :, None] + gap[None, :, :, None] * p12[:, :, None]  # [B, i, j, D]
        cov_steps = torch.triu(upper.permute(0, 3, 1, 2))  # [B, D, H, H], i <= j
        cov_steps = cov_steps + torch.triu(cov_steps, 1).transpose(-1, -2)
        cov_steps = cov_steps + torch.diag_embed(noise.expand(b, d)[..., None]
                                                 .expand(b, d, steps))
        cov = torch.zeros(b, steps, d, steps, d, dtype=torch.float64)
        for k in range(d):
            cov[:, :, k, :, k] = cov_steps[:, k]
        cov = cov.reshape(b, steps * d, steps * d)
        return MultivariateNormal(p.reshape(b, steps * d), covariance_matrix=cov)

    # --- persistence -----------------------------------------------------------------------
    def config(self) -> dict:
        """Plain data that ``from_config`` rebuilds this baseline from."""
        return {"baseline": self.name, "task": self.task.to_dict(),
                "parameters": self.params.to_dict(),
                "observation_names": list(self.observation_names), "gaps": list(self.gaps),
                "gap_weights": list(self.gap_weights), "window_prior": self.window_prior,
                "backend": self.backend,
                "fit_report": self.fit_report, "step": self.step}

    @classmethod
    def from_config(cls, data: dict) -> CVKalmanFilter:
        """Rebuild a baseline from ``config()`` output."""
        if data.get("baseline") != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(TaskConfig.from_dict(data["task"]), CVParameters(**data["parameters"]),
                   data["observation_names"], gaps=data.get("gaps", ()),
                   gap_weights=data.get("gap_weights", ()),
                   window_prior=data.get("window_prior"),
                   backend=data.get("backend", "torch"), fit_report=data.get("fit_report"),
                   step=data.get("step"))

    def summary(self) -> dict:
        """What training reports: the fitted noise levels and the fit."""
        return {"fitted": "maximum likelihood", "q": list(self.params.q),
                "r": list(self.params.r), **self.fit_report}


def target_dims(task: TaskConfig, observation_names: tuple[str, ...]
                ) -> tuple[list[int], list[bool]]:
    """The observation dimension of each target column, and whether the target is that
    observation (forecasting: the measurement noise is added) or a noise-free state.

    Raises:
        ValueError: the temporal task, an unnamed target, or a target column that pairs
            with no observation column.
    """
    if not task.sequence:
        raise ValueError("the constant-velocity Kalman filter needs observation histories "
                         "(the history or filter task), not the temporal task")
    if not task.target:
        raise ValueError("the task's target must be named (TaskConfig.resolved)")
    names = tuple(observation_names)
    dims, noisy = [], []
    for i, column in enumerate(task.target):
        if column in names:
            dims.append(names.index(column))
            noisy.append(True)
        elif f"obs_{column}" in names:
            dims.append(names.index(f"obs_{column}"))
            noisy.append(False)
        elif len(task.target) == len(names):
            dims.append(i)
            noisy.append(False)
        else:
            raise ValueError(
                f"cv-kalman takes each target column as the noise-free value of one "
                f"observation column; {column!r} is not observed (no observation {column!r} "
                f"or 'obs_{column}') and the target's {len(task.target)} columns do not pair "
                f"with the {len(names)} observation columns {list(names)} by position")
    return dims, noisy


def _spread(dataset: TrajectoryDataset, widen: float = 10.0) -> dict[str, list[float]]:
    """The prior of a history that starts anywhere: mean and ``widen`` times the variance of
    the observations and of their finite-difference velocities over all training points."""
    obs = dataset.observations
    step = np.diff(dataset.times)
    inside = np.ones(step.shape[0], dtype=bool)
    inside[dataset.offsets[1:-1] - 1] = False
    velocity = (np.diff(obs, axis=0)[inside] / step[inside, None] if inside.any()
                else np.zeros((1, obs.shape[1])))
    floor = 1e-12 * np.maximum(obs.var(axis=0), 1.0)
    return {"position_mean": obs.mean(axis=0).tolist(),
            "position_var": (widen * np.maximum(obs.var(axis=0), floor)).tolist(),
            "velocity_mean": velocity.mean(axis=0).tolist(),
            "velocity_var": (widen * np.maximum(velocity.var(axis=0), floor)).tolist()}


def _gap_distribution(gaps: np.ndarray, most: int) -> tuple[list[float], list[float]]:
    """The empirical distribution of ``gaps``: its values if at most ``most`` distinct ones
    (to 1e-9 relative), else ``most`` equal-probability quantile midpoints."""
    gaps = np.asarray(gaps, dtype=np.float64)
    if gaps.size == 0:
        return [], []
    rounded = np.round(gaps / max(float(np.abs(gaps).max()), 1e-300), 9)
    values, inverse, counts = np.unique(rounded, return_inverse=True, return_counts=True)
    if len(values) <= most:
        means = np.bincount(inverse.reshape(-1), weights=gaps) / counts
        return means.tolist(), (counts / counts.sum()).tolist()
    levels = (np.arange(most) + 0.5) / most
    return np.quantile(gaps, levels).tolist(), [1.0 / most] * most


def _filterpy_filter(times: np.ndarray, observations: np.ndarray, lengths: np.ndarray,
                     params: CVParameters) -> tuple[Tensor, ...]:
    """``cv_filter``'s final state by filterpy's ``KalmanFilter``, one per history and dim."""
    # filterpy, only for the checking backend (backend="filterpy")
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    b, _, d = observations.shape
    out = np.zeros((5, b, d))
    for row in range(b):
        for dim in range(d):
            kf = KalmanFilter(dim_x=2, dim_z=1)
            kf.x = np.array([[params.position_mean[dim]], [params.velocity_mean[dim]]])
            kf.P = np.diag([params.position_var[dim], params.velocity_var[dim]])
            kf.H = np.array([[1.0, 0.0]])
            kf.R = np.array([[params.r[dim]]])
            for k in range(int(lengths[row])):
                if k:
                    dt = float(times[row, k] - times[row, k - 1])
                    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
                    kf.Q = Q_continuous_white_noise(2, dt, params.q[dim])
                    kf.predict()
                kf.update(observations[row, k, dim])
            out[:, row, dim] = [kf.x[0, 0], kf.x[1, 0], kf.P[0, 0], kf.P[0, 1], kf.P[1, 1]]
    return tuple(torch.as_tensor(part) for part in out)


def build_cv_kalman(spec: Spec, data: TaskData, standardizer: Standardizer,
                    vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
                    ) -> ClassicalEstimator:
    """The constant-velocity Kalman filter fitted on the training trajectories ``dataset``
    (the registry's builder; ``spec.options`` read as ``CVKalmanOptions``)."""
    return build_fitted("cv-kalman", CVKalmanFilter.fit, CVKalmanOptions, spec.options,
                        data, standardizer, dataset)


def load_cv_kalman(checkpoint: dict, standardizer: Standardizer | None = None
                   ) -> ClassicalEstimator:
    """The constant-velocity Kalman filter saved as ``checkpoint`` (the registry's loader)."""
    return load_classical("cv-kalman", CVKalmanFilter.from_config, checkpoint, standardizer)
