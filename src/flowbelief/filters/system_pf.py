"""The bootstrap particle filter of any system: the Bayes-optimal yardstick.

``P`` particles per history start from ``initial`` at ``t = 0`` and move by the system's
own ``transition`` every ``dt``; each observation multiplies their weights by
``observation_log_prob``; systematic resampling when the effective sample size falls below
``resample_threshold * P`` (batched over histories, float64 torch).

**A density, not point masses.** At the target step ``s`` the belief is scored as the
mixture the particles at ``s - 1`` imply (Rao-Blackwellized over the last transition)::

    p(x_s | z) = sum_i w_i p(x_s | x_{s-1}^i) [p(z_s | x_s) / sum_j w_j p(z_s | x_s^j)]

with the observation factor only where ``s`` is observed (the filter task), ``x_s^j`` the
particles moved from ``x_{s-1}^j``. It needs the system's ``transition_log_prob``; its
samples are the weighted particles at ``s`` (draws of the same distribution, by
sampling-importance-resampling). Both converge to the exact belief as ``P`` grows; the
Monte-Carlo error at a given ``P`` is measured by repeating the filter with other seeds
(``docs/systems.md``).

Tasks: those of ``system_kalman`` (filter, temporal, known-time history; the filter task
for a system with inputs, each move taking the input recorded with its step); targets: states
of the system (any subset is refused unless it is the full state, in any order: a
marginal of the mixture has no closed form).
"""

from __future__ import annotations

__all__ = ["ParticleBelief", "SystemParticleFilter"]

import itertools
import math

import torch
from torch import Tensor
from torch.distributions import Distribution, constraints

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.filters.system_kalman import check_task
from flowbelief.filters.system_model import SystemFilter
from flowbelief.filters.time_grid import TimeGrid
from flowbelief.schema import ConfigError
from flowbelief.systems.base import wrap_angle
from flowbelief.systems.checks import CheckedSystem

SCORE_BLOCK = 4_000_000  # transition densities evaluated at once by ParticleBelief.log_prob


def _normalized(logw: Tensor) -> Tensor:
    return logw - torch.logsumexp(logw, dim=-1, keepdim=True)


def systematic_resample(logw: Tensor, generator: torch.Generator) -> Tensor:
    """``[B, P]`` ancestor indices by systematic resampling of normalized log-weights."""
    b, p = logw.shape
    cumulative = torch.cumsum(torch.exp(_normalized(logw)), dim=-1)
    cumulative[:, -1] = 1.0
    positions = (torch.rand(b, 1, generator=generator, dtype=torch.float64)
                 + torch.arange(p, dtype=torch.float64)) / p
    return torch.searchsorted(cumulative, positions).clamp_(max=p - 1)


