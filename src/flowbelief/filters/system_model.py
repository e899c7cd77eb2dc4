"""What the filters of any system (``flowbelief.systems``) share: the record they are built
from, the target's columns among the state, the initial moments, and the wrapped-normal
belief of the Kalman family on circular dimensions.

A dataset simulated from a system records it (``metadata["system"]``, with
``metadata["schedule"]``); ``true_model(metadata)`` gives what the model-based filters are
built from: the vehicle's parameters for the paper's vehicle, ``{"system": ...,
"schedule": ...}`` for a system.
"""

from __future__ import annotations

__all__ = ["SystemFilter", "WrappedNormal", "initial_moments", "is_system_record", "psd_cholesky",
           "system_options", "true_model"]

import dataclasses
import itertools
import math

import torch
from torch import Tensor
from torch.distributions import Distribution, MultivariateNormal, constraints

from flowbelief.data.tasks import TaskConfig
from flowbelief.filters.time_grid import TimeGrid
from flowbelief.schema import ConfigError, from_dict
from flowbelief.systems.base import wrap_angle
from flowbelief.systems.checks import CheckedSystem
from flowbelief.systems.loading import from_record
from flowbelief.systems.simulate import Schedule

MOMENT_DRAWS = 200_000  # draws of initial() that estimate its moments, when not given


def psd_cholesky(cov: Tensor) -> Tensor:
    """``[B, D, D]`` lower Cholesky factors of ``cov``; a matrix that rounding (or wrapped
    deviations) made indefinite is factored with its eigenvalues clamped to ``1e-12`` of
    its largest."""
    root, info = torch.linalg.cholesky_ex(cov)
    bad = info > 0
    if bool(bad.any()):
        values, vectors = torch.linalg.eigh(cov[bad])
        floor = 1e-12 * values.abs().amax(-1, keepdim=True).clamp_min(1e-300)
        fixed = vectors @ torch.diag_embed(values.clamp_min(floor)) @ vectors.transpose(-1, -2)
        root[bad] = torch.linalg.cholesky(0.5 * (fixed + fixed.transpose(-1, -2)))
    return root


def true_model(metadata: dict) -> dict | None:
    """The true model a dataset records: its vehicle's parameters, or its system's record
    with the schedule (None: neither, e.g. imported data)."""
    if "system" in metadata and "schedule" in metadata:
        return {"system": metadata["system"], "schedule": metadata["schedule"]}
    return metadata.get("vehicle")


def is_system_record(model: dict | None) -> bool:
    """Whether ``true_model``'s answer names a system (not the vehicle)."""
    return isinstance(model, dict) and "system" in model and "schedule" in model


def system_options(kind: str, options: type, values: dict, used: tuple[str, ...]) -> dict:
    """``values`` (``[model.options]``) read as the kind's ``options`` dataclass, keeping the
    ``used`` ones: a system's filter refuses the vehicle's own options (set to anything but
    their defaults), naming them.

    Raises:
        ConfigError: a wrong key, type or value, or a vehicle-only option.
    """
    read = dataclasses.asdict(from_dict(options, values, "model.options"))
    vehicle_only = sorted(set(values) - set(used))
    if vehicle_only:
        raise ConfigError(f"model.options {vehicle_only}: options of the vehicle's {kind}, "
                          f"not of a system's (its options: {', '.join(used)})")
    return {k: read[k] for k in used}


def initial_moments(system: CheckedSystem) -> tuple[Tensor, Tensor]:
    """The initial state's mean ``[Dx]`` and covariance ``[Dx, Dx]``: the system's
    ``initial_moments()`` if it gives them, else from ``MOMENT_DRAWS`` draws (seed 0; the
    circular mean and wrapped deviations on angles)."""
    given = getattr(system.system, "initial_moments", None)
    if callable(given):
        mean, cov = given()
        return (torch.as_tensor(mean, dtype=torch.float64),
                torch.as_tensor(cov, dtype=torch.float64))
    draws = system.initial(MOMENT_DRAWS, torch.Generator().manual_seed(0))
    angles = system.state_angles
    mean = draws.mean(0)
    circular = torch.atan2(torch.sin(draws).mean(0), torch.cos(draws).mean(0))
    mean = torch.where(angles, circular, mean)
    deviations = torch.where(angles, wrap_angle(draws - mean), draws - mean)
    return mean, deviations.T @ deviations / (len(draws) - 1)


def target_indices(system: CheckedSystem, task: TaskConfig) -> list[int]:
    """The state index of each of the task's target columns.

    Raises:
        ConfigError: a target column that is not a state of the system.
    """
    missing = [n for n in task.target_columns if n not in system.state_names]
    if missing:
        raise ConfigError(f"{missing} are not states of {system.name} "
                          f"({', '.join(system.state_names)}): the system's filters predict "
                          "its states")
    return [system.state_names.index(n) for n in task.target_columns]


