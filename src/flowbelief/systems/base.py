"""The state-space model protocol: what a system written by a user provides.

A system is a dataclass whose fields are its parameters (numbers, strings, booleans),
settable from the command line (``--set system.KEY=VALUE``) and recorded in every file and
run it makes. It is written in torch, batched over ``n`` states, in float64::

    from dataclasses import dataclass
    import math, torch
    from flowbelief.systems import System, normal_log_prob

    @dataclass
    class Pendulum(System):
        gravity: float = 9.81      # m/s^2
        length: float = 1.0        # m
        process_std: float = 0.2   # rad/s per sqrt(s), on the angular rate
        sensor_std: float = 0.1    # m, on the bob's height

        state_names = ("theta", "omega")
        observation_names = ("height",)
        angles = ("theta",)

        def initial(self, n, generator):
            theta = (torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
            return torch.stack([theta, torch.zeros(n, dtype=torch.float64)], -1)
        ...

**Required** (shapes: states ``[n, Dx]``, observations ``[n, Dz]``):

- ``state_names``, ``observation_names``: tuples of str; ``angles``: the names, among both,
  of the circular dimensions (radians; wrapped to ``[-pi, pi)`` after every transition and
  observation); ``units``: optional ``{name: unit}``.
- ``initial(n, generator) -> [n, Dx]``: draws of ``x_0`` at ``t_0 = 0``.
- ``transition(x, t, dt, generator[, u]) -> [n, Dx]``: a draw of the state ``dt`` seconds
  after time ``t``.
- ``observe(x, t, generator) -> [n, Dz]``: a draw of the observation of ``x`` at ``t``.
- ``observation_log_prob(z, x, t) -> [n]``: its log-density (``-inf`` is legitimate; NaN
  and ``+inf`` are errors).

``GaussianSystem`` derives the draws and the densities from the Gaussian description, so a
system with additive Gaussian noise writes only ``initial``, ``transition_mean``,
``process_noise``, ``observation_mean`` and ``observation_noise``.

**Optional**:

- ``transition_log_prob(x_next, x, t, dt[, u]) -> [n]``: the transition's density; the
  particle filter needs it to score its belief at a true state.
- The Gaussian description, for the Kalman family (``ukf``, ``ekf``):
  ``transition_mean(x, t, dt[, u]) -> [n, Dx]``, ``process_noise(x, t, dt[, u]) -> [Dx, Dx]`` or
  ``[n, Dx, Dx]``, ``observation_mean(x, t) -> [n, Dz]``, ``observation_noise(x, t) ->
  [Dz, Dz]`` or ``[n, Dz, Dz]``.

**Known inputs** (odometry, IMU readings, commands), optional: a system that declares
``input_names`` (a tuple of str) gets the input applied over each step as one more
argument, ``u`` ``[n, Du]``, of ``transition``, ``transition_log_prob`` and the Gaussian
description's ``transition_mean`` and ``process_noise`` (a system without inputs is called
without it), and says how its inputs are made:

- ``inputs(t, past_inputs, past_observations, generator) -> [n, Du]``: the input ``u_k``
  applied over ``[t_k, t_k + dt)``, from the inputs before it ``[n, k, Du]`` and the
  observations up to ``z_k`` ``[n, k + 1, Dz]``, never from the true state (a policy that
  saw ``x`` would leak information every filter ignores).

Conventions: ``t`` is a float or a ``[n]`` tensor (histories in one batch sit at different
times); rows are independent (the EKF's Jacobians are ``torch.func.jacrev`` of the row
sum); ``x_0 ~ initial`` at ``t_0``; ``z_k`` is drawn from ``x_k``; ``u_k`` is held over
``[t_k, t_k+1)``. Discrete latents are not part of this version of the protocol.
"""

from __future__ import annotations

__all__ = ["GAUSSIAN_METHODS", "GaussianSystem", "System", "has_gaussian",
           "has_transition_density", "normal_log_prob", "wrap_angle"]

import math
from typing import ClassVar

import torch
from torch import Tensor
from torch.distributions import MultivariateNormal

from flowbelief.angles import wrap

# the four methods of the Gaussian description (all or none)
GAUSSIAN_METHODS = ("transition_mean", "process_noise", "observation_mean",
                    "observation_noise")

LOG_2PI = math.log(2 * math.pi)


class System:
    """The base a system may derive from (not required: the protocol is what counts).

    It declares the protocol's attributes with empty defaults and documents each method;
    subclasses are dataclasses whose fields are the parameters.
    """

    state_names: ClassVar[tuple[str, ...]] = ()
    observation_names: ClassVar[tuple[str, ...]] = ()
    angles: ClassVar[tuple[str, ...]] = ()
    units: ClassVar[dict[str, str]] = {}
    input_names: ClassVar[tuple[str, ...]] = ()

    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n, Dx]`` draws of the initial state ``x_0`` (at ``t_0 = 0``)."""
        raise NotImplementedError(f"{type(self).__name__} does not define initial()")

    def transition(self, x: Tensor, t: float | Tensor, dt: float,
                   generator: torch.Generator, *u: Tensor) -> Tensor:
        """``[n, Dx]`` a draw of the state ``dt`` seconds after ``x`` ``[n, Dx]`` at ``t``
        (``u``: the input ``[n, Du]`` over the step, for a system with ``input_names``)."""
        raise NotImplementedError(f"{type(self).__name__} does not define transition()")

    def observe(self, x: Tensor, t: float | Tensor, generator: torch.Generator) -> Tensor:
        """``[n, Dz]`` a draw of the observation of ``x`` ``[n, Dx]`` at ``t``."""
        raise NotImplementedError(f"{type(self).__name__} does not define observe()")

    def observation_log_prob(self, z: Tensor, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n]`` ``log p(z | x)`` for ``z`` ``[n, Dz]`` and ``x`` ``[n, Dx]``."""
        raise NotImplementedError(
            f"{type(self).__name__} does not define observation_log_prob()")


