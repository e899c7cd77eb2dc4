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

Tasks: those of ``system_kalman`` (filter, temporal, known-time history); targets: states
of the system (any subset is refused unless it is the full state, in any order: a
marginal of the mixture has no closed form).
"""

from __future__ import annotations

__all__ = ["ParticleBelief", "SystemParticleFilter"]

import math

import torch
from torch import Tensor
from torch.distributions import Distribution, constraints

from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.filters.system_kalman import check_task
from flowbelief.filters.system_model import SystemFilter
from flowbelief.filters.time_grid import TimeGrid
from flowbelief.schema import ConfigError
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
        times: ``[B]`` the target times ``t_s``; order: the target's state indices.
    """

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False

    def __init__(self, system: CheckedSystem, dt: float, previous: Tensor,
                 previous_logw: Tensor, particles: Tensor, logw: Tensor, z: Tensor,
                 observed: Tensor, times: Tensor, order: list[int]) -> None:
        self.system, self.dt = system, dt
        self.previous, self.previous_logw = previous, _normalized(previous_logw)
        self.particles, self.logw = particles, _normalized(logw)
        self.z, self.observed, self.times = z, observed, times
        self.order = torch.as_tensor(order)
        self.inverse = torch.argsort(self.order)
        b, p, _ = previous.shape
        flat = particles.reshape(b * p, -1)
        seen = system.observation_log_prob(z.repeat_interleave(p, 0), flat,
                                           times.repeat_interleave(p)).reshape(b, p)
        evidence = torch.logsumexp(self.previous_logw + seen, dim=-1)
        self.log_evidence = torch.where(observed, evidence, torch.zeros_like(evidence))
        super().__init__(torch.Size([b]), torch.Size([len(order)]), validate_args=False)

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
        step = max(1, SCORE_BLOCK // (b * p))
        before = self.times - self.dt
        for start in range(0, flat.shape[0], step):
            chunk = flat[start:start + step]  # [n, B, Dx]
            n = chunk.shape[0]
            x_next = chunk[:, :, None].expand(n, b, p, dx).reshape(-1, dx)
            x_prev = self.previous[None].expand(n, b, p, dx).reshape(-1, dx)
            t = before[None, :, None].expand(n, b, p).reshape(-1)
            moved = self.system.transition_log_prob(x_next, x_prev, t, self.dt).reshape(n, b, p)
            density = torch.logsumexp(self.previous_logw + moved, dim=-1)  # [n, B]
            seen = self.system.observation_log_prob(
                self.z[None].expand(n, b, -1).reshape(n * b, -1), chunk.reshape(n * b, dx),
                self.times[None].expand(n, b).reshape(-1)).reshape(n, b)
            out[start:start + n] = density + torch.where(self.observed, seen - self.log_evidence,
                                                         torch.zeros_like(seen))
        return out.reshape(shape)


class SystemParticleFilter(SystemFilter):
    """The bootstrap particle filter of a system (see the module docstring).

    Args:
        model: ``{"system": record, "schedule": ...}``; task: its target the full state.
        particles: ``P`` per history; seed: of its random draws; resample_threshold: the
            ESS fraction that triggers resampling; chunk_rows: histories run at once.

    Raises:
        ConfigError: a system without ``transition_log_prob``, a target other than the full
            state, or an unsupported task.
    """

    name = "pf"

    def __init__(self, model: dict, task: TaskConfig, particles: int = 4096, seed: int = 0,
                 resample_threshold: float = 0.5, chunk_rows: int = 512) -> None:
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
        self.last_ess: Tensor | None = None

    def options(self) -> dict:
        """The keyword options (saved by ``config()``)."""
        return {"particles": self.particles, "seed": self.seed,
                "resample_threshold": self.resample_threshold, "chunk_rows": self.chunk_rows}

    def summary(self) -> dict:
        """The particle count (what every PF figure is reported with)."""
        return {"particles": self.particles}

    def predict(self, batch: Batch) -> Distribution:
        """The belief over the full state at each history's target step."""
        grid = TimeGrid.from_batch(batch, self.schedule, self.task, self.system.observation_dim)
        if int(grid.end.min()) < 1:
            raise ConfigError("the particle filter scores a target at t = 0 only with the "
                              "initial state's density, which systems do not give: use "
                              "min_history or a schedule whose targets come later")
        with torch.no_grad():
            return self.run(grid)

    def run(self, grid: TimeGrid) -> ParticleBelief:
        """Filter every history of ``grid`` up to its target step."""
        system, dt, p = self.system, self.schedule.dt, self.particles
        b, dx = len(grid), system.state_dim
        generator = torch.Generator().manual_seed(self.seed)
        x = system.initial(b * p, generator).reshape(b, p, dx)
        logw = torch.zeros(b, p, dtype=torch.float64)
        obs_at, obs = torch.as_tensor(grid.obs_at), torch.as_tensor(grid.obs)
        end = torch.as_tensor(grid.end)
        saved = {k: torch.zeros(b, p, dx, dtype=torch.float64) if "logw" not in k
                 else torch.zeros(b, p, dtype=torch.float64)
                 for k in ("previous", "previous_logw", "particles", "logw")}
        z_out = torch.zeros(b, system.observation_dim, dtype=torch.float64)
        first = torch.nonzero(obs_at[:, 0] >= 0)[:, 0]  # observed at t = 0
        if len(first):
            z = obs[first, obs_at[first, 0]]
            logw[first] = _normalized(system.observation_log_prob(
                z.repeat_interleave(p, 0), x[first].reshape(-1, dx),
                torch.zeros(len(first) * p, dtype=torch.float64)).reshape(-1, p))
            self._resample(x, logw, first, generator)
        for k in range(1, int(end.max()) + 1):
            active = torch.nonzero(end >= k)[:, 0]
            previous, previous_logw = x[active], logw[active]
            moved = system.transition(previous.reshape(-1, dx), (k - 1) * dt, dt,
                                      generator).reshape(len(active), p, dx)
            weights = previous_logw.clone()
            seen = obs_at[active, k] >= 0
            if bool(seen.any()):
                rows = torch.nonzero(seen)[:, 0]
                z = obs[active[rows], obs_at[active[rows], k]]
                t = torch.full((len(rows) * p,), k * dt, dtype=torch.float64)
                weights[rows] += system.observation_log_prob(
                    z.repeat_interleave(p, 0), moved[rows].reshape(-1, dx), t).reshape(-1, p)
                z_out[active[rows]] = z
            finishing = end[active] == k
            if bool(finishing.any()):
                done = active[finishing]
                for name, value in (("previous", previous), ("previous_logw", previous_logw),
                                    ("particles", moved), ("logw", weights)):
                    saved[name][done] = value[finishing]
            x[active], logw[active] = moved, _normalized(weights)
            self._resample(x, logw, active, generator)
        observed = obs_at[torch.arange(b), end] >= 0
        return ParticleBelief(system, dt, saved["previous"], saved["previous_logw"],
                              saved["particles"], saved["logw"], z_out, observed,
                              end.to(torch.float64) * dt, self.targets)

    def _resample(self, x: Tensor, logw: Tensor, active: Tensor,
                  generator: torch.Generator) -> None:
        """Resample, in place, the active rows whose ESS fell below the threshold."""
        w = torch.exp(logw[active])
        ess = 1.0 / (w * w).sum(-1)
        low = active[ess < self.resample_threshold * self.particles]
        if len(low):
            ancestors = systematic_resample(logw[low], generator)
            x[low] = x[low[:, None], ancestors]
            logw[low] = -math.log(self.particles)
