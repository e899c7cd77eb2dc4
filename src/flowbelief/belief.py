"""The Belief: a ``torch.distributions.Distribution`` over the target, for one context or a
batch of contexts, with highest-density regions on top.

Everything is in physical units. ``batch_shape`` is the contexts' shape (``[]`` for one
history, ``[B]`` for ``B``), ``event_shape`` is ``[D]`` (the target). ``log_prob``,
``sample`` and ``rsample`` follow torch's broadcasting rules and keep gradients (to the
model's parameters and, where the belief was built from a context tensor, to the context)
unless the caller runs them under ``torch.no_grad()`` or ``torch.inference_mode()``.
``mean``, ``covariance_matrix``, ``variance`` and ``entropy()`` are Monte-Carlo estimates
(a sample of ``samples`` draws, fixed by ``seed``; ``moments()`` gives their standard
errors); they carry no gradients.

Highest-density (HPD) regions are the real density level sets ``{x : log p(x) >= c_p}``
whose probability is ``p``; the threshold ``c_p`` is the ``1 - p`` quantile of
``log p(X)`` for ``X ~ p``, estimated from samples (Hyndman, 1996, "Computing and graphing
highest density regions"); the published shortcut, pushing a latent-space Gaussian ellipse
through the inverse flow, does not give the highest-density regions of the learned density
and is not offered.

Counts are bounded before anything is allocated (``flowbelief.validation``): one sampling
call (``sample``, ``rsample``, the Monte-Carlo moments) draws at most ``MAX_DRAWS``
(10,000,000) points over the whole batch, a density grid has at most ``MAX_GRID`` (4,096)
points per side, and a belief holds at most ``MAX_CONTEXTS`` (10,000,000) contexts.
"""

from __future__ import annotations

__all__ = ["Belief", "Moments"]

import math
import numbers
import operator
from typing import NamedTuple

import numpy as np
import torch
from scipy.ndimage import maximum_filter
from torch import Tensor
from torch.distributions import (
    Distribution,
    constraints,
)

from flowbelief.belief_sources import BeliefSource, DistributionSource
from flowbelief.validation import (
    MAX_CONTEXTS,
    MAX_DRAWS,
    MAX_GRID,
    InputError,
    as_count,
    as_device,
    as_numbers,
    as_probability,
)


class Moments(NamedTuple):
    """Monte-Carlo moments of a belief, each with its standard error (float64).

    Shapes: ``mean``, ``mean_se`` ``[*batch, D]``; ``covariance``, ``covariance_se``
    ``[*batch, D, D]``; ``entropy``, ``entropy_se`` ``[*batch]`` (nats); ``samples``: the
    number of draws they come from.
    """

    mean: Tensor
    mean_se: Tensor
    covariance: Tensor
    covariance_se: Tensor
    entropy: Tensor
    entropy_se: Tensor
    samples: int


