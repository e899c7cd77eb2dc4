"""Global localization in a known map: a planar robot with odometry and a 2-D laser.

State ``(x, y, heading)`` (m, m, rad; heading circular). **Inputs**: the odometry over each
step, measured speed and turn rate ``(odom_v, odom_w)``, made by an exploration policy that
sees only the scans (it drives on where the beams ahead are long and turns in place,
towards the more open side, where they are short). **Motion**, the odometry motion model in
the body frame (Probabilistic Robotics, ch. 5): the measured step ``delta`` (the arc of
``(odom_v, odom_w)`` over ``dt``) composed with a noise ``eps`` in the frame it ends in::

    x' = x (+) (delta (+) eps),   eps ~ N(0, diag(s_x^2, s_y^2, s_h^2))

with ``s_x = noise_floor + translation_noise |v| dt``, ``s_y`` half of it,
``s_h = heading_floor + rotation_noise |w| dt``. For a given ``x`` and ``delta`` the map
``eps -> x'`` is a rigid motion (Jacobian determinant 1), so the transition's density is
the noise's, exactly. **Sensor**: ``beams`` beams evenly over 360 degrees from the heading,
each range drawn from the beam model (Probabilistic Robotics, ch. 6) around the true range
``r`` (``maps.raycast``: the simulator and the particle filter share it): a hit (a normal
around ``r`` truncated to ``[0, max_range]``), a short reading (an exponential truncated to
``[0, r]``), a max-range reading (a point mass at ``max_range``) or a random one (uniform).
The start pose is uniform over the map's free space (the points ``radius`` from every wall:
the robot's configuration space).

The map is a built-in name (``corridor``, ``hall``), a ROS map_server YAML, or a ``.npy``
grid (with ``map_resolution`` and the origin). The Kalman family needs a Gaussian
description, which this system does not give: its filter is the particle filter (Monte
Carlo localization).
"""

from __future__ import annotations

__all__ = ["Localization"]

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from flowbelief.angles import wrap
from flowbelief.maps.grid import OccupancyMap
from flowbelief.maps.loading import load_map
from flowbelief.maps.raycast import RangeTable, range_table
from flowbelief.systems.base import System

LOG_2PI = math.log(2 * math.pi)


def _arc(u: Tensor, dt: float) -> Tensor:
    """``[n, 3]`` the body-frame step ``(forward, left, turn)`` of speed and turn rate ``u``
    ``[n, 2]`` held for ``dt`` (the arc; a straight line at zero turn rate)."""
    distance, turn = u[:, 0] * dt, u[:, 1] * dt
    forward = distance * torch.sinc(turn / math.pi)  # sin(a) / a
    left = distance * (turn / 2) * torch.sinc(turn / (2 * math.pi)) ** 2  # (1 - cos a) / a
    return torch.stack([forward, left, turn], dim=-1)


