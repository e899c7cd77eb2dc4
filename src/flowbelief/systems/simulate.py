"""Simulated trajectories of any system (``flowbelief simulate --system ...``).

Each trajectory starts at ``x_0 ~ initial`` at ``t = 0`` and steps ``transition`` every
``dt`` seconds up to ``horizon``; step ``k`` is at ``t_k = k dt``. Which steps are observed
is the ``Schedule``'s: each independently with probability ``keep_prob`` (the paper's
drop-out), or every ``every``-th step from the first (a regular sensor). An observed step
is a point of the dataset with the full true state beside its observation ``z_k`` drawn
from ``x_k``.

A system with known inputs (``input_names``) is observed at every step, and each point
records, after its observations, the input that led to it: row ``k`` holds ``z_k`` and
``u_{k-1}`` (the input over ``[t_{k-1}, t_k)``; zeros at ``k = 0``), so a history up to
``x_k`` holds exactly the inputs that moved the state to ``x_k`` and never ``u_k``, which is
in its future. ``metadata["inputs"]`` names those columns. ``u_k`` is the system's
``inputs(t_k, u_{0..k-1}, z_{0..k}, generator)``.

Blocks of ``block_size`` trajectories are independent: block ``b`` draws from a generator
seeded by child ``b`` of ``np.random.SeedSequence(seed)``, so a file is the same bits
whatever the number of worker processes or parts.
"""

from __future__ import annotations

__all__ = ["GENERATOR", "Schedule", "block_size", "check_schedule", "simulate",
           "simulate_blocks",
           "simulate_file", "simulate_system", "simulation_metadata"]

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from flowbelief.data.simulated import in_processes, write_blocks
from flowbelief.data.trajectories import TrajectoryDataset, concatenate
from flowbelief.limits import MAX_STEPS
from flowbelief.schema import from_dict
from flowbelief.systems.checks import CheckedSystem
from flowbelief.systems.loading import from_record, make_system, record

GENERATOR = "flowbelief.systems.simulate"  # metadata["generator"] of the files made here
BLOCK_STATES = 2_000_000  # at most this many states in memory per block


