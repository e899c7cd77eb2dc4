import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal

from flowbelief.evaluation.metrics import (
    calibration_curve,
    coverage,
    hpd_ranks,
    knn_kl,
    knn_kl_repeated,
    mean_and_se,
)


def gaussian_kl(m0, s0, m1, s1):
    """KL(N(m0, diag s0^2) || N(m1, diag s1^2))."""
    return float(np.sum(np.log(s1 / s0) + (s0**2 + (m0 - m1) ** 2) / (2 * s1**2) - 0.5))


@pytest.mark.parametrize("k", [1, 3])
def test_knn_kl_converges_to_gaussian_kl(k):
    rng = np.random.default_rng(0)
    m1, s1 = np.array([0.7, -0.3]), np.array([1.5, 0.8])
    truth = gaussian_kl(np.zeros(2), np.ones(2), m1, s1)
    p = rng.normal(size=(30_000, 2))
    q = rng.normal(size=(30_000, 2)) * s1 + m1
    assert knn_kl(p, q, k) == pytest.approx(truth, abs=0.03)


def test_knn_kl_of_same_distribution_is_near_zero_and_floor_reports_it():
    rng = np.random.default_rng(1)
    data = rng.normal(size=(20_000, 2))
    result = knn_kl_repeated(data, lambda n, s: np.random.default_rng(s).normal(size=(n, 2)),
                             n=1000, draws=8)
    assert abs(result["mean"]) < 3 * result["std"] + 0.02
    assert abs(result["floor_mean"]) < 3 * result["floor_std"] + 0.02
    assert len(result["values"]) == 8 and result["n"] == 1000


def test_knn_kl_duplicates_stay_finite():
    rng = np.random.default_rng(2)
    p = np.repeat(rng.normal(size=(300, 2)), 3, axis=0)
    q = rng.normal(size=(500, 2))
    assert np.isfinite(knn_kl(p, q))
    with pytest.raises(ValueError, match="duplicate"):
        knn_kl(np.zeros((10, 2)), q)


def test_knn_kl_bad_input():
    with pytest.raises(ValueError, match="k must be"):
        knn_kl(np.zeros((3, 2)) + np.arange(3)[:, None], np.ones((5, 2)), k=3)
    with pytest.raises(ValueError, match=r"\(n, d\)"):
        knn_kl(np.zeros(3), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        knn_kl(np.full((3, 2), np.nan), np.zeros((3, 2)))


def test_mean_and_se():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, 40_000)
    mean, se = mean_and_se(x)
    assert mean == pytest.approx(2.0, abs=4 * se)
    assert se == pytest.approx(3.0 / 200, rel=0.02)


def _ranks(scale_model, n=4000, samples=400, seed=0):
    """Targets from N(mu_b, I); the model says N(mu_b, scale^2 I)."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(n, 2, generator=g) * 5
    target = mu + torch.randn(n, 2, generator=g)
    model = MultivariateNormal(mu, scale_model**2 * torch.eye(2))
    torch.manual_seed(seed)
    draws = model.sample((samples,))
    return hpd_ranks(model.log_prob(target).numpy(), model.log_prob(draws).numpy())


def test_correct_model_has_nominal_coverage():
    ranks = _ranks(1.0)
    cov = coverage(ranks)
    n = len(ranks)
    for level, observed in cov.items():
        p = float(level)
        assert abs(observed - p) < 4 * np.sqrt(p * (1 - p) / n) + 0.01, level
    levels, observed = calibration_curve(ranks)
    assert np.max(np.abs(levels - observed)) < 0.04


def test_overconfident_model_fails_coverage():
    cov = coverage(_ranks(0.5))
    assert cov["0.68"] < 0.4 and cov["0.95"] < 0.75
