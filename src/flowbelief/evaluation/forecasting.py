"""Forecasting metrics from a belief's samples, per context: the energy score, point errors
of the belief's mean and most likely sample, best-of-K displacement (minADE / minFDE), the
volume of the HPD region (sharpness), and a KDE log-density for comparison with models that
only sample.

Every function takes ``samples [N, B, D]`` (or trajectories ``[N, B, H, D]``: ``H`` steps
of ``D`` coordinates) drawn from the belief of each of ``B`` contexts, and returns one value
per context, so that the caller averages them (with standard errors, by group) as it likes.

Angles: each takes ``circular``, the indices of the last axis's ``D`` coordinates that are
angles (radians; ``flowbelief.angles``). Their errors and displacements are wrapped
differences (``atan2(sin d, cos d)``: the shorter way round), their mean is the circular
mean (``sample_mean``), and the energy score measures them on the unit circle (each angle
as its cosine and sine: a Euclidean distance, so the score stays strictly proper). Without
``circular`` every value is what it was before angles were known.

References:
    Gneiting, Raftery. Strictly proper scoring rules, prediction, and estimation. JASA 2007
    (the energy score).
    Alahi et al. Social LSTM. CVPR 2016; Gupta et al. Social GAN. CVPR 2018 (ADE / FDE and
    the best-of-20 protocol).
"""

from __future__ import annotations

__all__ = [
    "best_of_k",
    "displacements",
    "energy_score",
    "hpd_volume",
    "kde_log_prob",
    "most_likely",
    "sample_mean",
    "squared_error",
]

from collections.abc import Sequence

import numpy as np
import torch
from scipy.special import logsumexp

from flowbelief.angles import circular_mean, wrapped_difference