class SystemFilter:
    """The config round trip of the filters of a system: ``config()`` holds the system's
    record, the schedule, the task and the options; ``from_config`` rebuilds the filter."""

    name = "system-filter"

    def __init__(self, model: dict, task: TaskConfig) -> None:
        self.model = {"system": dict(model["system"]), "schedule": dict(model["schedule"])}
        self.system = from_record(self.model["system"])
        self.schedule = Schedule.from_dict(self.model["schedule"])
        self.task = task
        self.targets = target_indices(self.system, task)
        if self.system.input_names and not task.target_at_last_observation:
            raise ConfigError(
                f"{self.system.name} has inputs ({', '.join(self.system.input_names)}): its "
                "filters answer the filter task (task.kind = 'filter'), whose history holds "
                "every input up to the target; a prediction ahead would need the future "
                "inputs")

    def split(self, grid: TimeGrid) -> tuple[Tensor, Tensor | None]:
        """The observations ``[B, L, Dz]`` of ``grid`` (whose points record ``Dz + Du``
        columns) and, for a system with inputs, ``[B, steps + 1, Du]`` the input that led
        to each step (row ``k``: ``u_{k-1}``, over ``[t_{k-1}, t_k)``), else None.

        Raises:
            ConfigError: a history of a system with inputs that skips a step before its
                target (its input is unknown).
        """
        dz = self.system.observation_dim
        obs = torch.as_tensor(grid.obs)
        if not self.system.input_names:
            return obs, None
        obs_at = torch.as_tensor(grid.obs_at)
        end = torch.as_tensor(grid.end)
        needed = torch.arange(obs_at.shape[1])[None] <= end[:, None]
        if bool((needed & (obs_at < 0)).any()):
            raise ConfigError(f"a history of {self.system.name} skips a step before its "
                              "target: the input over that step is unknown (systems with "
                              "inputs are recorded at every step)")
        rows = torch.arange(len(grid))[:, None]
        inputs = obs[rows, obs_at.clamp_min(0), dz:]
        return obs[..., :dz], torch.where(needed[..., None], inputs, torch.zeros_like(inputs))

    def options(self) -> dict:  # pragma: no cover - every filter defines it
        """The keyword options the filter was made with."""
        raise NotImplementedError

    def summary(self) -> dict:
        """What the run reports in place of a training summary."""
        return {}

    def config(self) -> dict:
        """Plain data that ``from_config`` rebuilds this filter from."""
        return {"baseline": self.name, "model": self.model, "task": self.task.to_dict(),
                "options": self.options()}

    @classmethod
    def from_config(cls, data: dict) -> SystemFilter:
        """Rebuild a filter from ``config()`` output."""
        if data.get("baseline") != cls.name:
            raise ValueError(f"not a {cls.name} configuration: {data.get('baseline')!r}")
        return cls(data["model"], TaskConfig.from_dict(data["task"]), **data.get("options", {}))

    @property
    def target_angles(self) -> Tensor:
        """``[D]`` which target values are angles."""
        return self.system.state_angles[self.targets]


class WrappedNormal(Distribution):
    """A normal ``N(loc, cov)`` whose circular dimensions are wrapped onto ``[-pi, pi)``:
    its density at ``x`` sums the normal's over ``x + 2 pi k`` for ``k`` in
    ``{-K..K}^m`` on the ``m`` circular dimensions (``K = 2``: exact to below 1e-20 for a
    standard deviation under 1.5 rad). Without circular dimensions it is the normal.

    Args:
        loc: ``[B, D]``; cov: ``[B, D, D]``; angles: ``[D]`` bool.
    """

    arg_constraints: dict = {}
    support = constraints.real_vector
    has_rsample = False
    WRAPS = 2

    def __init__(self, loc: Tensor, cov: Tensor, angles: Tensor) -> None:
        self.angles = angles.to(torch.bool)
        loc = torch.where(self.angles, wrap_angle(loc), loc)
        self.normal = MultivariateNormal(loc, scale_tril=psd_cholesky(cov))
        m = int(self.angles.sum())
        shifts = torch.tensor(list(itertools.product(range(-self.WRAPS, self.WRAPS + 1),
                                                     repeat=m)), dtype=loc.dtype)
        self.shifts = torch.zeros(len(shifts), loc.shape[-1], dtype=loc.dtype)
        if m:
            self.shifts[:, self.angles] = 2 * math.pi * shifts
        super().__init__(loc.shape[:-1], loc.shape[-1:], validate_args=False)

    @property
    def mean(self) -> Tensor:
        """The normal's mean (angles wrapped)."""
        return self.normal.loc

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:  # noqa: B008
        """Draws of the normal, circular dimensions wrapped."""
        draws = self.normal.sample(sample_shape)
        return torch.where(self.angles, wrap_angle(draws), draws)

    def log_prob(self, value: Tensor) -> Tensor:
        """``[..., B]`` the wrapped density (``value`` ``[..., B, D]``)."""
        value = value.to(self.normal.loc.dtype)
        if not bool(self.angles.any()):
            return self.normal.log_prob(value)
        value = torch.where(self.angles, wrap_angle(value), value)
        shifted = value.unsqueeze(-3) + self.shifts[:, None, :]  # [..., S, B, D]
        return torch.logsumexp(self.normal.log_prob(shifted), dim=-2)
