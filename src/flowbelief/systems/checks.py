"""A user's system behind checks: every method's output is checked for its shape and its
values, and a wrong one is refused naming the method (``SystemModelError``), never a
traceback from deep inside a filter.

``CheckedSystem(system)`` also does what the protocol promises the system need not: the
outputs in float64, angles wrapped to ``[-pi, pi)`` after every draw, noise matrices
broadcast to ``[n, D, D]``.
"""

from __future__ import annotations

__all__ = ["CheckedSystem", "SystemModelError"]

import dataclasses
import math

import torch
from torch import Tensor

from flowbelief.systems.base import (
    GAUSSIAN_METHODS,
    has_gaussian,
    has_transition_density,
    wrap_angle,
)


class SystemModelError(ValueError):
    """A system that breaks the protocol: a missing attribute or method, wrong shapes, NaN
    or infinite values (the message names the system and the method)."""


def _names(system: object, attribute: str, required: bool = True) -> tuple[str, ...]:
    """The tuple of column names ``system.attribute``, checked."""
    label = type(system).__name__
    names = getattr(system, attribute, ())
    if isinstance(names, str) or not isinstance(names, tuple | list) or \
            not all(isinstance(n, str) and n for n in names):
        raise SystemModelError(f"{label}.{attribute} must be a tuple of names (str), got "
                               f"{names!r}")
    if required and not names:
        raise SystemModelError(f"{label}.{attribute} is empty: name every column")
    if len(set(names)) != len(names):
        raise SystemModelError(f"{label}.{attribute} names a column twice: {list(names)}")
    return tuple(names)