def has_gaussian(system: object) -> bool:
    """Whether ``system`` gives the Gaussian description (all four of its methods)."""
    return all(callable(getattr(system, name, None)) for name in GAUSSIAN_METHODS)


def has_transition_density(system: object) -> bool:
    """Whether ``system`` gives ``transition_log_prob``."""
    return callable(getattr(system, "transition_log_prob", None))


def wrap_angle(values: Tensor) -> Tensor:
    """``values`` wrapped to ``[-pi, pi)`` (``flowbelief.angles.wrap``: values already there
    kept bit for bit, never ``pi`` itself)."""
    return wrap(values)


def normal_log_prob(value: Tensor, mean: Tensor, std: float | Tensor) -> Tensor:
    """``[n]`` the log-density of independent normals ``N(mean, std^2)`` per column, summed
    over the last dimension (``value``, ``mean``: ``[n, D]``; ``std``: a float or ``[D]``)."""
    std = torch.as_tensor(std, dtype=value.dtype)
    z = (value - mean) / std
    return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)


def _noise_factor(cov: Tensor, n: int, draw: bool = False) -> Tensor:
    """``[n, D, D]`` lower Cholesky factors of a ``[D, D]`` or ``[n, D, D]`` covariance;
    for a draw, a singular one (no noise on some or all components) is factored through
    its eigenvalues instead (any ``L`` with ``L L^T = cov`` draws the same noise)."""
    cov = cov.to(torch.float64)
    root, info = torch.linalg.cholesky_ex(cov)
    if draw and bool((info > 0).any()):
        values, vectors = torch.linalg.eigh(cov)
        root = vectors * values.clamp_min(0.0).sqrt()[..., None, :]
    elif bool((info > 0).any()):
        raise ValueError("the noise covariance is not positive definite: a density needs "
                         "noise on every component")
    return root.expand(n, *root.shape[-2:]) if root.dim() == 2 else root


def _wrapped(residual: Tensor, names: tuple[str, ...], angles: tuple[str, ...]) -> Tensor:
    """``residual`` with its angle columns (named in ``angles``) wrapped."""
    mask = torch.tensor([n in angles for n in names])
    return torch.where(mask, wrap_angle(residual), residual) if bool(mask.any()) else residual


class GaussianSystem(System):
    """A system with additive Gaussian noise, written as filterpy's ``f``, ``Q``, ``h``,
    ``R``: define ``initial``, ``transition_mean``, ``process_noise``, ``observation_mean``
    and ``observation_noise``; the draws (``transition``, ``observe``) and the densities
    (``transition_log_prob``, ``observation_log_prob``, angles' residuals wrapped) follow.

    The densities of angles are the nearest wrap's normal: exact to within the mass beyond
    ``pi`` of the noise (negligible for a standard deviation under about 1 rad).
    """

    def transition(self, x: Tensor, t: float | Tensor, dt: float,
                   generator: torch.Generator, *u: Tensor) -> Tensor:
        """``f(x[, u]) + L w``, ``L L^T = Q``, ``w ~ N(0, I)``."""
        root = _noise_factor(self.process_noise(x, t, dt, *u), x.shape[0], draw=True)
        noise = torch.randn(x.shape, generator=generator, dtype=torch.float64)
        return self.transition_mean(x, t, dt, *u) + (root @ noise[..., None])[..., 0]

    def transition_log_prob(self, x_next: Tensor, x: Tensor, t: float | Tensor,
                            dt: float, *u: Tensor) -> Tensor:
        """``log N(x_next - f(x[, u]); 0, Q)``, angles' residuals wrapped."""
        residual = _wrapped(x_next - self.transition_mean(x, t, dt, *u), self.state_names,
                            self.angles)
        root = _noise_factor(self.process_noise(x, t, dt, *u), x.shape[0])
        return MultivariateNormal(torch.zeros_like(residual), scale_tril=root).log_prob(residual)

    def observe(self, x: Tensor, t: float | Tensor, generator: torch.Generator) -> Tensor:
        """``h(x) + L v``, ``L L^T = R``, ``v ~ N(0, I)``."""
        mean = self.observation_mean(x, t)
        root = _noise_factor(self.observation_noise(x, t), x.shape[0], draw=True)
        noise = torch.randn(mean.shape, generator=generator, dtype=torch.float64)
        return mean + (root @ noise[..., None])[..., 0]

    def observation_log_prob(self, z: Tensor, x: Tensor, t: float | Tensor) -> Tensor:
        """``log N(z - h(x); 0, R)``, angles' residuals (bearings) wrapped."""
        residual = _wrapped(z - self.observation_mean(x, t), self.observation_names,
                            self.angles)
        root = _noise_factor(self.observation_noise(x, t), x.shape[0])
        return MultivariateNormal(torch.zeros_like(residual), scale_tril=root).log_prob(residual)
