"""Gaussian beliefs and the Kalman update, shared by the UKF and the particle filter
(float64 numpy in, torch distributions out)."""

from __future__ import annotations

__all__ = ["gaussian", "gaussian_mixture", "kalman_update", "moment_match", "robust_cholesky"]

import math

import numpy as np
import torch
from scipy.special import softmax
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from flowbelief.evaluation.blocks import BoundedMixture


def robust_cholesky(cov: np.ndarray, jitter: float = 0.0) -> np.ndarray:
    """Lower Cholesky factors ``[..., n, n]`` of symmetrized ``cov + jitter I``.

    Matrices that are not numerically positive definite get their eigenvalues clipped to
    ``1e-12 * max(1, largest)`` first (only those matrices; the others are untouched).
    """
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    if jitter:
        cov = cov + jitter * np.eye(cov.shape[-1])
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        pass
    flat = cov.reshape((-1,) + cov.shape[-2:]).copy()
    out = np.empty_like(flat)
    for i, matrix in enumerate(flat):
        try:
            out[i] = np.linalg.cholesky(matrix)
        except np.linalg.LinAlgError:
            values, vectors = np.linalg.eigh(matrix)
            floor = 1e-12 * max(1.0, float(values.max()))
            fixed = (vectors * np.maximum(values, floor)) @ vectors.T
            out[i] = np.linalg.cholesky(0.5 * (fixed + fixed.T))
    return out.reshape(cov.shape)


def gaussian(mean: np.ndarray, cov: np.ndarray, jitter: float = 0.0) -> MultivariateNormal:
    """A float64 ``MultivariateNormal`` from ``mean [..., D]`` and ``cov [..., D, D]``."""
    tril = robust_cholesky(np.asarray(cov, dtype=np.float64), jitter)
    return MultivariateNormal(torch.as_tensor(mean, dtype=torch.float64),
                              scale_tril=torch.as_tensor(tril))


def gaussian_mixture(logits: np.ndarray, means: np.ndarray, covs: np.ndarray,
                     jitter: float = 0.0) -> MixtureSameFamily:
    """``MixtureSameFamily(Categorical, MultivariateNormal)`` over ``K`` components, float64
    (a ``BoundedMixture``: sampled and scored in blocks of bounded memory).

    Args:
        logits: ``[B, K]`` unnormalized log-weights (``-inf`` for absent components).
        means: ``[B, K, D]``; covs: ``[B, K, D, D]`` (absent components may hold anything
            finite).
        jitter: added to every covariance's diagonal (units squared).
    """
    logits = np.asarray(logits, dtype=np.float64)
    absent = ~np.isfinite(logits)
    means = np.where(absent[..., None], 0.0, means)
    covs = np.where(absent[..., None, None], np.eye(means.shape[-1]), covs)
    mix = Categorical(logits=torch.as_tensor(logits))
    return BoundedMixture(mix, gaussian(means, covs, jitter))


def moment_match(logw: np.ndarray, means: np.ndarray, covs: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[B, D]`` and covariance ``[B, D, D]`` of the mixture ``[B, K]`` (log-weights)."""
    w = softmax(logw, axis=1)
    mean = np.einsum("bk,bkd->bd", w, means)
    diff = means - mean[:, None]
    cov = np.einsum("bk,bkij->bij", w, covs + diff[..., :, None] * diff[..., None, :])
    return mean, cov


def kalman_update(mean: np.ndarray, cov: np.ndarray, resid: np.ndarray, cross: np.ndarray,
                  innovation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Kalman update of a Gaussian by one measurement (broadcasting over leading axes).

    Args:
        mean: ``[..., n]`` the prior mean; cov: ``[..., n, n]`` its covariance.
        resid: ``[..., m]`` the measurement minus its predicted mean.
        cross: ``[..., n, m]`` the covariance of state and measurement (``P H^T`` for a
            linear measurement ``H``).
        innovation: ``[..., m, m]`` the measurement's predicted covariance ``S``.

    Returns:
        The posterior mean ``[..., n]`` and covariance ``[..., n, n]``, and the
        measurement's log-likelihood ``[...]`` (nats).

    Example:
        >>> import numpy as np
        >>> mean, cov, loglik = kalman_update(np.zeros(1), np.eye(1), np.ones(1), np.eye(1),
        ...                                   2 * np.eye(1))
        >>> float(mean[0]), float(cov[0, 0])
        (0.5, 0.5)
    """
    inverse = np.linalg.inv(innovation)
    gain = cross @ inverse
    mean = mean + (gain @ resid[..., None])[..., 0]
    cov = cov - gain @ innovation @ np.swapaxes(gain, -1, -2)
    maha = (resid[..., None, :] @ inverse @ resid[..., :, None])[..., 0, 0]
    loglik = -0.5 * (maha + np.linalg.slogdet(2 * math.pi * innovation)[1])
    return mean, cov, loglik
