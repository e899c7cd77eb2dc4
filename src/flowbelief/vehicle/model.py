"""The bicycle model as a state-space model: its parameters (``VehicleConfig``), one
transition, its Jacobian and its time grid, shared by the simulator, the UKF and the particle
filter.

State ``(x, y, theta, v, phi)`` (m, m, rad, m/s, rad); the branch ``psi`` of the bimodal
scenario enters as a separate argument. One noise-free step (``dt`` seconds, step ``k`` at
time ``times[k]``)::

    x'     = x + dt * v * cos(theta)
    y'     = y + dt * v * sin(theta)
    theta' = theta + dt * v * tan(phi) / L        (paper text: theta + dt * v * phi)
    v'     = v
    phi'   = phi + s * dt * c1 * cos(c2 * t)

with ``s = 1`` for the unimodal scenario and before ``switch_time``, ``s = psi`` after. The
process noise is additive, ``N(0, sigma_v^2)`` on ``v`` and ``N(0, sigma_phi^2)`` on
``phi``; an observation is the position plus ``N(0, obs_sigma^2 I)``.

Example:
    >>> import numpy as np
    >>> from flowbelief.vehicle.model import VehicleConfig, VehicleModel
    >>> model = VehicleModel(VehicleConfig())
    >>> model.transition(model.initial, 0, 1.0).round(3).tolist()  # 0.1 s at 6 m/s
    [0.6, 0.0, 0.0, 6.0, 0.005]
"""

from __future__ import annotations

__all__ = ["SCENARIOS", "VARIANTS", "VehicleConfig", "VehicleModel", "time_grid"]

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from flowbelief.limits import MAX_STEPS
from flowbelief.schema import from_dict

SCENARIOS = ("unimodal", "bimodal")
VARIANTS = ("published", "paper-text")