class ParticleBelief(Distribution):
    """The particle filter's belief over the full state at each history's target step.

    Args:
        system: the system; dt: its step.
        previous: ``[B, P, Dx]`` particles at ``s - 1``; previous_logw: ``[B, P]``.
        particles: ``[B, P, Dx]`` at ``s``; logw: ``[B, P]`` their posterior weights.
        z: ``[B, Dz]`` the observation at ``s`` where ``observed``; observed: ``[B]`` bool.
        times: ``[B]`` the target times ``t_s``; log_evidence: ``[B]`` the estimate of
            ``log p(z_s | z_before)`` where observed; inputs: ``[B, Du]`` the input over
            the last transition (``Du = 0``: a system without inputs); order: the target's
            state indices.
    """

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False

    def __init__(self, system: CheckedSystem, dt: float, previous: Tensor,
                 previous_logw: Tensor, particles: Tensor, logw: Tensor, z: Tensor,
                 observed: Tensor, times: Tensor, log_evidence: Tensor, inputs: Tensor,
                 order: list[int], gaussian: bool = False) -> None:
        self.system, self.dt, self.gaussian = system, dt, gaussian
        self.inputs = inputs
        self.previous, self.previous_logw = previous, _normalized(previous_logw)
        self.particles, self.logw = particles, _normalized(logw)
        self.z, self.observed, self.times = z, observed, times
        self.any_observed = bool(observed.any())
        self.order = torch.as_tensor(order)
        self.inverse = torch.argsort(self.order)
        b, p, _ = previous.shape
        self.log_evidence = torch.where(observed, log_evidence, torch.zeros_like(log_evidence))
        if gaussian:  # the transition is its Gaussian description, one noise for all
            flat_prev = previous.reshape(b * p, -1)
            before = (times - dt).repeat_interleave(p)
            spread = inputs.repeat_interleave(p, 0)
            means = system.transition_mean(flat_prev, before, dt, spread).reshape(b, p, -1)
            root = torch.linalg.cholesky(system.process_noise(flat_prev[:1], before[:1], dt,
                                                              spread[:1])[0])
            self.whiten = torch.linalg.solve_triangular(
                root, torch.eye(root.shape[-1], dtype=root.dtype), upper=False)
            self.white_means = means @ self.whiten.T  # [B, P, Dx]
            self.mean_norms = (self.white_means ** 2).sum(-1)
            self.log_norm = (-torch.log(torch.diagonal(root)).sum()
                             - 0.5 * root.shape[-1] * math.log(2 * math.pi))
            angles = system.state_angles
            m = int(angles.sum())
            self.shifts = torch.zeros(3 ** m, root.shape[-1], dtype=torch.float64)
            if m:
                self.shifts[:, angles] = 2 * math.pi * torch.tensor(
                    list(itertools.product((-1, 0, 1), repeat=m)), dtype=torch.float64)
        super().__init__(torch.Size([b]), torch.Size([len(order)]), validate_args=False)

    def _moved(self, chunk: Tensor) -> Tensor:
        """``[n, B, P]`` ``log p(chunk | x_{s-1}^i)`` for ``chunk`` ``[n, B, Dx]``."""
        n, b, dx = chunk.shape
        p = self.previous.shape[1]
        if self.gaussian:  # |W (v - m_i)|^2 by one product per row, angles by 2 pi shifts
            terms = []
            for shift in self.shifts:
                white = (chunk + shift) @ self.whiten.T  # [n, B, Dx]
                cross = torch.einsum("nbd,bpd->nbp", white, self.white_means)
                quad = (white ** 2).sum(-1, keepdim=True) - 2 * cross + self.mean_norms
                terms.append(self.log_norm - 0.5 * quad)
            return torch.logsumexp(torch.stack(terms), dim=0)
        x_next = chunk[:, :, None].expand(n, b, p, dx).reshape(-1, dx)
        x_prev = self.previous[None].expand(n, b, p, dx).reshape(-1, dx)
        t = (self.times - self.dt)[None, :, None].expand(n, b, p).reshape(-1)
        u = self.inputs[None, :, None].expand(n, b, p, -1).reshape(n * b * p, -1)
        return self.system.transition_log_prob(x_next, x_prev, t, self.dt, u).reshape(n, b, p)

    @property
    def mean(self) -> Tensor:
        """``[B, D]`` the weighted particle mean (plain, also on angles)."""
        return torch.einsum("bp,bpd->bd", torch.exp(self.logw), self.particles)[:, self.order]

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        """Draws of the weighted particles at ``s``: ``[*sample_shape, B, D]``."""
        count = math.prod(sample_shape)
        b, p, _ = self.particles.shape
        picks = torch.multinomial(torch.exp(self.logw), count, replacement=True)  # [B, N]
        draws = self.particles[torch.arange(b)[:, None], picks]  # [B, N, Dx]
        return draws.permute(1, 0, 2).reshape(*sample_shape, b, -1)[..., self.order]

    def log_prob(self, value: Tensor) -> Tensor:
        """``[..., B]`` the Rao-Blackwellized density (see the module docstring)."""
        value = value.to(torch.float64)[..., self.inverse]
        shape = value.shape[:-1]
        b, p, dx = self.previous.shape
        flat = value.reshape(-1, b, dx)  # [N, B, Dx]
        out = torch.empty(flat.shape[:2], dtype=torch.float64)
        step = max(1, SCORE_BLOCK // (b * p * (dx if self.gaussian else 1)))
        for start in range(0, flat.shape[0], step):
            chunk = flat[start:start + step]  # [n, B, Dx]
            n = chunk.shape[0]
            density = torch.logsumexp(self.previous_logw + self._moved(chunk), dim=-1)
            if self.any_observed:  # the filter task's factor p(z_s | x) / p(z_s | z_before)
                seen = self.system.observation_log_prob(
                    self.z[None].expand(n, b, -1).reshape(n * b, -1), chunk.reshape(n * b, dx),
                    self.times[None].expand(n, b).reshape(-1)).reshape(n, b)
                density = density + torch.where(self.observed, seen - self.log_evidence,
                                                torch.zeros_like(seen))
            out[start:start + n] = density
        return out.reshape(shape)


class SystemParticleFilter(SystemFilter):
    """The bootstrap particle filter of a system (see the module docstring).

    Args:
        model: ``{"system": record, "schedule": ...}``; task: its target the full state.
        particles: ``P`` per history; seed: of its random draws; resample_threshold: the
            ESS fraction that triggers resampling; chunk_rows: histories run at once;
            evidence_draws: moves per particle that estimate the density's normalizer at an
            observed target (its Monte-Carlo error falls as ``1 / sqrt(P m)``).

    Raises:
        ConfigError: a system without ``transition_log_prob``, a target other than the full
            state, or an unsupported task.
    """

    name = "pf"

    def __init__(self, model: dict, task: TaskConfig, particles: int = 4096, seed: int = 0,
                 resample_threshold: float = 0.5, chunk_rows: int = 512,
                 evidence_draws: int = 16) -> None:
        super().__init__(model, task)
        check_task(task, "particle filter")
        if not self.system.transition_density:
            raise ConfigError(f"model.kind = 'pf' scores its belief with the transition's "
                              f"density: {self.system.name} gives no transition_log_prob() "
                              "(a system with degenerate process noise supplies its own filter)")
        if sorted(self.targets) != list(range(self.system.state_dim)):
            raise ConfigError(f"the particle filter of {self.system.name} predicts its full "
                              f"state ({', '.join(self.system.state_names)}); target "
                              f"{list(task.target_columns)} is a part of it")
        self.particles, self.seed = particles, seed
        self.resample_threshold, self.chunk_rows = resample_threshold, chunk_rows
        self.evidence_draws = evidence_draws
        self.gaussian_transition = self.system.gaussian and self._transition_is_gaussian()

    def _transition_is_gaussian(self) -> bool:
        """Whether ``transition_log_prob`` is the Gaussian description's density (angles'
        residuals wrapped) with one process noise for every state, checked on 64 draws:
        then the belief's density at ``N`` points costs one ``[N, Dx] x [Dx, P]`` product
        per history (angles: one per ``2 pi`` shift in ``{-1, 0, 1}`` of each, the wrapped
        normal, equal to the nearest wrap's within 1e-100 for a step's angle noise under
        0.3 rad)."""
        system, dt = self.system, self.schedule.dt
        generator = torch.Generator().manual_seed(12345)
        x = system.initial(64, generator)
        t = torch.rand(64, generator=generator, dtype=torch.float64) * self.schedule.horizon
        u = None  # a system with inputs: its first inputs, from a first observation
        if system.input_names:
            z = system.observe(x, 0.0, generator)[:, None]
            u = system.inputs(0.0, torch.zeros(64, 0, system.input_dim, dtype=torch.float64),
                              z, generator)
        x_next = system.transition(x, t, dt, generator, u)
        residual = x_next - system.transition_mean(x, t, dt, u)
        angles = system.state_angles
        residual = torch.where(angles, wrap_angle(residual), residual)
        noise = system.process_noise(x, t, dt, u)
        gaussian = torch.distributions.MultivariateNormal(
            torch.zeros_like(residual), noise).log_prob(residual)
        given = system.transition_log_prob(x_next, x, t, dt, u)
        shared = bool(torch.allclose(noise, noise[:1].expand_as(noise), rtol=0, atol=0))
        return shared and bool(torch.allclose(given, gaussian, rtol=1e-9, atol=1e-9))

    def options(self) -> dict:
        """The keyword options (saved by ``config()``)."""
        return {"particles": self.particles, "seed": self.seed,
                "resample_threshold": self.resample_threshold, "chunk_rows": self.chunk_rows,
                "evidence_draws": self.evidence_draws}

    def summary(self) -> dict:
        """The particle count (what every PF figure is reported with)."""
        return {"particles": self.particles}

    def predict(self, batch: Batch) -> Distribution:
        """The belief over the full state at each history's target step."""
        grid = TimeGrid.from_batch(batch, self.schedule, self.task, self.system.recorded_dim)
        if int(grid.end.min()) < 1:
            raise ConfigError("the particle filter scores a target at t = 0 only with the "
                              "initial state's density, which systems do not give: use "
                              "min_history or a schedule whose targets come later")
        leaders = self._leaders(batch, grid)
        recorded = self.split(grid)
        with torch.no_grad():
            parts = [self.run(grid, recorded, leaders, rows)
                     for rows in torch.arange(len(grid)).split(self.chunk_rows)]
        return ParticleBelief(self.system, self.schedule.dt,
                              *(torch.cat([part[i] for part in parts]) for i in range(9)),
                              self.targets, gaussian=self.gaussian_transition)

    def _leaders(self, batch: Batch, grid: TimeGrid) -> Tensor:
        """``[B]`` the row whose filter each row reads its belief from: on the filter task,
        the longest row of its sequence (nested histories of one trajectory; their filters
        are the same up to each one's end), else itself."""
        rows = torch.arange(len(grid))
        if batch.sequence is None or not self.task.target_at_last_observation:
            return rows
        sequence = torch.as_tensor(batch.sequence)
        lengths = torch.as_tensor(grid.lengths)
        leaders = rows.clone()
        for value in torch.unique(sequence):
            members = rows[sequence == value]
            leaders[members] = members[torch.argmax(lengths[members])]
        return leaders

    def run(self, grid: TimeGrid, recorded: tuple[Tensor, Tensor | None], leaders: Tensor,
            rows: Tensor) -> tuple[Tensor, ...]:
        """Filter the leaders of ``rows`` up to their last target step and read each row's
        belief at its own target step: ``(previous, previous_logw, particles, logw, z,
        observed, times, log_evidence, inputs)`` for ``ParticleBelief`` (``recorded``: the
        grid's observations and inputs, ``SystemFilter.split``)."""
        system, dt, p = self.system, self.schedule.dt, self.particles
        dx = system.state_dim
        own = torch.unique(leaders[rows])  # the filters to run
        position = torch.full((len(grid),), -1, dtype=torch.long)
        position[own] = torch.arange(len(own))
        slot = position[leaders[rows]]  # each row's filter, among own
        ends = torch.as_tensor(grid.end)[rows]
        reach = torch.zeros(len(own), dtype=torch.long).scatter_reduce(0, slot, ends, "amax")
        observations, step_inputs = recorded
        obs_at, obs = torch.as_tensor(grid.obs_at)[own], observations[own]
        du = system.input_dim
        step_inputs = (torch.zeros(len(own), obs_at.shape[1], 0, dtype=torch.float64)
                       if step_inputs is None else step_inputs[own])
        generator = torch.Generator().manual_seed(self.seed)
        x = system.initial(len(own) * p, generator).reshape(len(own), p, dx)
        logw = torch.zeros(len(own), p, dtype=torch.float64)
        n = len(rows)
        saved = [torch.zeros(n, p, dx, dtype=torch.float64),
                 torch.zeros(n, p, dtype=torch.float64),
                 torch.zeros(n, p, dx, dtype=torch.float64),
                 torch.zeros(n, p, dtype=torch.float64)]
        z_out = torch.zeros(n, system.observation_dim, dtype=torch.float64)
        observed = torch.zeros(n, dtype=torch.bool)
        evidence = torch.zeros(n, dtype=torch.float64)
        u_out = torch.zeros(n, du, dtype=torch.float64)
        first = torch.arange(len(own))
        self._weigh(x, logw, first, obs_at, obs, 0)
        self._renew(x, logw, first, generator)
        for k in range(1, int(reach.max()) + 1):
            active = torch.nonzero(reach >= k)[:, 0]
            previous, previous_logw = x[active], logw[active]
            u = step_inputs[active, k]  # [A, Du]: the input over the step to k
            x[active] = system.transition(previous.reshape(-1, dx), (k - 1) * dt, dt,
                                          generator, u.repeat_interleave(p, 0)
                                          ).reshape(len(active), p, dx)
            self._weigh(x, logw, active, obs_at, obs, k)
            finishing = torch.nonzero(ends == k)[:, 0]
            if len(finishing):
                where = slot[finishing]  # their filters' rows in own ...
                local = torch.searchsorted(active, where)  # ... and in active
                for store, value in zip(saved, (previous[local], previous_logw[local],
                                                x[where], logw[where]), strict=True):
                    store[finishing] = value
                u_out[finishing] = u[local]
                seen = obs_at[where, k] >= 0
                observed[finishing] = seen
                z_out[finishing[seen]] = obs[where[seen], obs_at[where[seen], k]]
                if bool(seen.any()):
                    evidence[finishing[seen]] = self._evidence(
                        previous[local[seen]], previous_logw[local[seen]],
                        z_out[finishing[seen]], u[local[seen]], k, generator)
            self._renew(x, logw, active, generator)
        return (*saved, z_out, observed, ends.to(torch.float64) * dt, evidence, u_out)

    def _evidence(self, previous: Tensor, previous_logw: Tensor, z: Tensor, u: Tensor,
                  k: int, generator: torch.Generator) -> Tensor:
        """``[R]`` ``log p(z_k | z_before)``, from ``evidence_draws`` moves of each particle
        at ``k - 1`` (``[R, P, Dx]``, weights ``[R, P]``, inputs ``[R, Du]``): the
        density's normalizer."""
        r, p, dx = previous.shape
        m, dt = self.evidence_draws, self.schedule.dt
        start = previous.repeat_interleave(m, dim=1).reshape(-1, dx)
        moved = self.system.transition(start, (k - 1) * dt, dt, generator,
                                       u.repeat_interleave(p * m, 0))
        seen = self.system.observation_log_prob(
            z.repeat_interleave(p * m, 0), moved,
            torch.full((r * p * m,), k * dt, dtype=torch.float64)).reshape(r, p * m)
        weights = _normalized(previous_logw).repeat_interleave(m, dim=1) - math.log(m)
        return torch.logsumexp(weights + seen, dim=-1)

    def _weigh(self, x: Tensor, logw: Tensor, active: Tensor, obs_at: Tensor, obs: Tensor,
               k: int) -> None:
        """Multiply, in place, the weights of the active filters observed at step ``k`` by
        the observation's likelihood."""
        p, dx = self.particles, self.system.state_dim
        rows = active[obs_at[active, k] >= 0]
        if len(rows):
            z = obs[rows, obs_at[rows, k]]
            t = torch.full((len(rows) * p,), k * self.schedule.dt, dtype=torch.float64)
            logw[rows] += self.system.observation_log_prob(
                z.repeat_interleave(p, 0), x[rows].reshape(-1, dx), t).reshape(-1, p)

    def _renew(self, x: Tensor, logw: Tensor, active: Tensor,
               generator: torch.Generator) -> None:
        """Normalize the active rows' weights and resample, in place, those whose ESS fell
        below the threshold."""
        logw[active] = _normalized(logw[active])
        w = torch.exp(logw[active])
        ess = 1.0 / (w * w).sum(-1)
        low = active[ess < self.resample_threshold * self.particles]
        if len(low):
            ancestors = systematic_resample(logw[low], generator)
            x[low] = x[low[:, None], ancestors]
            logw[low] = -math.log(self.particles)
