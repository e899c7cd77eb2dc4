"""The Belief: a distribution over the target for one context or a batch of contexts.

Everything is in physical units. Highest-density (HPD) regions are the real density level
sets ``{x : log p(x) >= c_p}`` whose probability is ``p``; the threshold ``c_p`` is the
``1 - p`` quantile of ``log p(X)`` for ``X ~ p``, estimated from samples (Hyndman, 1996,
"Computing and graphing highest density regions"); the published shortcut, pushing a
latent-space Gaussian ellipse through the inverse flow, does not give the highest-density
regions of the learned density and is not offered.
"""

from __future__ import annotations

__all__ = ["Belief"]

import numbers

import numpy as np
import torch
from torch import Tensor
from torch.distributions import Distribution

from flowbelief.validation import InputError, as_count, as_numbers, as_probability


class Belief:
    """A belief over a ``D``-dimensional target.

    Args:
        distribution: a torch distribution with batch shape ``[B]``, event shape ``[D]``.
        single: whether this belief is for one context (results drop the batch axis).
        samples: Monte-Carlo sample size for ``mean``, ``cov`` and HPD thresholds.
        seed: seed of those Monte-Carlo samples (results are deterministic).
    """

    def __init__(self, distribution: Distribution, single: bool = False, samples: int = 4096,
                 seed: int = 0) -> None:
        if len(distribution.batch_shape) != 1 or len(distribution.event_shape) != 1:
            raise ValueError("a Belief needs a distribution with batch shape [B] and event "
                             f"shape [D], got {distribution.batch_shape}, "
                             f"{distribution.event_shape}")
        if single and distribution.batch_shape[0] != 1:
            raise ValueError("a single belief needs a batch of one context")
        self.distribution = distribution
        self.single = single
        self.mc_samples = as_count(samples, "samples", minimum=2)
        self.seed = _seed(seed)
        self._cache: dict = {}

    # --- sizes --------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """The target's length ``D``."""
        return int(self.distribution.event_shape[0])

    @property
    def batch_size(self) -> int:
        """The number of contexts ``B``."""
        return int(self.distribution.batch_shape[0])

    def _index(self, index: object) -> int:
        index = as_count(index, "index", minimum=0)
        if index >= self.batch_size:
            raise InputError(f"index {index} out of range for a belief over "
                             f"{self.batch_size} context(s)")
        return index

    def _squeeze(self, value: Tensor, axis: int) -> Tensor:
        return value.squeeze(axis) if self.single else value

    def _points(self, points: Tensor | np.ndarray) -> Tensor:
        """Points as ``[N, B, D]`` (from ``[N, D]`` broadcast to all contexts, or ``[N, B, D]``)."""
        points = torch.as_tensor(as_numbers(points, "points"), dtype=torch.float32)
        if points.ndim == 1 and self.dim == 1:
            points = points[:, None]
        if points.ndim == 2 and points.shape[-1] == self.dim:
            points = points[:, None, :].expand(-1, self.batch_size, -1)
        if points.ndim != 3 or points.shape[1:] != (self.batch_size, self.dim):
            raise InputError(f"points must have shape [N, {self.dim}] or "
                             f"[N, {self.batch_size}, {self.dim}], got {tuple(points.shape)}")
        return points

    # --- density and samples ------------------------------------------------------------
    @torch.no_grad()
    def log_prob(self, points: Tensor | np.ndarray, chunk: int = 65_536) -> Tensor:
        """Log-density (nats, physical units) at ``points``: ``[N]`` (single) or ``[N, B]``."""
        points = self._points(points)
        if points.shape[0] == 0:
            return self._squeeze(torch.zeros(points.shape[:2]), 1)
        chunk = as_count(chunk, "chunk")
        out = torch.cat([self.distribution.log_prob(part) for part in points.split(chunk)])
        return self._squeeze(out, 1)

    @torch.no_grad()
    def sample(self, n: int, seed: int | None = None) -> Tensor:
        """``n`` samples: ``[n, D]`` (single) or ``[n, B, D]``; deterministic given ``seed``
        (and then the global random state is left alone), fresh on every call without."""
        n = as_count(n, "the number of samples")
        if seed is None:  # fresh draws from torch's global generator
            return self._squeeze(self.distribution.sample((n,)), 1)
        seed = _seed(seed)
        with torch.random.fork_rng(devices=[]):  # leaves the global generator as it was
            torch.manual_seed(seed)
            return self._squeeze(self.distribution.sample((n,)), 1)

    def _mc(self) -> tuple[Tensor, Tensor]:
        """Cached Monte-Carlo samples ``[S, B, D]`` and their log-densities ``[S, B]``."""
        if "mc" not in self._cache:
            with torch.no_grad(), torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                x = self.distribution.sample((self.mc_samples,))
                self._cache["mc"] = (x, self.distribution.log_prob(x))
        return self._cache["mc"]

    @property
    def mean(self) -> Tensor:
        """Mean ``[D]`` or ``[B, D]`` (Monte Carlo, float64: no overflow at any scale)."""
        x, _ = self._mc()
        return self._squeeze(x.double().mean(0), 0)

    @property
    def cov(self) -> Tensor:
        """Covariance ``[D, D]`` or ``[B, D, D]`` (Monte Carlo, float64)."""
        x, _ = self._mc()
        x = x.double()
        centred = x - x.mean(0)
        cov = torch.einsum("sbi,sbj->bij", centred, centred) / (x.shape[0] - 1)
        return self._squeeze(cov, 0)

    # --- highest-density regions ---------------------------------------------------------
    def hpd_threshold(self, p: float) -> Tensor:
        """The log-density level ``c_p`` whose superlevel set has probability ``p``.

        Returns:
            ``[]`` (single) or ``[B]``.
        """
        p = as_probability(p)
        _, logp = self._mc()
        level = torch.quantile(logp, 1.0 - p, dim=0)
        return self._squeeze(level, 0)

    def hpd_contains(self, points: Tensor | np.ndarray, p: float) -> Tensor:
        """Whether ``points`` lie in the ``p`` HPD region: ``[N]`` or ``[N, B]`` booleans."""
        return self.log_prob(points) >= self.hpd_threshold(p)

    @torch.no_grad()
    def grid(self, xlim: tuple[float, float], ylim: tuple[float, float], n: int = 200,
             index: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Log-density of context ``index`` on an ``n x n`` grid (2-D targets).

        Returns:
            ``xs (n,)``, ``ys (n,)``, ``logp (n, n)`` with ``logp[i, j]`` at ``(xs[j], ys[i])``.
        """
        if self.dim != 2:
            raise ValueError(f"grid evaluation needs a 2-D target, this one has {self.dim}")
        n = as_count(n, "the grid size n", minimum=2)
        index = self._index(index)
        xs, ys = np.linspace(*_limits(xlim, "xlim"), n), np.linspace(*_limits(ylim, "ylim"), n)
        gx, gy = np.meshgrid(xs, ys)
        points = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], -1), dtype=torch.float32)
        logp = self.log_prob(points) if self.single else self.log_prob(points)[:, index]
        return xs, ys, logp.reshape(n, n).numpy()

    def hpd_area(self, p: float, xlim: tuple[float, float], ylim: tuple[float, float],
                 n: int = 200, index: int = 0) -> float:
        """Area (square units) of the ``p`` HPD region of context ``index``, on a grid."""
        xs, ys, logp = self.grid(xlim, ylim, n, index)
        level = self.hpd_threshold(p)
        level = float(level if self.single else level[index])
        cell = (xs[1] - xs[0]) * (ys[1] - ys[0])
        return float((logp >= level).sum() * cell)

    def bounds(self, index: int = 0, margin: float = 0.25) -> tuple[tuple, tuple]:
        """A plotting box around the Monte-Carlo samples of context ``index``."""
        x, _ = self._mc()
        pts = x[:, self._index(index)].double().numpy()
        lo, hi = np.quantile(pts, 0.0005, axis=0), np.quantile(pts, 0.9995, axis=0)
        # relative padding, so the box fits beliefs at any scale (1e-30 m or 1e30 m)
        pad = np.where(hi > lo, (hi - lo) * margin, 1e-6 * np.maximum(np.abs(lo), 1e-30))
        return (lo[0] - pad[0], hi[0] + pad[0]), (lo[1] - pad[1], hi[1] + pad[1])

    def modes(self, xlim: tuple[float, float] | None = None,
              ylim: tuple[float, float] | None = None, n: int = 200, index: int = 0,
              max_modes: int = 5) -> list[tuple[float, float, float]]:
        """Local maxima of a 2-D belief's density on a grid, highest first.

        Returns:
            ``[(x, y, log_density), ...]`` for maxima inside the 0.997 HPD region.
        """
        from scipy.ndimage import maximum_filter

        if xlim is None or ylim is None:
            bx, by = self.bounds(index)
            xlim = bx if xlim is None else xlim
            ylim = by if ylim is None else ylim
        max_modes = as_count(max_modes, "max_modes")
        xs, ys, logp = self.grid(xlim, ylim, n, index)
        level = self.hpd_threshold(0.997)
        level = float(level if self.single else level[index])
        peaks = (logp == maximum_filter(logp, size=5, mode="nearest")) & (logp >= level)
        rows, cols = np.nonzero(peaks)
        order = np.argsort(-logp[rows, cols])[:max_modes]
        return [(float(xs[cols[i]]), float(ys[rows[i]]), float(logp[rows[i], cols[i]]))
                for i in order]


def _seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise InputError(f"seed must be an integer, got {seed!r}")
    return int(seed)


def _limits(limits: object, name: str) -> tuple[float, float]:
    """A checked plotting interval ``(low, high)`` with ``low < high``."""
    values = as_numbers(limits, name, ndim=1)
    if values.shape != (2,) or not values[0] < values[1]:
        raise InputError(f"{name} must be (low, high) with low < high, got {limits!r}")
    return float(values[0]), float(values[1])