class CheckedSystem:
    """``system`` with every output checked (see the module docstring).

    Attributes:
        system: the user's system; name: its class's name.
        state_names, observation_names, angles: its columns.
        input_names: its known inputs (empty: none; ``base``'s "Known inputs").
        state_angles: ``[Dx]`` bool; observation_angles: ``[Dz]`` bool; input_angles:
            ``[Du]`` bool.
        gaussian: whether it gives the Gaussian description (``ukf``, ``ekf``).
        transition_density: whether it gives ``transition_log_prob`` (``pf`` scoring).

    Raises:
        SystemModelError: a system that breaks the protocol's declarations.
    """

    def __init__(self, system: object) -> None:
        self.system = system
        self.name = type(system).__name__
        if not dataclasses.is_dataclass(system) or isinstance(system, type):
            raise SystemModelError(f"{self.name} must be a dataclass instance (its fields are "
                                   "its parameters)")
        for method in ("initial", "transition", "observe", "observation_log_prob"):
            if not callable(getattr(system, method, None)):
                raise SystemModelError(f"{self.name} lacks the method {method}()")
        self.state_names = _names(system, "state_names")
        self.observation_names = _names(system, "observation_names")
        self.input_names = _names(system, "input_names", required=False)
        for first, second, what in ((self.state_names, self.observation_names,
                                     "a state and an observation"),
                                    (self.state_names, self.input_names, "a state and an input"),
                                    (self.observation_names, self.input_names,
                                     "an observation and an input")):
            clash = sorted(set(first) & set(second))
            if clash:
                raise SystemModelError(f"{self.name}: {clash} named both {what}; name them "
                                       "differently")
        if self.input_names and not callable(getattr(system, "inputs", None)):
            raise SystemModelError(f"{self.name} declares input_names but lacks the method "
                                   "inputs() that makes them")
        self.angles = _names(system, "angles", required=False)
        unknown = sorted(set(self.angles) - set(self.state_names) - set(self.observation_names)
                         - set(self.input_names))
        if unknown:
            raise SystemModelError(f"{self.name}.angles names {unknown}, neither states, "
                                   "observations nor inputs")
        self.state_angles = torch.tensor([n in self.angles for n in self.state_names])
        self.observation_angles = torch.tensor([n in self.angles
                                                for n in self.observation_names])
        self.input_angles = torch.tensor([n in self.angles for n in self.input_names])
        given = [m for m in GAUSSIAN_METHODS if callable(getattr(system, m, None))]
        if given and len(given) != len(GAUSSIAN_METHODS):
            missing = sorted(set(GAUSSIAN_METHODS) - set(given))
            raise SystemModelError(f"{self.name} gives part of the Gaussian description: "
                                   f"{missing} missing (all four, or none)")
        self.gaussian = has_gaussian(system)
        self.transition_density = has_transition_density(system)

    @property
    def state_dim(self) -> int:
        """``Dx``."""
        return len(self.state_names)

    @property
    def observation_dim(self) -> int:
        """``Dz``."""
        return len(self.observation_names)

    @property
    def input_dim(self) -> int:
        """``Du`` (0: a system without inputs)."""
        return len(self.input_names)

    @property
    def recorded_dim(self) -> int:
        """``Dz + Du``: the columns a dataset records per step (observations, then the
        input that led to the step)."""
        return self.observation_dim + self.input_dim

    def parameters(self) -> dict:
        """The system's parameters (its dataclass fields) as plain data."""
        return dataclasses.asdict(self.system)

    # --- the checks -----------------------------------------------------------------------
    def _call(self, method: str, *args: object) -> Tensor:
        try:
            value = getattr(self.system, method)(*args)
        except SystemModelError:
            raise
        except Exception as error:  # a user's code: any failure is named, with its cause
            raise SystemModelError(f"{self.name}.{method}() failed: "
                                   f"{type(error).__name__}: {error}") from error
        if not isinstance(value, Tensor):
            raise SystemModelError(f"{self.name}.{method}() must return a torch tensor, got "
                                   f"{type(value).__name__}")
        return value.to(torch.float64)

    def _rows(self, method: str, value: Tensor, shape: tuple[int, ...],
              finite: bool = True) -> Tensor:
        if tuple(value.shape) != shape:
            raise SystemModelError(f"{self.name}.{method}() returned shape "
                                   f"{tuple(value.shape)}; expected {shape}")
        if finite and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise SystemModelError(f"{self.name}.{method}() returned {bad} NaN or infinite "
                                   "values")
        return value

    def _log_density(self, method: str, value: Tensor, n: int) -> Tensor:
        self._rows(method, value, (n,), finite=False)
        if torch.isnan(value).any() or (value == math.inf).any():
            raise SystemModelError(f"{self.name}.{method}() returned NaN or +inf "
                                   "log-densities (-inf is allowed)")
        return value

    def _noise(self, method: str, value: Tensor, n: int, d: int) -> Tensor:
        if value.dim() == 2:
            value = self._rows(method, value, (d, d)).expand(n, d, d)
        else:
            value = self._rows(method, value, (n, d, d))
        if not torch.allclose(value, value.transpose(-1, -2), rtol=1e-9, atol=1e-12):
            raise SystemModelError(f"{self.name}.{method}() is not symmetric")
        return value

    def _wrapped(self, value: Tensor, angles: Tensor) -> Tensor:
        if bool(angles.any()):
            value = torch.where(angles, wrap_angle(value), value)
        return value

    # --- the protocol -----------------------------------------------------------------------
    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n, Dx]`` checked draws of ``x_0``, angles wrapped."""
        value = self._rows("initial", self._call("initial", n, generator),
                           (n, self.state_dim))
        return self._wrapped(value, self.state_angles)

    def _input(self, method: str, u: Tensor | None, n: int) -> tuple[Tensor, ...]:
        """The extra argument ``(u,)`` of a system with inputs (``()`` without: ``u`` None
        or of no columns), checked against the ``n`` states it goes with."""
        if not self.input_names:
            if u is not None and u.shape[-1] != 0:
                raise SystemModelError(f"{self.name}.{method}() was given inputs, but "
                                       f"{self.name} declares no input_names")
            return ()
        if u is None:
            raise SystemModelError(f"{self.name}.{method}() needs its inputs "
                                   f"({', '.join(self.input_names)}); none were given")
        u = torch.as_tensor(u, dtype=torch.float64)
        if tuple(u.shape) != (n, self.input_dim) or not torch.isfinite(u).all():
            raise SystemModelError(f"{self.name}.{method}(): inputs must be finite, of shape "
                                   f"{(n, self.input_dim)}; got {tuple(u.shape)}")
        return (u,)

    def inputs(self, t: float | Tensor, past_inputs: Tensor, past_observations: Tensor,
               generator: torch.Generator) -> Tensor:
        """``[n, Du]`` the checked input over ``[t_k, t_k + dt)`` from the inputs before it
        ``[n, k, Du]`` and the observations up to ``z_k`` ``[n, k + 1, Dz]``, angles
        wrapped."""
        n = past_observations.shape[0]
        value = self._rows("inputs", self._call("inputs", t, past_inputs, past_observations,
                                                generator), (n, self.input_dim))
        return self._wrapped(value, self.input_angles)

    def transition(self, x: Tensor, t: float | Tensor, dt: float,
                   generator: torch.Generator, u: Tensor | None = None) -> Tensor:
        """``[n, Dx]`` a checked draw of the next state (``u``: the input over the step, for
        a system with inputs), angles wrapped."""
        extra = self._input("transition", u, x.shape[0])
        value = self._rows("transition", self._call("transition", x, t, dt, generator, *extra),
                           tuple(x.shape))
        return self._wrapped(value, self.state_angles)

    def observe(self, x: Tensor, t: float | Tensor, generator: torch.Generator) -> Tensor:
        """``[n, Dz]`` a checked draw of the observation, angles wrapped."""
        value = self._rows("observe", self._call("observe", x, t, generator),
                           (x.shape[0], self.observation_dim))
        return self._wrapped(value, self.observation_angles)

    def observation_log_prob(self, z: Tensor, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n]`` checked ``log p(z | x)``."""
        return self._log_density("observation_log_prob",
                                 self._call("observation_log_prob", z, x, t), x.shape[0])

    def transition_log_prob(self, x_next: Tensor, x: Tensor, t: float | Tensor,
                            dt: float, u: Tensor | None = None) -> Tensor:
        """``[n]`` checked ``log p(x_next | x[, u])``.

        Raises:
            SystemModelError: the system gives no ``transition_log_prob``.
        """
        if not self.transition_density:
            raise SystemModelError(f"{self.name} gives no transition_log_prob()")
        extra = self._input("transition_log_prob", u, x.shape[0])
        return self._log_density("transition_log_prob",
                                 self._call("transition_log_prob", x_next, x, t, dt, *extra),
                                 x.shape[0])

    def _require_gaussian(self) -> None:
        if not self.gaussian:
            raise SystemModelError(
                f"{self.name} gives no Gaussian description ({', '.join(GAUSSIAN_METHODS)})")

    def transition_mean(self, x: Tensor, t: float | Tensor, dt: float,
                        u: Tensor | None = None) -> Tensor:
        """``[n, Dx]`` the checked transition mean."""
        self._require_gaussian()
        extra = self._input("transition_mean", u, x.shape[0])
        return self._rows("transition_mean", self._call("transition_mean", x, t, dt, *extra),
                          tuple(x.shape))

    def process_noise(self, x: Tensor, t: float | Tensor, dt: float,
                      u: Tensor | None = None) -> Tensor:
        """``[n, Dx, Dx]`` the checked process noise covariance."""
        self._require_gaussian()
        extra = self._input("process_noise", u, x.shape[0])
        return self._noise("process_noise", self._call("process_noise", x, t, dt, *extra),
                           x.shape[0], self.state_dim)

    def observation_mean(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n, Dz]`` the checked observation mean."""
        self._require_gaussian()
        return self._rows("observation_mean", self._call("observation_mean", x, t),
                          (x.shape[0], self.observation_dim))

    def observation_noise(self, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n, Dz, Dz]`` the checked observation noise covariance."""
        self._require_gaussian()
        return self._noise("observation_noise", self._call("observation_noise", x, t),
                           x.shape[0], self.observation_dim)