def _check(samples: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    samples = np.asarray(samples, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if samples.ndim < 3 or samples.shape[1:] != target.shape:
        raise ValueError(f"samples must be [N, *target.shape] = [N, {list(target.shape)}], "
                         f"got {list(samples.shape)}")
    if samples.shape[0] < 1:
        raise ValueError("at least one sample per context is needed")
    return samples, target


def _on_circle(values: np.ndarray, circular: Sequence[int]) -> np.ndarray:
    """``values [..., D]`` with each angle of ``circular`` as its cosine and sine
    (``[..., D + m]``; ``values`` itself without angles)."""
    if not len(circular):
        return values
    dims = list(circular)
    real = np.delete(values, dims, axis=-1)
    angle = values[..., dims]
    return np.concatenate([real, np.cos(angle), np.sin(angle)], axis=-1)


def sample_mean(samples: np.ndarray, circular: Sequence[int] = ()) -> np.ndarray:
    """``[B, ...]`` the mean of ``samples [N, B, ...]`` over the draws (the circular mean on
    the angles)."""
    return circular_mean(samples, circular, axis=0)


def energy_score(samples: np.ndarray, target: np.ndarray, spread_samples: int = 100,
                 circular: Sequence[int] = ()) -> np.ndarray:
    """``(B,)`` energy score ``E||X - y|| - E||X - X'|| / 2`` (lower is better).

    The multivariate CRPS: for ``D = 1`` it is the CRPS. The first term uses every sample;
    the second the unbiased mean over the pairs ``i != j`` of the first ``spread_samples``
    (both unbiased). Trajectories ``[N, B, H, D]`` are flattened to one ``H * D`` vector.

    Args:
        samples: ``[N, B, D]`` or ``[N, B, H, D]`` draws from each context's belief.
        target: ``[B, D]`` or ``[B, H, D]`` the true values.
        spread_samples: how many samples estimate ``E||X - X'||`` (at least 2).
        circular: the angles among the ``D`` coordinates (on the unit circle).
    """
    samples, target = _check(samples, target)
    n, b = samples.shape[:2]
    if n < 2:
        raise ValueError("the energy score needs at least 2 samples per context")
    samples, target = _on_circle(samples, circular), _on_circle(target, circular)
    flat = samples.reshape(n, b, -1)
    accuracy = np.linalg.norm(flat - target.reshape(1, b, -1), axis=-1).mean(axis=0)
    m = min(n, max(2, int(spread_samples)))
    head = torch.from_numpy(np.ascontiguousarray(flat[:m].transpose(1, 0, 2)))  # [B, m, D]
    pairwise = torch.cdist(head, head).numpy()  # [B, m, m], without a [B, m, m, D] array
    spread = pairwise.sum(axis=(1, 2)) / (m * (m - 1))
    return accuracy - 0.5 * spread


def displacements(samples: np.ndarray, target: np.ndarray, circular: Sequence[int] = ()
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Average and final displacement of every sample: ``ade [N, B]``, ``fde [N, B]``.

    A trajectory sample ``[N, B, H, D]`` is compared step by step with the true one
    ``[B, H, D]``: ADE is the mean Euclidean distance over the ``H`` steps, FDE the
    distance at the last. A single-step sample ``[N, B, D]`` is one step: ADE = FDE.
    The angles ``circular`` (of the ``D`` coordinates) enter by wrapped differences.
    """
    samples, target = _check(samples, target)
    if samples.ndim == 3:
        samples, target = samples[:, :, None], target[:, None]
    difference = wrapped_difference(samples, target[None], circular)
    distance = np.linalg.norm(difference, axis=-1)  # [N, B, H]
    return distance.mean(axis=-1), distance[..., -1]


def best_of_k(samples: np.ndarray, target: np.ndarray, k: int = 20,
              circular: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray]:
    """``(B,)`` minADE and ``(B,)`` minFDE over the first ``k`` samples (the best-of-K
    protocol: each minimum is taken separately, as the field reports them; angles
    ``circular`` as ``displacements``)."""
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    samples, target = _check(samples, target)
    if samples.shape[0] < k:
        raise ValueError(f"best of {k} needs at least {k} samples, got {samples.shape[0]}")
    ade, fde = displacements(samples[:k], target, circular)
    return ade.min(axis=0), fde.min(axis=0)


def most_likely(samples: np.ndarray, sample_log_prob: np.ndarray) -> np.ndarray:
    """``[B, ...]`` each context's sample of highest density: the mode, estimated among
    the belief's own samples (exact for the sample set, no grid or optimizer)."""
    samples = np.asarray(samples)
    sample_log_prob = np.asarray(sample_log_prob)
    if sample_log_prob.shape != samples.shape[:2]:
        raise ValueError(f"sample_log_prob must be {list(samples.shape[:2])}, got "
                         f"{list(sample_log_prob.shape)}")
    best = np.argmax(sample_log_prob, axis=0)
    return samples[best, np.arange(samples.shape[1])]


def squared_error(point: np.ndarray, target: np.ndarray, circular: Sequence[int] = ()
                  ) -> np.ndarray:
    """``(B,)`` squared Euclidean error of a point forecast ``[B, ...]`` (RMSE is the root
    of its mean; the angles ``circular`` of the last axis by wrapped differences)."""
    point = np.asarray(point, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if point.shape != target.shape:
        raise ValueError(f"point {list(point.shape)} and target {list(target.shape)} differ")
    return (wrapped_difference(point, target, circular) ** 2).reshape(len(target), -1).sum(axis=1)


def hpd_volume(sample_log_prob: np.ndarray, p: float = 0.95) -> np.ndarray:
    """``(B,)`` volume (area for a 2-D target) of each belief's level-``p`` HPD region.

    The region is ``{x: log q(x) >= c}`` with ``c`` the ``1 - p`` quantile of ``log q`` at
    the belief's own samples; its volume is ``E_q[1{log q(X) >= c} / q(X)]``, estimated
    from the same samples (``X ~ q``). Units: the target's, to the power ``D``.

    Args:
        sample_log_prob: ``[N, B]`` the belief's log-density at ``N`` of its samples.
        p: the region's probability, in (0, 1).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    logq = np.asarray(sample_log_prob, dtype=np.float64)
    if logq.ndim != 2:
        raise ValueError(f"sample_log_prob must be [N, B], got {list(logq.shape)}")
    level = np.quantile(logq, 1.0 - p, axis=0)
    inside = logq >= level[None]
    return np.where(inside, np.exp(-np.clip(logq, -700.0, 700.0)), 0.0).mean(axis=0)


def _spread(flat: np.ndarray, circular: Sequence[int]) -> np.ndarray:
    """``[B, D]`` the standard deviation of ``flat [N, B, D]`` over the draws (ddof 1; an
    angle's: of its wrapped deviations from the circular mean)."""
    if not len(circular):
        return flat.std(axis=0, ddof=1)
    deviation = wrapped_difference(flat, sample_mean(flat, circular)[None], circular)
    return np.sqrt((deviation ** 2).sum(axis=0) / (len(flat) - 1))


def kde_log_prob(samples: np.ndarray, target: np.ndarray, bandwidth: float | None = None,
                 circular: Sequence[int] = ()) -> np.ndarray:
    """``(B,)`` log-density of each target under a Gaussian KDE of the context's samples.

    The usual comparison with models that only sample: a product Gaussian kernel per
    coordinate, bandwidth by Scott's rule (``sigma_d * N^(-1 / (D + 4))``, per context and
    coordinate) unless ``bandwidth`` (target units) is given. Trajectories are flattened
    to ``H * D`` coordinates (``circular``: angles among the flattened ones, whose kernel
    takes wrapped differences, unnormalized on the circle: good for bandwidths well under
    ``pi``). Biased low for small ``N`` (the kernel widens the belief).
    """
    samples, target = _check(samples, target)
    n, b = samples.shape[:2]
    flat = samples.reshape(n, b, -1)
    y = target.reshape(b, -1)
    d = flat.shape[-1]
    if bandwidth is None:
        sigma = _spread(flat, circular) if n > 1 else np.ones((b, d))
        h = np.maximum(sigma, 1e-12) * n ** (-1.0 / (d + 4))
    else:
        if not bandwidth > 0:
            raise ValueError(f"bandwidth must be positive, got {bandwidth}")
        h = np.full((b, d), float(bandwidth))
    z = wrapped_difference(flat, y[None], circular) / h[None]
    log_kernel = -0.5 * (z ** 2).sum(-1) - np.log(h).sum(-1)[None] - 0.5 * d * np.log(2 * np.pi)
    return logsumexp(log_kernel, axis=0) - np.log(n)
