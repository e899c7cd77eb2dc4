"""Metrics as pure functions: log-likelihood with standard errors, kNN KL, HPD coverage.

References:
    Perez-Cruz. Kullback-Leibler divergence estimation of continuous distributions.
    IEEE ISIT 2008.
    Hyndman. Computing and graphing highest density regions. The American Statistician, 1996.
"""

from __future__ import annotations

__all__ = [
    "LEVELS",
    "calibration_curve",
    "coverage",
    "hpd_ranks",
    "knn_kl",
    "knn_kl_repeated",
    "clustered_mean_and_se",
    "mean_and_se",
]

from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

LEVELS = (0.68, 0.95, 0.997)


def mean_and_se(values: np.ndarray) -> tuple[float, float]:
    """Mean and its standard error (``std / sqrt(n)``) of ``values (n,)``."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("no values to average")
    se = values.std(ddof=1) / np.sqrt(values.size) if values.size > 1 else float("nan")
    return float(values.mean()), float(se)


def clustered_mean_and_se(values: np.ndarray, groups: np.ndarray) -> tuple[float, float]:
    """Mean of ``values (n,)`` and its standard error clustered by ``groups (n,)``.

    Pairs of one trajectory are correlated (their histories nest), so the SE treats each
    group as one draw: ``sqrt(sum_g (sum_{i in g} (v_i - mean))^2 * G / (G - 1)) / n``
    (the cluster-robust sandwich with the small-sample factor ``G / (G - 1)``). With one
    value per group it is the ordinary SE with ``ddof = 1``.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    groups = np.asarray(groups).ravel()
    if values.size == 0:
        raise ValueError("no values to average")
    if groups.shape != values.shape:
        raise ValueError(f"groups has shape {groups.shape}, values {values.shape}")
    _, group = np.unique(groups, return_inverse=True)
    count = int(group.max()) + 1
    mean = values.mean()
    if count < 2:
        return float(mean), float("nan")
    sums = np.bincount(group, weights=values - mean, minlength=count)
    se = np.sqrt((sums ** 2).sum() * count / (count - 1)) / values.size
    return float(mean), float(se)


def _kth_positive(tree: cKDTree, points: np.ndarray, k: int) -> np.ndarray:
    """Distance to the k-th nearest neighbour at a positive distance (duplicates, and the
    point itself, skipped)."""
    out = np.empty(len(points))
    todo = np.arange(len(points))
    count = k + 1
    while todo.size:
        dist, _ = tree.query(points[todo], k=min(count, tree.n))
        dist = np.sort(np.where(dist > 0, dist, np.inf).reshape(len(todo), -1), axis=1)
        kth = dist[:, k - 1] if dist.shape[1] >= k else np.full(len(todo), np.inf)
        found = np.isfinite(kth)
        out[todo[found]] = kth[found]
        todo = todo[~found]
        if todo.size and count >= tree.n:
            raise ValueError("too many duplicate points: no k-th neighbour at a positive "
                             "distance, the kNN estimate is undefined")
        count *= 2
    return out


def knn_kl(p: np.ndarray, q: np.ndarray, k: int = 1) -> float:
    """The two-sample k-nearest-neighbour estimate of ``KL(p || q)`` (Perez-Cruz 2008).

    ``D = (d / n) sum_i log(s_k(x_i) / r_k(x_i)) + log(m / (n - 1))``, where ``r_k`` is the
    distance from ``x_i`` to its k-th nearest neighbour among the other p points and ``s_k``
    among the q points. Exact duplicates are skipped (the k-th neighbour at a positive
    distance), so repeated points do not give infinite terms.

    Args:
        p: ``(n, d)`` samples of p (e.g. the data).
        q: ``(m, d)`` samples of q (e.g. the model).
        k: neighbour order (published: 1).
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or q.ndim != 2 or p.shape[1] != q.shape[1]:
        raise ValueError(f"p and q must be (n, d) and (m, d), got {p.shape} and {q.shape}")
    n, d = p.shape
    m = q.shape[0]
    if not isinstance(k, int) or k < 1 or k >= n or k > m:
        raise ValueError(f"k must be an integer in [1, min(n - 1, m)], got {k}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("samples contain NaN or infinite values")
    r = _kth_positive(cKDTree(p), p, k)
    s = _kth_positive(cKDTree(q), p, k)
    return float(d / n * np.log(s / r).sum() + np.log(m / (n - 1)))


def knn_kl_repeated(
    data: np.ndarray, sampler: Callable[[int, int], np.ndarray], n: int = 1000, draws: int = 10,
    k: int = 1, seed: int = 0,
) -> dict:
    """The kNN KL over several independent draws, with the estimator's noise floor.

    Each draw takes ``n`` data points and ``n`` model samples (``sampler(n, seed)``); the
    noise floor is the same estimate between two disjoint draws of the data itself, so a
    difference smaller than its spread is not real.

    Returns:
        ``{"mean", "std", "values", "floor_mean", "floor_std", "n", "draws"}``.
    """
    data = np.asarray(data, dtype=np.float64)
    rng = np.random.default_rng(seed)
    take = min(n, data.shape[0] // 2)
    if take < k + 1:
        raise ValueError(f"need at least {2 * (k + 1)} data points, got {data.shape[0]}")
    values, floor = [], []
    for draw in range(draws):
        order = rng.permutation(data.shape[0])
        p, p2 = data[order[:take]], data[order[take:2 * take]]
        values.append(knn_kl(p, sampler(take, seed * 1000 + draw), k))
        floor.append(knn_kl(p, p2, k))
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "values": values,
            "floor_mean": float(np.mean(floor)), "floor_std": float(np.std(floor)),
            "n": take, "draws": draws}


def hpd_ranks(target_logp: np.ndarray, sample_logp: np.ndarray) -> np.ndarray:
    """For each context, the model probability of a density higher than the target's.

    ``u_b = P_model(log p(X) > log p(y_b))``, estimated from samples; ``y_b`` lies in the
    level-``p`` HPD region exactly when ``u_b <= p``. For a calibrated model ``u`` is
    uniform on [0, 1].

    Args:
        target_logp: ``(B,)`` model log-density at each true target.
        sample_logp: ``(S, B)`` model log-density at ``S`` model samples per context.
    """
    target_logp = np.asarray(target_logp)
    sample_logp = np.asarray(sample_logp)
    if sample_logp.ndim != 2 or sample_logp.shape[1] != target_logp.shape[0]:
        raise ValueError(f"sample_logp must be (S, {target_logp.shape[0]}), got "
                         f"{sample_logp.shape}")
    return (sample_logp > target_logp[None]).mean(axis=0)


def coverage(ranks: np.ndarray, levels: Sequence[float] = LEVELS) -> dict[str, float]:
    """Fraction of targets inside the HPD region at each level: ``{"0.68": ..., ...}``."""
    ranks = np.asarray(ranks)
    return {f"{p:g}": float(np.mean(ranks <= p)) for p in levels}


def calibration_curve(ranks: np.ndarray, points: int = 21) -> tuple[np.ndarray, np.ndarray]:
    """Nominal levels ``(points,)`` and the observed coverage at each (the diagonal if
    calibrated)."""
    levels = np.linspace(0.0, 1.0, points)
    ranks = np.asarray(ranks)
    return levels, np.array([np.mean(ranks <= p) for p in levels])
