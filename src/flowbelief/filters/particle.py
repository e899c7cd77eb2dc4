"""The particle filter with the true model: the Bayes-optimal reference.

A bootstrap (SIR) particle filter over ``(x, y, theta, v, phi)`` with the true dynamics,
process noise and observation likelihood, vectorized over histories AND particles (arrays
``[B, G, P, ...]``), histories of different lengths handled by keeping the rows that are
still running in a prefix of the batch. Systematic resampling when the effective sample
size falls below ``resample_threshold * P``.

**The branch psi** is marginalized exactly instead of sampled: before the switch it is
redrawn every step and unused, so only its last draw matters, a fair coin independent of
everything before the switch. The filter runs one particle system per value (``G = 2``
branches ``psi = +1, -1``, prior 1/2 each; ``G = 1`` for the unimodal scenario), and weighs
the branches by their estimated evidence ``p(observations | psi)`` (the product over
observations of the mean unnormalized weight).

**A density, not point masses.** The position at step ``k`` is a deterministic function of
the state at ``k - 1``; it is a smooth function of the Gaussian noises of the steps before.
For each particle at step ``s = max(0, n - lag)`` (``n``: the last observation) the rest is
Rao-Blackwellized by linearization: from the particle's (exact) state at ``s`` an extended
Kalman filter over the noise of the ``lag`` steps up to ``n`` (Jacobians at the branch's
weighted particle mean, "group", or at each particle, "particle") conditions on the
observations in between, gives the particle's weight update (its marginal likelihood) and a
Gaussian over its state at ``n``. The noises are tiny (``sigma_v = 0.01``, ``sigma_phi <=
0.0025``), so the linearization is accurate; the identity used is exact:
``p(x_k | y_1..n) = E[p(x_k | s_state, y_s+1..n) | y_1..n]`` over the filtered particles at
``s`` reweighted by ``p(y_s+1..n | s_state)``.

From ``n`` to the target there are no observations. ``output="particles"``: every particle's
Gaussian is carried on by the same linearization, giving a Gaussian mixture over branches x
particles (x gaps), exact as ``P`` grows and the noise is small. ``output="moments"`` (the
default, much cheaper): per branch the mixture at ``n`` is moment-matched (over the full
state) and carried on by the unscented transform, giving a mixture over branches (x gaps).
On the filter and known-time tasks the two agree within 0.001 nats.

**Why the default lag is long (120 steps).** With process noise this small the vehicle is
nearly deterministic, and a bootstrap filter suffers from sample impoverishment: positions
regain diversity only through integrated noise, over many seconds, while resampling keeps
merging ancestors. Measured on 200 bimodal trajectories (about 2,000 targets per task), the
sampled part is the less accurate one: at ``lag = 60`` even 1,024 particles per branch stay
0.003-0.005 nats below the long-lag value, at ``lag = 90`` 256 particles are 0.002-0.005
below and 1,024 within 0.001, and at ``lag = 120`` 256 and 512 particles agree with each
other and with ``lag = 150`` (a pure per-branch linearized filter) within 0.001. Histories
whose window reaches ``t = 0`` are exact with one particle per branch and are run that way;
with the default only histories longer than 12 s sample their first steps. ``last_ess`` and
``last_min_ess`` report the weights' health, ``convergence`` the particle-doubling change.

Targets: ``filter`` (the position at the last observation), ``history`` with known target
time, ``history`` with the unknown gap ``g >= 1`` of the next kept point (probabilities
proportional to ``q (1 - q)^(g - 1)``, truncated at the trajectory's end; see
``gap_log_probs``), ``temporal`` (no observation). A context restricted to its last ``K``
points (``task.window``) needs nothing special: the filter starts from the known initial
state at ``t = 0`` and propagates it without measurements to the first context point,
which is exactly the prior there (the keeping of points is independent of the state).

References:
    Gordon, Salmond, Smith. Novel approach to nonlinear/non-Gaussian Bayesian state
    estimation (1993).
    Doucet, de Freitas, Murphy, Russell. Rao-Blackwellised particle filtering for dynamic
    Bayesian networks (2000).
"""

from __future__ import annotations

__all__ = [
    "PFOptions",
    "ParticleFilter",
    "ParticleResult",
    "build_pf",
    "load_pf",
    "run_particle_filter",
]