@dataclass(frozen=True)
class Schedule:
    """When a trajectory's state is observed.

    Args:
        dt: the time step (s).
        horizon: the trajectory's length (s); ``round(horizon / dt)`` transitions.
        keep_prob: each step observed independently with this probability.
        every: instead, observe every ``every``-th step (0: use ``keep_prob``).
    """

    dt: float = 0.1
    horizon: float = 10.0
    keep_prob: float = 0.1
    every: int = 0

    def __post_init__(self) -> None:
        for name in ("dt", "horizon"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not 0.0 < self.keep_prob <= 1.0:
            raise ValueError(f"keep_prob must lie in (0, 1], got {self.keep_prob}")
        if isinstance(self.every, bool) or not isinstance(self.every, int) or self.every < 0:
            raise ValueError(f"every must be a non-negative integer, got {self.every!r}")
        if not self.horizon / self.dt <= MAX_STEPS:
            raise ValueError(f"horizon / dt = {self.horizon / self.dt:.3g} steps per "
                             f"trajectory; at most {MAX_STEPS:,}")

    @property
    def steps(self) -> int:
        """Transitions per trajectory (``steps + 1`` states)."""
        return int(round(self.horizon / self.dt))

    def times(self) -> np.ndarray:
        """``(steps + 1,)`` the time grid ``k dt``."""
        return np.arange(self.steps + 1) * self.dt

    def to_dict(self) -> dict:
        """Plain data that ``from_dict`` reads back."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> Schedule:
        """The inverse of ``to_dict`` (checked)."""
        return from_dict(cls, values, "schedule")


def block_size(schedule: Schedule) -> int:
    """Trajectories per independent block: 10,000, fewer for long trajectories."""
    return max(1, min(10_000, BLOCK_STATES // (schedule.steps + 1)))


def check_schedule(system: CheckedSystem, schedule: Schedule) -> None:
    """Refuse a schedule the system cannot be recorded on: a system with inputs needs every
    step observed (its inputs are recorded with the observations).

    Raises:
        ValueError: a system with inputs on a schedule that drops steps.
    """
    every_step = schedule.every == 1 or (schedule.every == 0 and schedule.keep_prob == 1.0)
    if system.input_names and not every_step:
        raise ValueError(
            f"{system.name} has inputs ({', '.join(system.input_names)}), recorded with each "
            "step's observation: observe every step (--every 1); steps without an "
            "observation are not supported for systems with inputs yet")


def simulation_metadata(entry: dict, system: CheckedSystem, schedule: Schedule, n: int,
                        seed: int) -> dict:
    """What a simulated dataset records: the system (``loading.record``), the schedule,
    the seed, the circular columns, the input columns (systems with inputs) and the
    default target (the full state)."""
    units = dict(getattr(system.system, "units", {}) or {})
    metadata = {"generator": GENERATOR, "seed": int(seed), "n": int(n), "system": entry,
                "schedule": schedule.to_dict(), "angles": list(system.angles),
                "units": units, "default_target": list(system.state_names)}
    if system.input_names:
        metadata["inputs"] = list(system.input_names)
    return metadata


def _generator(seed: int, block: int) -> torch.Generator:
    child = np.random.SeedSequence(int(seed), spawn_key=(block,))
    return torch.Generator().manual_seed(int(child.generate_state(1, np.uint64)[0] >> 1))


def _block_with_inputs(system: CheckedSystem, schedule: Schedule, count: int,
                       generator: torch.Generator) -> tuple[np.ndarray, ...]:
    """One block of a system with inputs, every step kept: ``(times, states, recorded,
    offsets)``, ``recorded`` ``[z_k, u_{k-1}]`` per step (the module docstring)."""
    times = schedule.times()
    steps = schedule.steps + 1
    states = torch.empty(count, steps, system.state_dim, dtype=torch.float64)
    seen = torch.empty(count, steps, system.observation_dim, dtype=torch.float64)
    applied = torch.zeros(count, steps, system.input_dim, dtype=torch.float64)
    x = system.initial(count, generator)
    for k in range(steps):
        states[:, k] = x
        seen[:, k] = system.observe(x, float(times[k]), generator)
        if k < schedule.steps:
            u = system.inputs(float(times[k]), applied[:, 1:k + 1], seen[:, :k + 1], generator)
            applied[:, k + 1] = u
            x = system.transition(x, float(times[k]), schedule.dt, generator, u)
    recorded = torch.cat([seen, applied], dim=-1).reshape(count * steps, -1)
    offsets = np.arange(count + 1, dtype=np.int64) * steps
    return (np.tile(times, count), states.reshape(count * steps, -1).numpy(),
            recorded.numpy(), offsets)


def _block(system: CheckedSystem, schedule: Schedule, count: int,
           generator: torch.Generator) -> tuple[np.ndarray, ...]:
    """One block: ``(times, states, observations, offsets)`` of its kept points."""
    if system.input_names:
        return _block_with_inputs(system, schedule, count, generator)
    times = schedule.times()
    states = torch.empty(count, schedule.steps + 1, system.state_dim, dtype=torch.float64)
    x = system.initial(count, generator)
    for k in range(schedule.steps + 1):
        states[:, k] = x
        if k < schedule.steps:
            x = system.transition(x, float(times[k]), schedule.dt, generator)
    if schedule.every:
        kept = torch.zeros(count, schedule.steps + 1, dtype=torch.bool)
        kept[:, ::schedule.every] = True
    else:
        kept = torch.rand(count, schedule.steps + 1, generator=generator,
                          dtype=torch.float64) < schedule.keep_prob
    rows, cols = torch.nonzero(kept, as_tuple=True)  # trajectory by trajectory, in time
    kept_states = states[rows, cols]
    kept_times = torch.as_tensor(times)[cols]
    observations = system.observe(kept_states, kept_times, generator)
    offsets = np.concatenate([[0], np.cumsum(kept.sum(dim=1).numpy())]).astype(np.int64)
    return kept_times.numpy(), kept_states.numpy(), observations.numpy(), offsets


def simulate_blocks(entry: dict, schedule: Schedule, n: int, seed: int = 0,
                    blocks: range | None = None) -> Iterator[TrajectoryDataset]:
    """The blocks of ``n`` trajectories of the recorded system ``entry``
    (``loading.record``), in order (``blocks``: which ones; default all)."""
    system = from_record(entry)
    check_schedule(system, schedule)
    metadata = simulation_metadata(entry, system, schedule, n, seed)
    chunk = block_size(schedule)
    blocks = range(-(-n // chunk)) if blocks is None else blocks
    for b in blocks:
        count = min(chunk, n - b * chunk)
        times, states, observations, offsets = _block(system, schedule, count,
                                                      _generator(seed, b))
        yield TrajectoryDataset(times=times, states=states, observations=observations,
                                offsets=offsets, state_names=system.state_names,
                                observation_names=system.observation_names
                                + system.input_names, metadata=metadata)


def simulate(entry: dict, schedule: Schedule, n: int, seed: int = 0) -> TrajectoryDataset:
    """``n`` trajectories of the system ``entry`` in memory (all blocks joined)."""
    parts = list(simulate_blocks(entry, schedule, n, seed))
    return concatenate(parts, metadata=parts[0].metadata)


def _one_block(entry: dict, schedule: Schedule, n: int, seed: int,
               block: int) -> TrajectoryDataset:
    return next(simulate_blocks(entry, schedule, n, seed, range(block, block + 1)))


def simulate_file(entry: dict, schedule: Schedule, n: int, path: str | Path, seed: int = 0,
                  workers: int = 1, progress: Callable[[int], None] | None = None) -> Path:
    """Simulate straight into an HDF5 file, block by block (atomic, sealed and checksummed
    like every flowbelief file).

    Raises:
        ValueError: bad counts; ``SystemModelError``: a system that breaks the protocol.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"the number of trajectories must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    blocks = range(-(-n // block_size(schedule)))
    system = from_record(entry)  # checked here, before a file is opened
    check_schedule(system, schedule)
    metadata = simulation_metadata(entry, system, schedule, n, seed)
    made = (simulate_blocks(entry, schedule, n, seed, blocks) if workers == 1
            else in_processes(_one_block, ((entry, schedule, n, seed, b) for b in blocks),
                              workers))
    return write_blocks(path, metadata, made, progress)


def simulate_system(source: str, n: int, out: str | Path, *, seed: int = 0,
                    parameters: dict | None = None, workers: int = 1,
                    **schedule: float) -> Path:
    """``flowbelief simulate --system SOURCE``: ``n`` trajectories of the system ``source``
    (a name or ``PATH.py:CLASS``) with ``parameters`` over its defaults, observed on the
    ``Schedule`` that ``schedule`` (``dt``, ``horizon``, ``keep_prob``, ``every``) gives,
    written to the HDF5 file ``out``.

    Example:
        >>> simulate_system("pendulum", 100, "pendulum.h5", every=5)  # doctest: +SKIP
    """
    entry = record(source, make_system(source, parameters))
    return simulate_file(entry, Schedule(**schedule), n, out, seed=seed, workers=workers)