@dataclass(frozen=True)
class VehicleConfig:
    """Every parameter of the vehicle model and its observations; stored with each dataset
    the simulator generates.

    Defaults are the published unimodal scenario; ``VehicleConfig.bimodal()`` gives the other.
    """

    scenario: str = "unimodal"
    variant: str = "published"
    dt: float = 0.1
    horizon: float = 15.0
    wheel_base: float = 2.8
    x0: float = 0.0
    y0: float = 0.0
    theta0: float = 0.0
    v0: float = 6.0
    phi0: float = 0.0
    sigma_v: float = 0.01
    sigma_phi: float = 0.0025
    c1: float = 0.05
    c2: float = 0.5
    switch_time: float = 5.5
    keep_prob: float = 0.1
    obs_sigma: float = 1.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; expected one of {SCENARIOS}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, float | int) and not isinstance(value, bool):
                if not math.isfinite(value):
                    raise ValueError(f"{field.name} must be finite, got {value}")
        for name in ("dt", "horizon", "wheel_base"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("sigma_v", "sigma_phi", "obs_sigma"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not 0.0 < self.keep_prob <= 1.0:
            raise ValueError(f"keep_prob must lie in (0, 1], got {self.keep_prob}")
        if not self.horizon / self.dt <= MAX_STEPS:
            raise ValueError(f"horizon / dt = {self.horizon / self.dt:.3g} steps per trajectory; "
                             f"at most {MAX_STEPS:,} (a larger dt or a shorter horizon)")

    @classmethod
    def bimodal(cls, **overrides: float | str) -> VehicleConfig:
        """The published "traffic circle" scenario (sigma_phi = 0.001, switch at 5.5 s)."""
        params: dict = {"scenario": "bimodal", "sigma_phi": 0.001}
        params.update(overrides)
        return cls(**params)

    @classmethod
    def for_scenario(cls, scenario: str, **overrides: float | str) -> VehicleConfig:
        """The published configuration of ``scenario`` with ``overrides`` applied."""
        if scenario == "bimodal":
            return cls.bimodal(**overrides)
        return cls(scenario=scenario, **overrides)

    @property
    def steps(self) -> int:
        """Number of transitions; the trajectory has ``steps + 1`` states."""
        return int(round(self.horizon / self.dt))

    def noise_free(self) -> VehicleConfig:
        """The same configuration with process and observation noise switched off."""
        return dataclasses.replace(self, sigma_v=0.0, sigma_phi=0.0, obs_sigma=0.0)

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> VehicleConfig:
        """The inverse of ``to_dict`` (checked)."""
        return from_dict(cls, values, "vehicle parameters")


def time_grid(vehicle: VehicleConfig) -> np.ndarray:
    """The time grid ``(steps + 1,)``, accumulated by repeated ``+ dt`` (float64).

    The bimodal switch compares these accumulated times with ``switch_time`` (so transition
    55, at ``t = 5.4999...``, is still before the switch).
    """
    times = np.empty(vehicle.steps + 1)
    t = 0.0
    for k in range(vehicle.steps + 1):
        times[k] = t
        t = t + vehicle.dt
    return times


class VehicleModel:
    """The bicycle model of ``vehicle`` as a state-space model.

    Attributes:
        vehicle: the parameters.
        dim: 5, the state's length; steps: the number of transitions.
        times: ``(steps + 1,)`` the time grid (``time_grid``).
        initial: ``(5,)`` the known initial state.
        noise_factor: ``(5, 2)``, the process noise is ``noise_factor @ N(0, I_2)``.
        obs_matrix: ``(2, 5)``; obs_cov: ``(2, 2)``; target_matrix: ``(2, 5)`` (the
            position).
        branches: ``(G,)`` the values of the published model's discrete ``psi`` (``+1, -1``
            for the bimodal scenario, ``+1`` for the unimodal one); branch_log_prior:
            ``(G,)``, a fair coin.
    """

    def __init__(self, vehicle: VehicleConfig) -> None:
        self.vehicle = vehicle
        self.dim = 5
        self.steps = vehicle.steps
        self.times = time_grid(vehicle)
        self.initial = np.array([vehicle.x0, vehicle.y0, vehicle.theta0, vehicle.v0,
                                 vehicle.phi0])
        self.noise_factor = np.zeros((5, 2))
        self.noise_factor[3, 0] = vehicle.sigma_v
        self.noise_factor[4, 1] = vehicle.sigma_phi
        self.obs_matrix = np.eye(2, 5)
        self.obs_cov = vehicle.obs_sigma ** 2 * np.eye(2)
        self.target_matrix = np.eye(2, 5)
        if vehicle.scenario == "bimodal":
            self.branches = np.array([1.0, -1.0])
            self.branch_log_prior = np.full(2, math.log(0.5))
        else:
            self.branches = np.array([1.0])
            self.branch_log_prior = np.zeros(1)

    def transition(self, state: np.ndarray, k: int | np.ndarray, branch: float | np.ndarray
                   ) -> np.ndarray:
        """One noise-free step from step ``k``.

        Args:
            state: ``[..., 5]`` states at step ``k``.
            k: the step, an int or an integer array broadcastable to ``state[..., 0]``.
            branch: ``psi``, broadcastable to ``state[..., 0]`` (ignored for the unimodal
                scenario and before the switch).

        Returns:
            ``[..., 5]`` the states at step ``k + 1``.
        """
        vehicle = self.vehicle
        x, y, theta, v, phi = np.moveaxis(state, -1, 0)
        dt = vehicle.dt
        t = self.times[k]
        if vehicle.variant == "paper-text":
            turn = v * phi
        else:
            turn = v * np.tan(phi) / vehicle.wheel_base
        if vehicle.scenario == "bimodal":
            sign = np.where(t < vehicle.switch_time, 1.0, branch)
        else:
            sign = 1.0
        increment = sign * dt * vehicle.c1 * np.cos(vehicle.c2 * t)
        return np.stack([x + dt * v * np.cos(theta), y + dt * v * np.sin(theta),
                         theta + dt * turn, v, phi + increment], axis=-1)

    def jacobian(self, state: np.ndarray, k: int | np.ndarray | None = None,
                 branch: float | np.ndarray | None = None) -> np.ndarray:
        """``[..., 5, 5]`` the Jacobian of ``transition`` at ``state``.

        It does not depend on the step or the branch (they enter additively through
        ``phi``).
        """
        vehicle = self.vehicle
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