import math
import time
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints
from scipy.special import logsumexp, softmax
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch, Standardizer, TaskConfig, TaskData
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.filters.classical import (
    ClassicalEstimator,
    ModelBasedFilter,
    build_model_based,
    load_classical,
)
from flowbelief.filters.gaussian import gaussian_mixture, kalman_update
from flowbelief.filters.linear import LinearGaussianModel
from flowbelief.filters.system_model import is_system_record, system_options
from flowbelief.filters.system_pf import SystemParticleFilter
from flowbelief.filters.time_grid import TimeGrid, gap_log_probs
from flowbelief.filters.ukf import BatchedUKF
from flowbelief.registry import Spec
from flowbelief.validation import check_number
from flowbelief.vehicle.model import VehicleConfig, VehicleModel

OUTPUTS = ("moments", "particles")
LINEARIZATIONS = ("group", "particle")
MIN_BRANCH_PROB = 0.01  # branches below this posterior probability are left out of min_ess
SYSTEM_PF_OPTIONS = ("particles", "seed", "resample_threshold", "chunk_rows")  # a system's
MAX_COMPONENTS = 20_000_000  # output="particles": bound on B x K (memory of the mixture)


# --- the filter -------------------------------------------------------------------------
@dataclass
class ParticleResult:
    """What ``run_particle_filter`` returns: a Gaussian mixture per history and diagnostics.

    Attributes:
        logits: ``[B, K]`` unnormalized log-weights of the components (``-inf``: absent).
        means: ``[B, K, 2]`` and covs ``[B, K, 2, 2]``: the components (target units).
        ess: ``[B]`` effective sample size of the final particle weights (branches included,
            out of ``G * P``).
        min_ess: ``[B]`` the smallest ESS fraction ``ESS / P`` met after any reweighting.
        log_evidence: ``[B]`` estimated log-likelihood of the context's observations.
        branch_probs: ``[B, G]`` posterior probability of each branch.
    """

    logits: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    ess: np.ndarray
    min_ess: np.ndarray
    log_evidence: np.ndarray
    branch_probs: np.ndarray


def run_particle_filter(model: VehicleModel | LinearGaussianModel, schedule: TimeGrid, *,
                        particles: int, lag: int, rng: np.random.Generator,
                        output: str = "moments", linearize: str = "group",
                        resample_threshold: float = 0.5, keep_prob: float | None = None,
                        chunk_rows: int = 512) -> ParticleResult:
    """Run the Rao-Blackwellized particle filter on every history of ``schedule``.

    Args:
        model: the state-space model (``VehicleModel`` or ``LinearGaussianModel``).
        schedule: observations and target steps; ``schedule.steps`` must equal the model's.
        particles: ``P`` per branch.
        lag: steps before the last observation from which the noise is marginalized by
            linearization (0: plain bootstrap particles at the last observation).
        rng: the random stream (results depend on it and on ``chunk_rows``).
        output: ``"moments"`` or ``"particles"`` (see the module docstring).
        linearize: ``"group"`` (Jacobians at each branch's weighted mean) or ``"particle"``.
        resample_threshold: resample a branch when ``ESS < resample_threshold * P``.
        keep_prob: the keep probability, needed for targets at an unknown gap.
        chunk_rows: histories processed together (bounds the memory).

    Returns:
        A ``ParticleResult`` in the schedule's row order.
    """
    if schedule.steps != model.steps:
        raise ValueError(f"the schedule has {schedule.steps} steps, the model {model.steps}")
    if np.any(schedule.target < 0) and keep_prob is None:
        raise ValueError("targets at an unknown gap need keep_prob")
    ref = np.where(schedule.last >= 0, schedule.last, schedule.target)
    if output == "particles":
        unknown = schedule.target < 0
        width = int((schedule.steps - schedule.last[unknown]).max()) if unknown.any() else 1
        per_row = len(model.branches) * particles * width
        if per_row * len(schedule) > MAX_COMPONENTS:
            raise ValueError(
                f"output='particles' would make {len(schedule)} x {per_row} mixture components "
                f"(more than {MAX_COMPONENTS:.0e}); use output='moments', fewer particles or "
                "a smaller batch")
    # histories whose window reaches back to t = 0 start from the known initial state:
    # all their particles coincide, so one per branch gives the same answer
    exact = ref - lag <= 0
    parts, rows_of = [], []
    for mask, count in ((exact, 1), (~exact, particles)):
        index = np.nonzero(mask)[0]
        for begin in range(0, index.size, chunk_rows):
            rows = index[begin:begin + chunk_rows]
            part = _run_chunk(model, schedule.take(rows), count, lag, rng, output, linearize,
                              resample_threshold, keep_prob)
            part.ess = part.ess * (particles / count)
            parts.append(part)
            rows_of.append(rows)
    width = max(p.logits.shape[1] for p in parts)
    b = len(schedule)
    g = len(model.branches)
    out = ParticleResult(np.full((b, width), -np.inf), np.zeros((b, width, 2)),
                         np.zeros((b, width, 2, 2)), np.zeros(b), np.zeros(b), np.zeros(b),
                         np.zeros((b, g)))
    for rows, part in zip(rows_of, parts, strict=True):
        k = part.logits.shape[1]
        out.logits[rows, :k] = part.logits
        out.means[rows, :k] = part.means
        out.covs[rows, :k] = part.covs
        out.ess[rows], out.min_ess[rows] = part.ess, part.min_ess
        out.log_evidence[rows], out.branch_probs[rows] = part.log_evidence, part.branch_probs
    return out