def _rotate(xy: Tensor, angle: Tensor) -> Tensor:
    """``[n, 2]`` the vectors ``xy`` rotated by ``angle`` ``[n]``."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], dim=-1)


@dataclass
class Localization(System):
    """A robot with odometry and a laser in a known map (see the module docstring)."""

    map: str = "corridor"
    map_resolution: float = 0.0  # m per cell, for a .npy grid only
    map_origin_x: float = 0.0
    map_origin_y: float = 0.0
    beams: int = 36
    max_range: float = 8.0  # m
    angle_bins: int = 360  # directions of the range table
    hit_std: float = 0.1  # m
    short_rate: float = 0.5  # 1/m
    weight_hit: float = 0.85
    weight_short: float = 0.05
    weight_max: float = 0.05
    weight_random: float = 0.05
    speed: float = 0.5  # m/s
    turn_rate: float = 1.0  # rad/s
    radius: float = 0.2  # m: the robot's; start poses keep it from walls, and so does the policy
    clearance: float = 0.7  # m: the policy turns where the beams ahead are shorter
    wander: float = 0.3  # rad/s: the policy's random change of turn rate per step
    noise_floor: float = 0.01  # m
    translation_noise: float = 0.1  # per m travelled
    heading_floor: float = 0.01  # rad
    rotation_noise: float = 0.1  # per rad turned

    state_names = ("x", "y", "heading")
    angles = ("heading",)
    input_names = ("odom_v", "odom_w")
    units = {"x": "m", "y": "m", "heading": "rad", "odom_v": "m/s", "odom_w": "rad/s"}

    def __post_init__(self) -> None:
        if isinstance(self.beams, bool) or not isinstance(self.beams, int) or self.beams < 1:
            raise ValueError(f"beams must be a positive integer, got {self.beams!r}")
        weights = (self.weight_hit, self.weight_short, self.weight_max, self.weight_random)
        if min(weights) < 0 or abs(sum(weights) - 1.0) > 1e-9:
            raise ValueError(f"the beam model's weights (hit, short, max, random) must be "
                             f"non-negative and sum to 1, got {weights}")
        for name in ("max_range", "hit_std", "short_rate", "speed", "turn_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if Path(self.map).suffix.lower() in (".yaml", ".yml", ".npy"):  # a file: recorded
            self.map = str(Path(self.map).resolve())  # by where it is, wherever the run is

    def fingerprints(self) -> dict[str, str]:
        """The map's content hash, recorded with the data (``loading.record``)."""
        return {"map": self.grid.fingerprint()}

    @property
    def observation_names(self) -> tuple[str, ...]:  # type: ignore[override]
        """``range_00``, ``range_01``, ...: one per beam."""
        return tuple(f"range_{k:02d}" for k in range(self.beams))

    @property
    def grid(self) -> OccupancyMap:
        """The map (``maps.loading.load_map``, cached per process while its file is
        unchanged)."""
        return load_map(self.map, resolution=self.map_resolution or None,
                        origin=(self.map_origin_x, self.map_origin_y))

    @property
    def table(self) -> RangeTable:
        """The range table both the simulator and the particle filter read."""
        return range_table(self.grid, self.max_range, self.angle_bins)

    @property
    def offsets(self) -> Tensor:
        """``[K]`` the beams' directions from the heading, ``2 pi k / K`` wrapped."""
        return wrap(torch.arange(self.beams, dtype=torch.float64) * (2 * math.pi / self.beams))

    # --- the protocol ---------------------------------------------------------------------
    def initial(self, n: int, generator: torch.Generator) -> Tensor:
        """Poses uniform over the free space (its points ``radius`` from every wall),
        headings uniform."""
        xy = self.grid.sample_free(n, generator, margin=self.radius)
        heading = (torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
        return torch.cat([xy, heading[:, None]], dim=-1)

    def inputs(self, t: float | Tensor, past_inputs: Tensor, past_observations: Tensor,
               generator: torch.Generator) -> Tensor:
        """``[n, 2]`` the next step's speed and turn rate from the last scan (and the last
        turn rate): on where the beams ahead are long and no wall beside it is nearer than
        its radius, else turn in place."""
        scan = past_observations[:, -1]  # [n, K]
        ahead = self.offsets.abs() <= math.pi / 6
        front = torch.quantile(scan[:, ahead], 0.25, dim=-1)
        beside = torch.quantile(scan[:, self.offsets.abs() <= math.pi / 2], 0.1, dim=-1)
        left = scan[:, self.offsets > 0].mean(-1)
        right = scan[:, self.offsets < 0].mean(-1)
        previous = past_inputs[:, -1, 1] if past_inputs.shape[1] else torch.zeros(len(scan),
                                                                                 dtype=scan.dtype)
        side = torch.where(left >= right, 1.0, -1.0)
        turning = previous.abs() >= 0.99 * self.turn_rate  # keep turning the same way
        side = torch.where(turning, torch.sign(previous), side)
        noise = torch.randn(len(scan), 2, generator=generator, dtype=torch.float64)
        cruise_v = self.speed * (1 + 0.2 * noise[:, 0]).clamp(0.5, 1.5)
        cruise_w = (0.7 * previous * ~turning + self.wander * noise[:, 1]).clamp(
            -0.9 * self.turn_rate, 0.9 * self.turn_rate)
        blocked = (front < self.clearance) | (beside < self.radius + 0.05)
        v = torch.where(blocked, torch.zeros_like(cruise_v), cruise_v)
        w = torch.where(blocked, side * self.turn_rate, cruise_w)
        return torch.stack([v, w], dim=-1)

    def noise_std(self, u: Tensor, dt: float) -> Tensor:
        """``[n, 3]`` the body-frame noise's standard deviations."""
        travel = u[:, 0].abs() * dt
        s_x = self.noise_floor + self.translation_noise * travel
        s_h = self.heading_floor + self.rotation_noise * u[:, 1].abs() * dt
        return torch.stack([s_x, 0.5 * s_x, s_h], dim=-1)

    def _mean(self, x: Tensor, step: Tensor) -> Tensor:
        """``[n, 3]`` ``x (+) step``."""
        xy = x[:, :2] + _rotate(step[:, :2], x[:, 2])
        return torch.cat([xy, wrap(x[:, 2:] + step[:, 2:])], dim=-1)

    def transition(self, x: Tensor, t: float | Tensor, dt: float, generator: torch.Generator,
                   u: Tensor) -> Tensor:
        """``x (+) (delta (+) eps)``."""
        step = _arc(u, dt)
        eps = torch.randn(x.shape, generator=generator, dtype=torch.float64) * \
            self.noise_std(u, dt)
        noisy = torch.cat([step[:, :2] + _rotate(eps[:, :2], step[:, 2]),
                           step[:, 2:] + eps[:, 2:]], dim=-1)
        return self._mean(x, noisy)

    def transition_log_prob(self, x_next: Tensor, x: Tensor, t: float | Tensor, dt: float,
                            u: Tensor) -> Tensor:
        """``log N(eps; 0, diag(s^2))`` of the noise that maps ``x`` to ``x_next``."""
        step = _arc(u, dt)
        moved = x_next[:, :2] - x[:, :2] - _rotate(step[:, :2], x[:, 2])
        eps_xy = _rotate(moved, -(x[:, 2] + step[:, 2]))
        eps_h = wrap(x_next[:, 2] - x[:, 2] - step[:, 2])
        eps = torch.cat([eps_xy, eps_h[:, None]], dim=-1)
        std = self.noise_std(u, dt)
        z = eps / std
        return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)

    def true_ranges(self, x: Tensor) -> Tensor:
        """``[n, K]`` the ranges of the beams from the poses ``x`` (0 inside walls)."""
        return self.table.ranges(x, self.offsets).clamp(0.0, self.max_range)

    def observe(self, x: Tensor, t: float | Tensor, generator: torch.Generator) -> Tensor:
        """A scan from the beam model.

        Raises:
            ValueError: a pose outside the map's free space (a robot inside a wall, or off
                the map: a policy or parameters that let it drive there).
        """
        outside = ~self.grid.is_free(x[:, :2])
        if bool(outside.any()):
            where = [round(float(v), 3) for v in x[outside][0, :2]]
            raise ValueError(f"{int(outside.sum())} poses lie outside the free space of "
                             f"{self.grid.name or self.map} (the first at x, y = {where}); "
                             "a larger radius or clearance keeps the robot off the walls")
        r = self.true_ranges(x)
        zmax, std = self.max_range, self.hit_std
        weights = torch.tensor([self.weight_hit, self.weight_short, self.weight_max,
                                self.weight_random], dtype=torch.float64)
        kind = torch.multinomial(weights, r.numel(), replacement=True,
                                 generator=generator).reshape(r.shape)
        uniform = torch.rand(r.shape + (2,), generator=generator, dtype=torch.float64)
        normal = torch.distributions.Normal(r, std)
        low, high = normal.cdf(torch.zeros_like(r)), normal.cdf(torch.full_like(r, zmax))
        hit = (r + std * torch.special.ndtri(low + uniform[..., 0] * (high - low)))
        hit = hit.clamp(0.0, zmax)
        lam = self.short_rate
        short = -torch.log1p(-uniform[..., 0] * (-torch.expm1(-lam * r))) / lam
        random = uniform[..., 1] * zmax
        value = torch.stack([hit, short, torch.full_like(r, zmax), random], dim=-1)
        return value.gather(-1, kind[..., None])[..., 0]

    def observation_log_prob(self, z: Tensor, x: Tensor, t: float | Tensor) -> Tensor:
        """``[n]`` the beam model's log-likelihood of the scans ``z`` ``[n, K]``, beams
        independent; a max-range reading has the point mass ``weight_max``.

        Raises:
            ValueError: scans of another width than ``beams``.
        """
        if z.shape[-1] != self.beams:
            raise ValueError(f"a scan holds {self.beams} ranges (beams), got {z.shape[-1]}")
        r = self.true_ranges(x)
        zmax, std, lam = self.max_range, self.hit_std, self.short_rate
        normal = torch.distributions.Normal(r, std)
        mass = normal.cdf(torch.full_like(r, zmax)) - normal.cdf(torch.zeros_like(r))
        hit = torch.exp(normal.log_prob(z)) / mass
        short = torch.where((z <= r) & (r > 0),
                            lam * torch.exp(-lam * z) / (-torch.expm1(-lam * r)).clamp_min(1e-300),
                            torch.zeros_like(z))
        density = self.weight_hit * hit + self.weight_short * short + self.weight_random / zmax
        at_max = z == zmax
        value = torch.where(at_max, torch.full_like(z, self.weight_max), density)
        value = torch.where((z < 0) | (z > zmax), torch.zeros_like(z), value)
        return torch.log(value).sum(-1)
