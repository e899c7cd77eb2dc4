"""Score an estimator on held-out data: log-likelihood, HPD coverage, and the temporal
task's kNN KL at t = 13 s with its noise floor."""

from __future__ import annotations

__all__ = ["coverage_ranks", "score"]

from collections.abc import Callable

import numpy as np
import torch
from torch.distributions import Distribution

from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.evaluation.metrics import (
    LEVELS,
    calibration_curve,
    coverage,
    hpd_ranks,
    knn_kl_repeated,
    mean_and_se,
)

KL_TIME = 13.0

Predict = Callable[[Batch], Distribution]  # an estimator's ``predict`` (physical units)


@torch.inference_mode()
def target_log_prob(predict: Predict, data: TaskData, index: torch.Tensor | None = None,
                    batch_size: int = 8192, device: torch.device | str = "cpu") -> np.ndarray:
    """``(P,)`` log-density of each target (physical units); batches go to ``device``."""
    index = torch.arange(len(data)) if index is None else index
    out = []
    for part in index.split(batch_size):
        batch = data.batch(part).to(device)
        out.append(predict(batch).log_prob(batch.target).double().cpu())
    return torch.cat(out).numpy()


@torch.inference_mode()
def coverage_ranks(predict: Predict, data: TaskData, contexts: int = 2000, samples: int = 500,
                   seed: int = 0, batch_size: int = 500, device: torch.device | str = "cpu"
                   ) -> np.ndarray:
    """HPD ranks ``u_b`` (see ``metrics.hpd_ranks``) for up to ``contexts`` random pairs."""
    picker = torch.Generator().manual_seed(seed)
    index = torch.randperm(len(data), generator=picker)[:contexts]
    ranks = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for part in index.split(batch_size):
            batch = data.batch(part).to(device)
            dist = predict(batch)
            draws = dist.sample((samples,))
            ranks.append(hpd_ranks(dist.log_prob(batch.target).double().cpu().numpy(),
                                   dist.log_prob(draws).double().cpu().numpy()))
    return np.concatenate(ranks)


def score(
    predict: Predict,
    data: TaskData,
    standardizer: Standardizer,
    exact_log_prob: bool = True,
    kl_draws: int = 10,
    kl_points: int = 1000,
    coverage_contexts: int = 2000,
    coverage_samples: int = 500,
    seed: int = 0,
    log_probs: np.ndarray | None = None,
    device: torch.device | str = "cpu",
) -> dict:
    """All metrics of one estimator on held-out ``data``.

    Args:
        predict: ``batch -> distribution`` (physical units).
        data: the held-out task data.
        standardizer: the training data's (for the standardized score the paper reports).
        exact_log_prob: False for estimators whose ``log_prob`` is a bound (CVAE).
        log_probs: ``target_log_prob(predict, data)``, where already computed.
        device: where the batches go (the estimator's device).

    Returns:
        ``n``, ``log_likelihood`` (nats, physical), ``log_likelihood_se``,
        ``log_likelihood_std`` (standardized units), ``log_likelihood_std_se``, ``coverage``
        (``{"0.68", "0.95", "0.997"}``), ``calibration`` (levels, observed), and for the
        temporal task ``kl_t13_mean``, ``kl_t13_std``, ``kl_noise_floor_mean``,
        ``kl_noise_floor_std``, ``log_likelihood_t13``, ``log_likelihood_t13_se``.
    """
    logp = target_log_prob(predict, data, device=device) if log_probs is None else log_probs
    offset = standardizer.log_scale()
    mean, se = mean_and_se(logp)
    ranks = coverage_ranks(predict, data, coverage_contexts, coverage_samples, seed,
                           device=device)
    levels, observed = calibration_curve(ranks)
    result = {
        "n": int(len(data)),
        "log_likelihood": mean, "log_likelihood_se": se,
        "log_likelihood_std": mean + offset, "log_likelihood_std_se": se,
        "log_likelihood_is_bound": not exact_log_prob,
        "coverage": coverage(ranks, LEVELS),
        "coverage_contexts": int(len(ranks)),
        "calibration": {"levels": levels.tolist(), "observed": observed.tolist()},
    }
    if data.config.kind == "temporal":
        at = np.isclose(data.target_time, KL_TIME, atol=1e-6)
        if at.sum() >= 4:
            t13 = torch.as_tensor(np.nonzero(at)[0])
            m13, se13 = mean_and_se(logp[at])
            result.update(log_likelihood_t13=m13, log_likelihood_t13_se=se13,
                          log_likelihood_t13_std=m13 + offset, n_t13=int(at.sum()))
            truth = data.targets[t13].double().numpy()
            batch = Batch(torch.full((1, 1, 1), KL_TIME), torch.tensor([1]), None,
                          torch.zeros(1, data.target_dim)).to(device)

            def sampler(n: int, draw_seed: int) -> np.ndarray:
                with torch.inference_mode(), torch.random.fork_rng(devices=[]):
                    torch.manual_seed(draw_seed)
                    return predict(batch).sample((n,))[:, 0].double().cpu().numpy()

            kl = knn_kl_repeated(truth, sampler, n=kl_points, draws=kl_draws, seed=seed)
            result.update(kl_t13_mean=kl["mean"], kl_t13_std=kl["std"],
                          kl_noise_floor_mean=kl["floor_mean"],
                          kl_noise_floor_std=kl["floor_std"], kl_points=kl["n"],
                          kl_draws=kl["draws"])
    return result