def _reweight(logw: np.ndarray, logz: np.ndarray, rows: np.ndarray, loglik: np.ndarray
              ) -> None:
    """Multiply the weights of ``rows`` by the likelihoods ``[n, G, P]``; renormalize."""
    total = logw[rows] + loglik
    step = logsumexp(total, axis=-1)
    logz[rows] += step
    logw[rows] = total - step[..., None]


def _systematic(logw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling of ``n`` weight vectors ``[n, P]``: ancestor indices ``[n, P]``."""
    n, p = logw.shape
    cum = np.cumsum(softmax(logw, axis=-1), axis=1)
    cum[:, -1] = 1.0
    offset = np.arange(n)[:, None]
    u = (rng.random((n, 1)) + np.arange(p)) / p
    idx = np.searchsorted((cum + offset).ravel(), (u + offset).ravel(), side="right")
    return np.minimum(idx.reshape(n, p) - offset * p, p - 1)


def _gather_rows(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``values [n, P, ...]`` gathered along axis 1 by ``index [n, P]``."""
    return values[np.arange(values.shape[0])[:, None], index]


def _weighted_mean(logw: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """``[..., 1, d]`` weighted mean over particles of ``mu [..., P, d]``."""
    return np.einsum("...p,...pd->...d", softmax(logw, axis=-1), mu)[..., None, :]


def _run_chunk(model: VehicleModel | LinearGaussianModel, sched: TimeGrid, p: int, lag: int,
               rng: np.random.Generator, output: str, linearize: str, threshold: float,
               keep_prob: float | None) -> ParticleResult:
    """The filter on one chunk of histories: bootstrap particles up to the window
    (``_bootstrap``), the linearized window (``_linearized_window``), then the weights and
    the mixture, in the chunk's row order."""
    b = len(sched)
    last, target, end = sched.last, sched.target, sched.end
    unknown = target < 0
    ref = np.where(last >= 0, last, target)  # the last observation (or the target)
    start = np.maximum(ref - lag, 0)
    stop = end if output == "particles" else ref

    order, state, logw, logz, min_ess = _bootstrap(model, start, sched.obs_at, sched.obs, p,
                                                   rng, threshold)
    # the window's rows by decreasing length
    inverse1 = np.empty_like(order)
    inverse1[order] = np.arange(b)
    order2 = np.argsort(-(stop - start), kind="stable")
    perm = inverse1[order2]
    mu, logw, logz, min_ess = state[perm], logw[perm], logz[perm], min_ess[perm]
    del state
    last2, target2, ref2, unknown2 = last[order2], target[order2], ref[order2], unknown[order2]
    width = int((sched.steps - last2[unknown2]).max()) if unknown2.any() else 1
    window = _linearized_window(model, mu, logw, logz, start[order2], (stop - start)[order2],
                                last2, target2, unknown2, sched.obs_at[order2],
                                sched.obs[order2], linearize, output, width)

    log_branch, log_evidence, ess, min_ess = _branch_weights(model, logw, logz, min_ess)
    gap_logp = None
    if unknown2.any():
        gap_logp = np.full((b, width), -np.inf)
        gap_logp[unknown2] = _gap_table(last2[unknown2], sched.steps, keep_prob, width)
    if output == "particles":
        logits, means, covs = _particle_mixture(log_branch, logw, window, gap_logp, unknown2)
    else:
        means, covs = _carry_moments(model, *window, ref2, target2, unknown2, last2,
                                     sched.steps, width)
        logits = _branch_logits(log_branch, width, gap_logp, unknown2)
    inverse2 = np.empty_like(order2)
    inverse2[order2] = np.arange(b)
    logits = logits.reshape(b, -1)[inverse2]
    means = means.reshape(b, -1, 2)[inverse2]
    covs = covs.reshape(b, -1, 2, 2)[inverse2]
    return ParticleResult(logits, means, covs, ess[inverse2], min_ess[inverse2],
                          log_evidence[inverse2], np.exp(log_branch)[inverse2])


def _bootstrap(model: VehicleModel | LinearGaussianModel, start: np.ndarray,
               obs_at: np.ndarray, obs: np.ndarray, p: int, rng: np.random.Generator,
               threshold: float) -> tuple[np.ndarray, ...]:
    """Bootstrap particles of every history from step 0 to its ``start`` ``[b]``:
    reweighted at each observation, resampled (systematic) when a branch's ESS falls below
    ``threshold * p``, moved with sampled noise.

    Returns:
        ``order`` ``[b]`` (the histories by decreasing ``start``) and, in that order, the
        particles ``[b, G, p, d]``, their log-weights ``[b, G, p]``, each branch's
        log-evidence so far ``[b, G]`` and its smallest ESS fraction ``[b, G]``.
    """
    b, d = len(start), model.dim
    g = len(model.branches)
    branch = model.branches[None, :, None]
    h, r_cov = model.obs_matrix, model.obs_cov
    r_inv = np.linalg.inv(r_cov)
    r_logdet = np.linalg.slogdet(2 * math.pi * r_cov)[1]
    noisy = np.nonzero(np.any(model.noise_factor != 0, axis=1))[0]
    factor = model.noise_factor[noisy]
    order = np.argsort(-start, kind="stable")
    s1, oa1, ob1 = start[order], obs_at[order], obs[order]
    state = np.broadcast_to(model.initial, (b, g, p, d)).copy()
    logw = np.full((b, g, p), -math.log(p))
    logz = np.zeros((b, g))
    min_ess = np.ones((b, g))
    active = b
    for k in range(int(s1.max()) + 1):
        while active and s1[active - 1] < k:
            active -= 1
        rows = np.nonzero(oa1[:active, k] >= 0)[0]
        if rows.size:
            y = ob1[rows, oa1[rows, k]]
            resid = y[:, None, None, :] - state[rows] @ h.T
            loglik = -0.5 * (np.einsum("...i,ij,...j->...", resid, r_inv, resid) + r_logdet)
            _reweight(logw, logz, rows, loglik)
            ess = 1.0 / np.exp(2 * logw[rows]).sum(axis=-1) / p
            min_ess[rows] = np.minimum(min_ess[rows], ess)
            low_r, low_g = np.nonzero(ess < threshold)
            if low_r.size:
                rr = rows[low_r]
                index = _systematic(logw[rr, low_g], rng)
                state[rr, low_g] = _gather_rows(state[rr, low_g], index)
                logw[rr, low_g] = -math.log(p)
        count = int(np.count_nonzero(s1[:active] > k))
        if count:
            moved = model.transition(state[:count], k, branch)
            noise = rng.standard_normal((count, g, p, factor.shape[1])) @ factor.T
            moved[..., noisy] += noise
            state[:count] = moved
    return order, state, logw, logz, min_ess


def _linearized_window(model: VehicleModel | LinearGaussianModel, mu: np.ndarray,
                       logw: np.ndarray, logz: np.ndarray, start: np.ndarray, dur: np.ndarray,
                       last: np.ndarray, target: np.ndarray, unknown: np.ndarray,
                       obs_at: np.ndarray, obs: np.ndarray, linearize: str, output: str,
                       width: int) -> tuple[np.ndarray, np.ndarray]:
    """The linearized (EKF) window of ``dur`` ``[b]`` steps from ``start``, per particle
    (rows by decreasing ``dur``): each particle ``mu`` ``[b, G, P, d]`` becomes a Gaussian,
    updated by the window's observations (``logw``, ``logz`` reweighted in place).

    Returns:
        ``output="particles"``: every particle's target means ``[b, width, G, P, 2]`` and
        covariances ``[b, width, G, C, 2, 2]`` (``C = P`` per-particle Jacobians, else 1);
        ``"moments"``: each branch's moment-matched state at the window's end, means
        ``[b, G, d]`` and covariances ``[b, G, d, d]``.
    """
    b, g, p, d = mu.shape
    branch = model.branches[None, :, None]
    h, r_cov, t_mat = model.obs_matrix, model.obs_cov, model.target_matrix
    q_cov = model.noise_factor @ model.noise_factor.T
    c = p if linearize == "particle" else 1
    cov = np.zeros((b, g, c, d, d))
    rep = mu if linearize == "particle" else _weighted_mean(logw, mu)
    if output == "particles":
        rec_means = np.zeros((b, width, g, p, 2))
        rec_covs = np.zeros((b, width, g, c, 2, 2))
    else:
        full_mean = np.zeros((b, g, d))
        full_cov = np.zeros((b, g, d, d))
    active = b
    for r in range(int(dur.max()) + 1):
        while active and dur[active - 1] < r:
            active -= 1
        k = start[:active] + r
        if r > 0:
            sel = np.nonzero(obs_at[np.arange(active), k] >= 0)[0]
            if sel.size:
                y = obs[sel, obs_at[sel, k[sel]]]
                cs = cov[sel]
                resid = y[:, None, None, :] - mu[sel] @ h.T
                mu[sel], cov[sel], loglik = kalman_update(mu[sel], cs, resid, cs @ h.T,
                                                          h @ cs @ h.T + r_cov)
                _reweight(logw, logz, sel, loglik)
                if linearize == "group":
                    rep[sel] = _weighted_mean(logw[sel], mu[sel])
        if output == "particles":
            hit = np.nonzero(~unknown[:active] & (k == target[:active]))[0]
            gap = np.nonzero(unknown[:active] & (k > last[:active]))[0]
            for rows, col in ((hit, np.zeros(hit.size, dtype=np.int64)),
                              (gap, k[gap] - last[gap] - 1)):
                if rows.size:
                    rec_means[rows, col] = mu[rows] @ t_mat.T
                    rec_covs[rows, col] = t_mat @ cov[rows] @ t_mat.T
        else:
            hit = np.nonzero(dur[:active] == r)[0]
            if hit.size:
                full_mean[hit], full_cov[hit] = _branch_moments(logw[hit], mu[hit], cov[hit])
        count = int(np.count_nonzero(dur[:active] > r))
        if count:
            kk = k[:count, None, None]
            jac = model.jacobian(rep[:count], kk, branch)
            cov[:count] = jac @ cov[:count] @ np.swapaxes(jac, -1, -2) + q_cov
            mu[:count] = model.transition(mu[:count], kk, branch)
            if linearize == "group":
                rep[:count] = model.transition(rep[:count], kk, branch)
    if output == "particles":
        return rec_means, rec_covs
    return full_mean, full_cov


def _branch_moments(logw: np.ndarray, mu: np.ndarray, cov: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each branch's weighted mixture of particle Gaussians, moment-matched: means
    ``[n, G, d]`` and covariances ``[n, G, d, d]`` from ``mu [n, G, P, d]`` and ``cov``
    ``[n, G, C, d, d]`` (``C`` is ``P`` or 1, shared)."""
    w = softmax(logw, axis=-1)
    mean = np.einsum("ngp,ngpd->ngd", w, mu)
    diff = mu - mean[:, :, None]
    spread = np.einsum("ngp,ngpi,ngpj->ngij", w, diff, diff)
    kernel = np.einsum("ngp,ngpij->ngij", w, cov) if cov.shape[2] > 1 else cov[:, :, 0]
    return mean, spread + kernel


def _branch_weights(model: VehicleModel | LinearGaussianModel, logw: np.ndarray,
                    logz: np.ndarray, min_ess: np.ndarray) -> tuple[np.ndarray, ...]:
    """The branches' posterior log-probabilities ``[b, G]``, the log-evidence ``[b]``, the
    ESS of the final weights ``[b]`` (out of ``G * P``) and the smallest ESS fraction of
    the plausible branches ``[b]``, from the weights ``logw [b, G, P]``, the branches'
    log-evidence ``logz [b, G]`` and their smallest ESS fractions ``min_ess [b, G]``."""
    b = len(logw)
    log_branch = model.branch_log_prior + logz
    log_evidence = logsumexp(log_branch, axis=-1)
    log_branch = log_branch - log_evidence[:, None]
    overall = (log_branch[:, :, None] + logw).reshape(b, -1)
    ess = 1.0 / np.exp(2 * overall).sum(axis=1)
    # a branch the data rule out may degenerate harmlessly: count the plausible ones only
    min_ess = np.where(np.exp(log_branch) >= MIN_BRANCH_PROB, min_ess, 1.0).min(axis=1)
    return log_branch, log_evidence, ess, min_ess


def _gap_columns(gap_logp: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """The log-weight of each target column ``[b, width]``: the gap's probability for rows
    with an unknown gap, else 0 for the first column (the known target) and -inf after."""
    width = gap_logp.shape[1]
    return np.where(unknown[:, None], gap_logp, np.where(np.arange(width) == 0, 0.0, -np.inf))


def _particle_mixture(log_branch: np.ndarray, logw: np.ndarray,
                      window: tuple[np.ndarray, np.ndarray], gap_logp: np.ndarray | None,
                      unknown: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``output="particles"``: one component per column, branch and particle: logits
    ``[b, width, G, P]``, means ``[b, width, G, P, 2]`` and covariances (the window's
    records, ``_linearized_window``)."""
    means, covs = window
    b, width, g, p = means.shape[:4]
    logits = log_branch[:, None, :, None] + logw[:, None]  # [b, width, g, p]
    if gap_logp is not None:
        logits = logits + _gap_columns(gap_logp, unknown)[:, :, None, None]
    else:
        logits = np.broadcast_to(logits, (b, width, g, p))
    return logits, means, np.broadcast_to(covs, (b, width, g, p, 2, 2))


def _branch_logits(log_branch: np.ndarray, width: int, gap_logp: np.ndarray | None,
                   unknown: np.ndarray) -> np.ndarray:
    """``output="moments"``: the logits ``[b, width, G]`` of one component per column and
    branch."""
    b, g = log_branch.shape
    logits = np.broadcast_to(log_branch[:, None, :], (b, width, g)).copy()
    if gap_logp is not None:
        logits = logits + _gap_columns(gap_logp, unknown)[:, :, None]
    return logits


def _gap_table(last: np.ndarray, steps: int, keep_prob: float, width: int) -> np.ndarray:
    """``gap_log_probs`` padded (``-inf``) to ``width`` gap columns."""
    table = gap_log_probs(last, steps, keep_prob)
    out = np.full((len(last), width), -np.inf)
    out[:, : table.shape[1]] = table
    return out


def _carry_moments(model: VehicleModel | LinearGaussianModel, mean: np.ndarray,
                   cov: np.ndarray, ref: np.ndarray, target: np.ndarray, unknown: np.ndarray,
                   last: np.ndarray, steps: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Carry each branch's Gaussian ``[b, g, d]`` from ``ref`` to the target (or every gap)
    by the unscented transform. Returns target means ``[b, width, g, 2]`` and covariances."""
    b, g, d = mean.shape
    t_mat = model.target_matrix
    out_mean = np.zeros((b, width, g, 2))
    out_cov = np.zeros((b, width, g, 2, 2))
    goal = np.where(unknown, steps, target)
    dur = np.repeat(goal - ref, g)
    flat_branch = np.tile(model.branches, b)
    x = mean.reshape(b * g, d)
    p_cov = cov.reshape(b * g, d, d)
    order = np.argsort(-dur, kind="stable")
    x, p_cov, dur, flat_branch = x[order], p_cov[order], dur[order], flat_branch[order]
    row_of = np.repeat(np.arange(b), g)[order]
    branch_of = np.tile(np.arange(g), b)[order]
    start = ref[row_of]
    is_gap = unknown[row_of]
    points = MerweScaledSigmaPoints(d, alpha=1.0, beta=2.0, kappa=0.0)

    def fx(sigmas: np.ndarray, k: np.ndarray, psi: np.ndarray) -> np.ndarray:
        return model.transition(sigmas, k[:, None], psi[:, None])

    ukf = BatchedUKF(points, fx, lambda s: s[..., :2])
    noise = model.noise_factor @ model.noise_factor.T + 1e-12 * np.eye(d)
    active = len(x)
    for r in range(int(dur.max()) + 1 if len(dur) else 0):
        while active and dur[active - 1] < r:
            active -= 1
        rows = np.arange(active)
        hit = rows[(~is_gap[:active]) & (dur[:active] == r)]
        gap = rows[is_gap[:active] & (r >= 1)]
        for sel, col in ((hit, np.zeros(hit.size, dtype=np.int64)), (gap, np.full(gap.size,
                                                                                  r - 1))):
            if sel.size:
                out_mean[row_of[sel], col, branch_of[sel]] = x[sel] @ t_mat.T
                out_cov[row_of[sel], col, branch_of[sel]] = t_mat @ p_cov[sel] @ t_mat.T
        count = int(np.count_nonzero(dur[:active] > r))
        if count:
            x[:count], p_cov[:count] = ukf.predict(x[:count], p_cov[:count], noise,
                                                   k=start[:count] + r, psi=flat_branch[:count])
    return out_mean, out_cov


# --- the baseline ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PFOptions:
    """The particle filter's options (``[model.options]``, and ``ParticleFilter``'s
    keywords), checked here; see ``ParticleFilter`` for each.

    Raises:
        ValueError: a value out of its range, named.
    """

    particles: int | None = None
    lag: int = 120
    seed: int = 0
    resample_threshold: float = 0.5
    output: str = "moments"
    linearize: str = "group"
    jitter: float = 1e-9
    chunk_rows: int = 512

    def __post_init__(self) -> None:
        if self.particles is not None:
            _check_int("particles", self.particles, 2)
        _check_int("lag", self.lag, 0)
        _check_int("seed", self.seed, 0)
        _check_int("chunk_rows", self.chunk_rows, 1)
        check_number("resample_threshold", self.resample_threshold, low=0.0, high=1.0)
        check_number("jitter", self.jitter, low=0.0)
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")
        if self.linearize not in LINEARIZATIONS:
            raise ValueError(f"linearize must be one of {LINEARIZATIONS}, got "
                             f"{self.linearize!r}")


class ParticleFilter(ModelBasedFilter):
    """Bootstrap particle filter with the true model and a Rao-Blackwellized density.

    Args:
        vehicle: the true model (the dataset's ``VehicleConfig``, published variant).
        task: ``history`` (known or unknown target time), ``filter`` or ``temporal``;
            target ``("x", "y")``.
        particles: particles per branch ``P`` (``>= 2``; the bimodal scenario runs two
            branches, so ``2 P`` in all).
        lag: steps before the last observation whose noise is marginalized by
            linearization (``>= 0``; ``>= 150``: a pure per-branch linearized filter, no
            sampling). See the module docstring for how the default was chosen.
        seed: seed of the random stream (``predict`` is deterministic given the batch).
        resample_threshold: systematic resampling when ``ESS < resample_threshold * P``,
            in ``[0, 1]``.
        output: ``"moments"`` (per branch Gaussian) or ``"particles"`` (per particle
            Gaussians; memory ``B x G x P x gaps``).
        linearize: ``"group"`` or ``"particle"`` Jacobians in the linearized window.
        jitter: variance added to every output covariance (m^2), ``>= 0``.
        chunk_rows: histories processed together (memory), ``>= 1``.

    After ``predict``: ``last_ess`` ``[B]`` (effective number of the final weights, out of
    ``G * P``), ``last_min_ess`` ``[B]`` (smallest ESS fraction met), ``last_log_evidence``
    ``[B]`` (nats), ``last_branch_probs`` ``[B, G]``, ``last_seconds``.

    Example:
        >>> from flowbelief.vehicle.model import VehicleConfig
        >>> from flowbelief.vehicle.simulator import simulate
        >>> from flowbelief.data.tasks import TaskConfig, build_task
        >>> vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="history")
        >>> batch = build_task(simulate(vehicle, 3, seed=1), task).batch()
        >>> pf = ParticleFilter(vehicle, task, particles=64)
        >>> belief = pf.predict(batch)
        >>> belief.batch_shape == (len(batch),), pf.last_ess.shape == (len(batch),)
        (True, True)
    """

    name = "particle"

    def __init__(self, vehicle: VehicleConfig, task: TaskConfig, *,
                 particles: int | None = 256, lag: int = 120, seed: int = 0,
                 resample_threshold: float = 0.5,
                 output: str = "moments", linearize: str = "group", jitter: float = 1e-9,
                 chunk_rows: int = 512) -> None:
        if not isinstance(vehicle, VehicleConfig):
            raise ValueError(f"vehicle must be a VehicleConfig, got {type(vehicle).__name__}")
        if not isinstance(task, TaskConfig):
            raise ValueError(f"task must be a TaskConfig, got {type(task).__name__}")
        if tuple(task.target) not in ((), ("x", "y")):  # () is the default, the position
            raise ValueError(f"the particle filter predicts the position ('x', 'y'), got "
                             f"target {task.target}")
        particles = 256 if particles is None else particles  # PFOptions' None: the default
        PFOptions(particles, lag, seed, resample_threshold, output, linearize, jitter,
                  chunk_rows)
        if vehicle.variant != "published":
            raise ValueError("the particle filter implements the published variant (discrete "
                             f"psi, tan steering); got variant {vehicle.variant!r}")
        if vehicle.obs_sigma <= 0:
            raise ValueError("the particle filter needs observation noise (obs_sigma > 0)")
        self.model = VehicleModel(vehicle)
        self.vehicle = vehicle
        self.task = task
        self.particles, self.lag, self.seed = int(particles), int(lag), int(seed)
        self.resample_threshold = float(resample_threshold)
        self.output, self.linearize = output, linearize
        self.jitter = float(jitter)
        self.chunk_rows = int(chunk_rows)
        self.last_ess: np.ndarray | None = None
        self.last_min_ess: np.ndarray | None = None
        self.last_log_evidence: np.ndarray | None = None
        self.last_branch_probs: np.ndarray | None = None
        self.last_seconds: float | None = None

    def run(self, batch: Batch) -> ParticleResult:
        """The mixture components and diagnostics for ``batch`` (see ``ParticleResult``)."""
        schedule = TimeGrid.from_batch(batch, self.vehicle, self.task)
        begin = time.perf_counter()
        result = run_particle_filter(
            self.model, schedule, particles=self.particles, lag=self.lag,
            rng=np.random.default_rng(self.seed), output=self.output,
            linearize=self.linearize, resample_threshold=self.resample_threshold,
            keep_prob=self.vehicle.keep_prob, chunk_rows=self.chunk_rows)
        self.last_seconds = time.perf_counter() - begin
        self.last_ess, self.last_min_ess = result.ess, result.min_ess
        self.last_log_evidence, self.last_branch_probs = result.log_evidence, result.branch_probs
        return result

    def predict(self, batch: Batch) -> Distribution:
        """The belief over the target position for each history of ``batch``.

        Args:
            batch: a task batch (context ``[B, T, 3]`` of ``(obs_x, obs_y, t)`` in metres and
                seconds, or ``[B, 1, 1]`` holding ``t`` for the temporal task).

        Returns:
            ``MixtureSameFamily(Categorical, MultivariateNormal)`` with batch shape ``[B]``,
            event shape ``[2]`` (metres, float64).
        """
        result = self.run(batch)
        return gaussian_mixture(result.logits, result.means, result.covs, self.jitter)

    def options(self) -> dict:
        """The keyword options the filter was made with (saved by ``config()``)."""
        return {"particles": self.particles, "lag": self.lag, "seed": self.seed,
                "resample_threshold": self.resample_threshold, "output": self.output,
                "linearize": self.linearize, "jitter": self.jitter,
                "chunk_rows": self.chunk_rows}


def _check_int(name: str, value: object, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def build_pf(spec: Spec, data: TaskData, standardizer: Standardizer,
             vehicle: dict | None = None, dataset: TrajectoryDataset | None = None
             ) -> ClassicalEstimator:
    """The particle filter with the dataset's true model for the task ``data`` (the
    registry's builder; ``spec.options`` read as ``PFOptions``): the vehicle's
    Rao-Blackwellized filter (``particles`` per branch, default 256), or a system's
    bootstrap filter (``system_pf``; ``particles`` default 4096)."""
    if not is_system_record(vehicle):
        return build_model_based("pf", ParticleFilter, PFOptions, spec.options, data,
                                 standardizer, vehicle)
    values = system_options("pf", PFOptions, spec.options, SYSTEM_PF_OPTIONS)
    if values.get("particles") is None:
        values.pop("particles", None)
    return ClassicalEstimator("pf", SystemParticleFilter(vehicle, data.config, **values),
                              standardizer)


def load_pf(checkpoint: dict, standardizer: Standardizer | None = None) -> ClassicalEstimator:
    """The particle filter saved as ``checkpoint`` (the registry's loader)."""
    made = (SystemParticleFilter.from_config if "model" in checkpoint["config"]
            else ParticleFilter.from_config)
    return load_classical("pf", made, checkpoint, standardizer)