class Belief(Distribution):
    """A belief over a ``D``-dimensional target (a ``torch.distributions.Distribution``).

    Args:
        source: a torch distribution with batch shape ``[B]`` and event shape ``[D]``, or a
            ``BeliefSource`` (a model's ``ModelSource``).
        single: a belief for one context (``batch_shape = []``; ``source`` holds one).
        samples: Monte-Carlo sample size for ``mean``, ``covariance_matrix``, ``entropy``
            and the HPD thresholds (at most ``MAX_DRAWS`` over the whole batch).
        seed: seed of those Monte-Carlo samples (results are deterministic).
        rows: which of the source's contexts the batch holds (shape = ``batch_shape``);
            by default all of them, in order (or the one, with ``single``).
    """

    arg_constraints: dict = {}
    support = constraints.real_vector

    def __init__(self, source: Distribution | BeliefSource, single: bool = False,
                 samples: int = 4096, seed: int = 0, rows: Tensor | None = None) -> None:
        if isinstance(source, Distribution):
            source = DistributionSource(source)
        self.source = source
        self._every = rows is None  # the batch is every context of the source, in order
        if rows is None:
            if single and source.size != 1:
                raise ValueError("a single belief needs a batch of one context")
            rows = torch.tensor(0) if single else torch.arange(source.size)
        self.rows = rows.to(device="cpu", dtype=torch.long)
        self._flat = self.rows.reshape(-1)
        self.mc_samples = as_count(samples, "samples", minimum=2, maximum=MAX_DRAWS)
        self.seed = _seed(seed)
        self._cache: dict = {}
        super().__init__(self.rows.shape, torch.Size([source.dim]), validate_args=False)

    # --- sizes, devices, the batch -------------------------------------------------------
    @property
    def dim(self) -> int:
        """The target's length ``D``."""
        return int(self.event_shape[0])

    @property
    def batch_size(self) -> int:
        """The number of contexts (the product of ``batch_shape``)."""
        return int(self.rows.numel())

    @property
    def single(self) -> bool:
        """Whether the belief is for one context (``batch_shape == []``)."""
        return len(self.batch_shape) == 0

    @property
    def device(self) -> torch.device:
        """Where values, samples and densities live."""
        return self.source.device

    @property
    def dtype(self) -> torch.dtype:
        """The floating-point type of values and samples."""
        return self.source.dtype

    @property
    def exact(self) -> bool:
        """Whether ``log_prob`` is the exact log-density (False: a lower bound, e.g. the
        conditional VAE's importance-weighted ELBO)."""
        return self.source.exact

    @property
    def has_rsample(self) -> bool:
        """Whether ``rsample`` applies (flows: yes; mixtures and the CVAE: no)."""
        with torch.no_grad():
            return bool(self._materialize(self._flat).has_rsample)

    def __repr__(self) -> str:
        """``Belief(batch_shape=[2], event_shape=[2], model=flow, device=cpu, ...)``."""
        note = "" if self.exact else ", log_prob=lower bound"
        dtype = str(self.dtype).replace("torch.", "")
        return (f"Belief(batch_shape={list(self.batch_shape)}, event_shape="
                f"{list(self.event_shape)}, model={getattr(self.source, 'kind', '?')}, "
                f"device={self.device}, dtype={dtype}{note})")

    def _derived(self, rows: Tensor | None = None, source: BeliefSource | None = None
                 ) -> Belief:
        return Belief(self.source if source is None else source,
                      samples=self.mc_samples, seed=self.seed,
                      rows=self.rows if rows is None else rows)

    def __getitem__(self, key: object) -> Belief:
        """The beliefs of a part of the batch (``belief[0]``, ``belief[1:3]``, ``belief[mask]``)."""
        try:
            rows = self.rows[key]
        except (IndexError, TypeError, RuntimeError) as error:
            raise IndexError(f"index {key!r} does not fit a belief with batch shape "
                             f"{list(self.batch_shape)} ({error})") from None
        return self._derived(rows=rows)

    def expand(self, batch_shape: tuple[int, ...] | torch.Size, _instance: object = None
               ) -> Belief:
        """The belief repeated to ``batch_shape`` (torch's ``expand`` rule: new leading
        dimensions, and dimensions of size 1 grown); the copies are independent."""
        try:
            shape = torch.Size(batch_shape)
            if math.prod(shape) > MAX_CONTEXTS:
                raise InputError(f"expand: a belief holds at most {MAX_CONTEXTS:,} contexts "
                                 f"(its batch), got batch shape {list(shape)} "
                                 f"({math.prod(shape):,})")
            rows = self.rows.expand(shape)
        except (RuntimeError, TypeError) as error:
            raise InputError(f"cannot expand a belief with batch shape "
                             f"{list(self.batch_shape)} to {list(batch_shape)} ({error})"
                             ) from None
        return self._derived(rows=rows)

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None
           ) -> Belief:
        """The belief on ``device`` (``"cpu"``, ``"cuda:0"``, ``"mps"``, ``"meta"``) in
        ``dtype`` (``torch.float64``, ...): a model's belief is served by a copy of the
        model there.

        Raises:
            InputError: a device that does not exist here, or a dtype that is not floating.
        """
        device = None if device is None else as_device(device)
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise InputError(f"dtype must be a floating-point torch dtype, got {dtype!r}")
        return self._derived(source=self.source.to(device, dtype))

    def _materialize(self, rows: Tensor) -> Distribution:
        """The source's distribution for the flat ``rows [K]``, batch ``[K]``.

        Built anew where it carries gradients (so that each ``backward`` has its own graph);
        otherwise built once for the belief's own rows and reused.
        """
        reuse = rows is self._flat and not (torch.is_grad_enabled()
                                            and self.source.differentiable)
        if reuse and "dist" in self._cache:
            return self._cache["dist"]
        size = self.source.size
        if (rows is self._flat and self._every) or (
                rows.numel() == size and torch.equal(rows, torch.arange(size))):
            dist = self.source.distribution(None)
        else:
            dist = self.source.distribution(rows)
        if reuse:
            self._cache["dist"] = dist
        return dist

    # --- density and samples ------------------------------------------------------------
    def _value(self, value: Tensor | np.ndarray) -> Tensor:
        """``value`` as a checked tensor of the belief's dtype, on its device."""
        checked = not isinstance(value, Tensor)
        if checked:  # as_numbers refuses NaN and infinite values
            value = torch.as_tensor(as_numbers(value, "the value"))
        elif value.is_complex() or not (value.is_floating_point() or value.dtype in (
                torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
            raise InputError(f"the value must be real numbers, got a {value.dtype} tensor")
        value = value.to(device=self.device, dtype=self.dtype)
        if value.ndim == 0 or value.shape[-1] != self.dim:
            raise InputError(f"a value for this belief has shape [..., {self.dim}] (event "
                             f"shape [{self.dim}]), got {list(value.shape)}")
        if not checked and not value.is_meta:
            with torch.no_grad():
                if not torch.isfinite(value).all():
                    raise InputError("the value contains NaN or infinite values")
        return value

    def _layout(self, value: Tensor) -> tuple[torch.Size, torch.Size, Tensor]:
        """The result shape ``sample + batch``, the batch part, and its rows."""
        try:
            shape = _broadcast(value.shape[:-1], self.batch_shape)
        except RuntimeError:
            raise InputError(
                f"a value of shape {list(value.shape)} does not broadcast against this "
                f"belief's batch shape {list(self.batch_shape)} (event shape "
                f"[{self.dim}]): give [{', '.join(map(str, self.batch_shape))}"
                f"{', ' if self.batch_shape else ''}{self.dim}] (one point per context), "
                f"[N, {', '.join(map(str, self.batch_shape))}{', ' if self.batch_shape else ''}"
                f"{self.dim}], or [N, {'1, ' * len(self.batch_shape)}{self.dim}] (N points "
                "for every context)") from None
        tail = shape[len(shape) - len(self.batch_shape):] if self.batch_shape else torch.Size()
        rows = self.rows if tail == self.batch_shape else self.rows.expand(tail)
        return shape, tail, rows

    def log_prob(self, value: Tensor | np.ndarray, chunk: int = 65_536) -> Tensor:
        """Log-density (nats, physical units) of ``value [*S, *batch, D]``: ``[*S, *batch]``
        (torch's broadcasting rules; e.g. ``[B, D]`` against ``B`` contexts gives ``[B]``,
        ``[N, 1, D]`` gives every context's density at N points, ``[N, B]``).

        Gradients flow (to ``value``, the model and the context) unless the call runs under
        ``torch.no_grad()`` or ``torch.inference_mode()``. For a model whose ``exact`` is
        False (the conditional VAE) this is a lower bound on the log-density.

        Raises:
            InputError: a value that is not ``[..., D]`` real numbers, NaN or infinite
                values, or a shape that does not broadcast against ``batch_shape``.
        """
        value = self._value(value)
        chunk = as_count(chunk, "chunk")
        shape, tail, rows = self._layout(value)
        flat_rows = self._flat if rows is self.rows else rows.reshape(-1)
        lead = math.prod(shape[:len(shape) - len(tail)])
        points = value.expand(*shape, self.dim).reshape(lead, flat_rows.numel(), self.dim)
        if points.shape[0] == 0:
            return torch.zeros(shape, dtype=self.dtype, device=self.device)
        dist = self._materialize(flat_rows)
        if points.shape[0] <= chunk:  # one chunk: no splitting and joining
            return dist.log_prob(points).reshape(shape)
        out = torch.cat([dist.log_prob(part) for part in points.split(chunk)])
        return out.reshape(shape)

    def _check_draws(self, draws: int, name: str, hint: str) -> None:
        """Refuse ``draws`` per context when, over the whole batch, they exceed
        ``MAX_DRAWS`` (before anything is allocated)."""
        total = draws * self.batch_size
        if total > MAX_DRAWS:
            raise InputError(f"{name}: one call draws at most {MAX_DRAWS:,} points over the "
                             f"whole batch, got {draws:,} per context x {self.batch_size:,} "
                             f"context(s) = {total:,} ({hint})")

    def _draw(self, sample_shape: object, reparameterized: bool) -> Tensor:
        shape = _sample_shape(sample_shape)
        n = math.prod(shape)
        self._check_draws(n, "sample_shape", "draw in parts")
        dist = self._materialize(self._flat)
        draws = dist.rsample((n,)) if reparameterized else dist.sample((n,))
        return draws.reshape(*shape, *self.batch_shape, self.dim)

    def sample(self, sample_shape: object = torch.Size(), seed: int | None = None) -> Tensor:
        """Draws ``[*sample_shape, *batch, D]`` (no gradients; ``sample_shape`` may be an int).

        Deterministic given ``seed`` (the global random state is then left alone), fresh on
        every call without.

        Raises:
            InputError: a bad ``sample_shape``, or more than ``MAX_DRAWS`` draws over the
                whole batch (checked before anything is allocated).
        """
        with torch.no_grad(), _seeded(seed, self.device):
            return self._draw(sample_shape, reparameterized=False)

    def rsample(self, sample_shape: object = torch.Size(), seed: int | None = None) -> Tensor:
        """Reparameterized draws ``[*sample_shape, *batch, D]``: gradients reach the model's
        parameters and the context (flows; mixtures and the CVAE have no ``rsample``).

        Raises:
            NotImplementedError: the belief's family has no reparameterized sampler.
            InputError: as ``sample``.
        """
        if not self.has_rsample:
            raise NotImplementedError(f"a {getattr(self.source, 'kind', '?')} belief has no "
                                      "reparameterized sampler (rsample); use sample")
        with _seeded(seed, self.device):
            return self._draw(sample_shape, reparameterized=True)

    # --- Monte-Carlo moments -------------------------------------------------------------
    def _mc(self, samples: int | None = None) -> tuple[Tensor, Tensor]:
        """Monte-Carlo draws ``[S, K, D]`` and their log-densities ``[S, K]`` (K = the flat
        batch), cached for the default size."""
        samples = self.mc_samples if samples is None else as_count(samples, "samples", 2,
                                                                   MAX_DRAWS)
        self._check_draws(samples, "samples (the Monte-Carlo size)",
                          "ask for fewer samples, or the moments of fewer contexts at once")
        key = ("mc", samples)
        if key not in self._cache:
            with torch.no_grad(), _seeded(self.seed, self.device):
                dist = self._materialize(self._flat)
                x = dist.sample((samples,))
                self._cache[key] = (x, dist.log_prob(x))
        return self._cache[key]

    def moments(self, samples: int | None = None) -> Moments:
        """Monte-Carlo mean, covariance and entropy with their standard errors (float64),
        from ``samples`` draws (default: the belief's ``samples``; fixed by its seed).

        The entropy is ``-mean(log_prob(X))`` over the draws (for the CVAE, whose
        ``log_prob`` is a lower bound, an upper bound on the entropy).
        """
        x, logp = self._mc(samples)
        x, logp = x.double(), logp.double()
        n = x.shape[0]
        mean = x.mean(0)
        centred = x - mean
        products = centred[..., :, None] * centred[..., None, :]  # [S, K, D, D]
        cov = products.sum(0) / (n - 1)
        batch = (*self.batch_shape,)
        return Moments(
            mean=mean.reshape(*batch, self.dim),
            mean_se=(x.std(0) / math.sqrt(n)).reshape(*batch, self.dim),
            covariance=cov.reshape(*batch, self.dim, self.dim),
            covariance_se=(products.std(0) / math.sqrt(n)).reshape(*batch, self.dim,
                                                                    self.dim),
            entropy=(-logp.mean(0)).reshape(batch),
            entropy_se=(logp.std(0) / math.sqrt(n)).reshape(batch),
            samples=n)

    @property
    def mean(self) -> Tensor:
        """Mean ``[*batch, D]`` (Monte Carlo, float64; ``moments()`` gives its error)."""
        return self.moments().mean

    @property
    def covariance_matrix(self) -> Tensor:
        """Covariance ``[*batch, D, D]`` (Monte Carlo, float64; see ``moments()``)."""
        return self.moments().covariance

    @property
    def cov(self) -> Tensor:
        """``covariance_matrix`` (an older name)."""
        return self.covariance_matrix

    @property
    def variance(self) -> Tensor:
        """Per-coordinate variance ``[*batch, D]`` (Monte Carlo, float64)."""
        return self.covariance_matrix.diagonal(dim1=-2, dim2=-1)

    def entropy(self, samples: int | None = None) -> Tensor:
        """Differential entropy ``[*batch]`` in nats: a Monte-Carlo estimate,
        ``-mean(log_prob(X))`` over ``samples`` draws (``moments()`` gives its standard
        error); not differentiable: for a loss use ``-b.log_prob(b.rsample((n,))).mean(0)``."""
        return self.moments(samples).entropy

    # --- highest-density regions ---------------------------------------------------------
    def hpd_threshold(self, p: float) -> Tensor:
        """The log-density level ``c_p`` whose superlevel set has probability ``p``.

        Returns:
            ``[*batch]``.
        """
        p = as_probability(p)
        _, logp = self._mc()
        level = torch.quantile(logp.double(), 1.0 - p, dim=0).to(logp.dtype)
        return level.reshape(self.batch_shape)

    def hpd_contains(self, points: Tensor | np.ndarray, p: float) -> Tensor:
        """Whether ``points`` lie in the ``p`` HPD region (``log_prob``'s shapes; booleans)."""
        with torch.no_grad():
            return self.log_prob(points) >= self.hpd_threshold(p)

    def _index(self, index: object) -> int:
        """A flat position in the batch (0 for a single belief)."""
        index = as_count(index, "index", minimum=0)
        if index >= self.batch_size:
            raise InputError(f"index {index} out of range for a belief over "
                             f"{self.batch_size} context(s)")
        return index

    def grid(self, xlim: tuple[float, float], ylim: tuple[float, float], n: int = 200,
             index: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Log-density of context ``index`` (its flat position in the batch) on an
        ``n x n`` grid (2-D targets).

        Returns:
            ``xs (n,)``, ``ys (n,)``, ``logp (n, n)`` with ``logp[i, j]`` at ``(xs[j], ys[i])``.
        """
        if self.dim != 2:
            raise ValueError(f"grid evaluation needs a 2-D target, this one has {self.dim}")
        n = as_count(n, "the grid size n", minimum=2, maximum=MAX_GRID)
        one = self._derived(rows=self.rows.reshape(-1)[self._index(index)])
        xs, ys = np.linspace(*_limits(xlim, "xlim"), n), np.linspace(*_limits(ylim, "ylim"), n)
        gx, gy = np.meshgrid(xs, ys)
        points = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], -1))
        with torch.no_grad():
            logp = one.log_prob(points)
        return xs, ys, logp.reshape(n, n).double().cpu().numpy()

    def _level(self, p: float, index: int) -> float:
        return float(self.hpd_threshold(p).reshape(-1)[self._index(index)])

    def hpd_area(self, p: float, xlim: tuple[float, float], ylim: tuple[float, float],
                 n: int = 200, index: int = 0) -> float:
        """Area (square units) of the ``p`` HPD region of context ``index``, on a grid."""
        xs, ys, logp = self.grid(xlim, ylim, n, index)
        cell = (xs[1] - xs[0]) * (ys[1] - ys[0])
        return float((logp >= self._level(p, index)).sum() * cell)

    def bounds(self, index: int = 0, margin: float = 0.25) -> tuple[tuple, tuple]:
        """A plotting box around the Monte-Carlo samples of context ``index``."""
        x, _ = self._mc()
        pts = x[:, self._index(index)].double().cpu().numpy()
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
        if xlim is None or ylim is None:
            bx, by = self.bounds(index)
            xlim = bx if xlim is None else xlim
            ylim = by if ylim is None else ylim
        max_modes = as_count(max_modes, "max_modes")
        xs, ys, logp = self.grid(xlim, ylim, n, index)
        level = self._level(0.997, index)
        peaks = (logp == maximum_filter(logp, size=5, mode="nearest")) & (logp >= level)
        rows, cols = np.nonzero(peaks)
        order = np.argsort(-logp[rows, cols])[:max_modes]
        return [(float(xs[cols[i]]), float(ys[rows[i]]), float(logp[rows[i], cols[i]]))
                for i in order]


# --- helpers ----------------------------------------------------------------------------
def _seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise InputError(f"seed must be an integer, got {seed!r}")
    return int(seed)


class _seeded:
    """Run under ``torch.manual_seed(seed)`` and restore the random state after (nothing
    for ``seed = None``)."""

    def __init__(self, seed: int | None, device: torch.device) -> None:
        self.seed = None if seed is None else _seed(seed)
        self.devices = [device] if device.type == "cuda" else []
        self.fork = None

    def __enter__(self) -> None:
        if self.seed is not None:
            self.fork = torch.random.fork_rng(devices=self.devices)
            self.fork.__enter__()
            torch.manual_seed(self.seed)

    def __exit__(self, *exc: object) -> None:
        if self.fork is not None:
            self.fork.__exit__(*exc)


def _sample_shape(sample_shape: object) -> torch.Size:
    """``sample_shape`` (an int, a tuple of ints or a ``torch.Size``) as a checked Size: no
    side negative or above ``MAX_DRAWS`` (checked before torch sees it)."""
    if isinstance(sample_shape, numbers.Integral) and not isinstance(sample_shape, bool):
        sample_shape = (sample_shape,)
    try:
        if isinstance(sample_shape, str | bytes) or any(isinstance(s, bool) for s in
                                                        sample_shape):
            raise TypeError
        sizes = tuple(operator.index(s) for s in sample_shape)
    except TypeError:
        raise InputError(f"sample_shape must be an int or a tuple of ints, got "
                         f"{sample_shape!r}") from None
    if any(s < 0 for s in sizes):
        raise InputError(f"sample_shape must not be negative, got {sizes}")
    if any(s > MAX_DRAWS for s in sizes):
        raise InputError(f"sample_shape: one call draws at most {MAX_DRAWS:,} points, got "
                         f"a side of {max(sizes):,}")
    return torch.Size(sizes)


def _broadcast(a: torch.Size, b: torch.Size) -> torch.Size:
    """``torch.broadcast_shapes(a, b)`` (``RuntimeError`` where they do not broadcast), at a
    fraction of its cost per call (it ran in every ``log_prob``)."""
    if a == b:
        return a
    width = max(len(a), len(b))
    sides = []
    for x, y in zip((1,) * (width - len(a)) + tuple(a), (1,) * (width - len(b)) + tuple(b),
                    strict=True):
        if x != y and 1 not in (x, y):
            raise RuntimeError(f"shapes {list(a)} and {list(b)} do not broadcast")
        sides.append(y if x == 1 else x)
    return torch.Size(sides)


def _limits(limits: object, name: str) -> tuple[float, float]:
    """A checked plotting interval ``(low, high)`` with ``low < high``."""
    values = as_numbers(limits, name, ndim=1)
    if values.shape != (2,) or not values[0] < values[1]:
        raise InputError(f"{name} must be (low, high) with low < high, got {limits!r}")
    return float(values[0]), float(values[1])
