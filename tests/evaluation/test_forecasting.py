"""Forecasting metrics against closed forms on Gaussian cases, and through ``score`` on a
filter whose beliefs are exact Gaussians."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import chi2, norm

from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.evaluation import forecasting
from flowbelief.evaluation.scoring import horizon_groups, sampled_scores, score, time_ahead
from flowbelief.filters.cv_kalman import CVKalmanFilter
from tests.filters.test_cv_kalman import TRUE, cv_dataset


def gaussian_crps(mu, sigma, y):
    z = (y - mu) / sigma
    return sigma * (z * (2 * norm.cdf(z) - 1) + 2 * norm.pdf(z) - 1 / math.sqrt(math.pi))


def test_energy_score_is_the_crps_of_a_gaussian_in_one_dimension():
    rng = np.random.default_rng(0)
    mu, sigma = np.array([0.0, 1.0, -2.0, 5.0]), np.array([1.0, 0.5, 2.0, 3.0])
    y = np.array([0.3, -1.0, 0.0, 5.0])
    samples = rng.normal(mu, sigma, size=(40_000, 4))[..., None]
    got = forecasting.energy_score(samples, y[:, None], spread_samples=3000)
    np.testing.assert_allclose(got, gaussian_crps(mu, sigma, y), rtol=0.02, atol=0.01)


def test_energy_score_of_a_point_mass_is_the_distance():
    samples = np.tile(np.array([[1.0, 2.0], [0.0, 0.0]]), (5, 1, 1))
    got = forecasting.energy_score(samples, np.array([[4.0, 6.0], [0.0, 1.0]]))
    np.testing.assert_allclose(got, [5.0, 1.0])


def test_energy_score_is_proper_the_truth_scores_best():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(3000, 2))
    truth = rng.normal(size=(200, 3000, 2))
    wide = 2.0 * rng.normal(size=(200, 3000, 2))
    shifted = rng.normal(size=(200, 3000, 2)) + 0.5
    scores = [forecasting.energy_score(s, y).mean() for s in (truth, wide, shifted)]
    assert scores[0] < scores[1] and scores[0] < scores[2]


def test_best_of_k_against_the_rayleigh_minimum():
    """Belief N(y, s^2 I) in 2-D: the distances are Rayleigh(s), their minimum over K is
    Rayleigh(s / sqrt(K)), whose mean is s sqrt(pi / (2 K))."""
    rng = np.random.default_rng(2)
    s, k, b = 1.5, 20, 20_000
    y = rng.normal(size=(b, 2))
    samples = y[None] + s * rng.normal(size=(k, b, 2))
    ade, fde = forecasting.best_of_k(samples, y, k)
    expected = s * math.sqrt(math.pi / (2 * k))
    se = fde.std() / math.sqrt(b)
    assert abs(fde.mean() - expected) < 4 * se
    np.testing.assert_array_equal(ade, fde)  # one step: ADE = FDE
    with pytest.raises(ValueError, match="at least 20 samples"):
        forecasting.best_of_k(samples[:5], y, k)


def test_displacements_of_a_trajectory():
    truth = np.zeros((1, 3, 2))  # one context, 3 steps at the origin
    sample = np.array([[[[3.0, 4.0], [0.0, 1.0], [0.0, 2.0]]]])  # distances 5, 1, 2
    ade, fde = forecasting.displacements(sample, truth)
    assert ade[0, 0] == pytest.approx(8 / 3) and fde[0, 0] == pytest.approx(2.0)
    two = np.concatenate([sample, np.zeros((1, 1, 3, 2)) + [0.0, 3.0]])  # distances 3, 3, 3
    min_ade, min_fde = forecasting.best_of_k(two, truth, k=2)
    assert min_ade[0] == pytest.approx(8 / 3) and min_fde[0] == pytest.approx(2.0)


@pytest.mark.parametrize("p", [0.68, 0.95])
def test_hpd_volume_of_gaussians(p):
    """2-D: the ellipse's area pi chi2_2(p) sqrt(det S); 1-D: the interval 2 z sigma."""
    torch.manual_seed(3)
    cov = np.array([[2.0, 0.6], [0.6, 0.5]])
    dist = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64),
                                                  torch.as_tensor(cov))
    x = dist.sample((60_000, 2))
    area = forecasting.hpd_volume(dist.log_prob(x).numpy(), p)
    expected = math.pi * chi2.ppf(p, 2) * math.sqrt(np.linalg.det(cov))
    np.testing.assert_allclose(area, expected, rtol=0.02)
    sigma = 0.7
    line = torch.distributions.Normal(0.0, sigma)
    length = forecasting.hpd_volume(line.log_prob(line.sample((60_000, 3))).double().numpy(), p)
    np.testing.assert_allclose(length, 2 * norm.ppf(0.5 + p / 2) * sigma, rtol=0.02)


def test_kde_log_prob_against_gaussian_densities():
    rng = np.random.default_rng(4)
    samples = rng.normal(size=(20_000, 3, 2))
    y = np.array([[0.0, 0.0], [1.0, -0.5], [2.0, 1.0]])
    # the KDE's expectation: N(0, I) smoothed by the kernel, N(0, (1 + h^2) I)
    h = 0.3
    var = 1 + h ** 2
    smoothed = -0.5 * (y ** 2).sum(1) / var - math.log(2 * math.pi * var)
    got = forecasting.kde_log_prob(samples, y, bandwidth=h)
    kernels = np.exp(-0.5 * ((samples - y) ** 2).sum(-1) / h ** 2)  # [N, B], one per sample
    se_log = kernels.std(0) / (math.sqrt(len(samples)) * kernels.mean(0))  # delta method
    assert np.all(np.abs(got - smoothed) < 4 * se_log), (got, smoothed, se_log)
    scott = forecasting.kde_log_prob(samples, y)  # h = 20000^(-1/6), about 0.19
    exact = -0.5 * (y ** 2).sum(1) - math.log(2 * math.pi)
    np.testing.assert_allclose(scott, exact, atol=0.2)
    # one sample and a given bandwidth h: the KDE is the Gaussian N(sample, h^2 I) itself
    point = np.array([[[1.0, 2.0]]])
    got = forecasting.kde_log_prob(point, np.array([[1.5, 2.0]]), bandwidth=0.5)
    assert got[0] == pytest.approx(-0.5 * 1.0 - 2 * math.log(0.5) - math.log(2 * math.pi))


def test_most_likely_and_squared_error():
    samples = np.arange(12.0).reshape(3, 2, 2)
    logp = np.array([[0.0, 5.0], [3.0, 1.0], [1.0, 2.0]])
    np.testing.assert_array_equal(forecasting.most_likely(samples, logp),
                                  [[4.0, 5.0], [2.0, 3.0]])
    assert forecasting.squared_error(np.array([[3.0, 4.0]]), np.zeros((1, 2)))[0] == 25.0
    with pytest.raises(ValueError, match="differ"):
        forecasting.squared_error(np.zeros((2, 2)), np.zeros((2, 3)))


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="samples must be"):
        forecasting.energy_score(np.zeros((10, 3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="p must be"):
        forecasting.hpd_volume(np.zeros((10, 3)), 1.0)


def test_score_on_exact_gaussian_beliefs():
    """The filter task's beliefs are exact Gaussians N(m, S) (independent coordinates):
    the sampled sharpness is the ellipse's area, and for a calibrated filter the mean's
    squared error averages to tr(S) (both within Monte-Carlo error)."""
    train, test = cv_dataset(trajectories=150, seed=3), cv_dataset(trajectories=60, seed=4)
    task = TaskConfig(kind="filter", min_history=1)
    data = build_task(train, task)
    kalman = CVKalmanFilter.from_task(train, data, TRUE)
    held_out = build_task(test, task)
    sampled = sampled_scores(kalman.predict, held_out, contexts=1500, samples=400)
    batch = held_out.batch(torch.as_tensor(sampled["index"]))
    var = kalman.predict(batch).variance.double().numpy()  # independent coordinates
    area = math.pi * chi2.ppf(0.95, 2) * np.sqrt(var.prod(axis=1))
    assert sampled["hpd_volume"].mean() == pytest.approx(area.mean(), rel=0.02)
    trace = var.sum(axis=1)
    se = sampled["sq_mean"].std() / math.sqrt(len(trace))
    assert abs(sampled["sq_mean"].mean() - trace.mean()) < 4 * se
    result = score(kalman.predict, held_out, data.fit_standardizer(train),
                   coverage_contexts=1500, coverage_samples=400)
    assert result["rmse_mean"] == pytest.approx(math.sqrt(sampled["sq_mean"].mean()))
    assert result["min_ade_20"] == result["min_fde_20"] < result["rmse_mean"]
    assert "by_horizon" not in result  # the filter task has no horizon


def test_horizon_breakdown_on_the_history_task():
    train = cv_dataset(trajectories=80, seed=5, irregular=False)
    task = TaskConfig(kind="history", min_history=2)
    data = build_task(train, task)
    ahead = time_ahead(data)
    np.testing.assert_allclose(ahead, 0.1, atol=1e-6)  # regular sampling: the next point
    ids, labels = horizon_groups(np.array([0.1, 0.1, 0.2, 0.3]))
    assert labels == ["0.1", "0.2", "0.3"] and ids.tolist() == [0, 0, 1, 2]
    many = np.round(np.arange(1, 41) * 0.1, 3)
    ids, labels = horizon_groups(many, max_groups=5)
    assert len(labels) <= 5 and labels[0].startswith("0.1-") and labels[-1].endswith("-4")
    assert np.all(np.diff(ids) >= 0)
    kalman = CVKalmanFilter.from_task(train, data, TRUE)
    result = score(kalman.predict, data, data.fit_standardizer(train),
                   coverage_contexts=300, coverage_samples=100)
    (row,) = result["by_horizon"]
    assert row["ahead_s"] == "0.1" and row["n"] == result["n"]
    assert row["log_likelihood"] == pytest.approx(result["log_likelihood"])


def test_nonfinite_draws_are_refused_not_replaced():
    """A belief with a draw (or a draw's log-density) that is not finite has undefined
    sample-based scores: scoring refuses it, saying how many, rather than replacing or
    dropping draws (which would score a truncated belief)."""
    from flowbelief.evaluation.scoring import NonFiniteDraws, _check_finite

    draws = np.arange(24.0).reshape(4, 3, 2)
    logp = np.zeros((4, 3))
    _check_finite(draws, logp)  # all finite: nothing to say
    draws[1, 0, 0] = np.nan
    draws[2, 0, 1] = np.inf
    logp[3, 1] = -np.inf
    with pytest.raises(NonFiniteDraws, match=r"3 of 12 draws .*\(2 of 3 pairs\)"):
        _check_finite(draws, logp)


# --- angles: wrapped errors, circular means --------------------------------------------------
def test_errors_on_an_angle_go_the_short_way_round():
    point, truth = np.array([[np.pi - 0.1, 1.0]]), np.array([[-np.pi + 0.1, 1.5]])
    assert forecasting.squared_error(point, truth, circular=(0,))[0] == pytest.approx(
        0.2 ** 2 + 0.5 ** 2)
    assert forecasting.squared_error(point, truth)[0] == pytest.approx(
        (2 * np.pi - 0.2) ** 2 + 0.25)  # on the line, as before
    ade, fde = forecasting.displacements(point[None], truth, circular=(0,))
    assert ade[0, 0] == pytest.approx(math.hypot(0.2, 0.5)) and fde[0, 0] == ade[0, 0]
    paths = np.array([[[[3.0], [-3.1]]]])  # [N, B, H, D]: one path of two steps
    ade, fde = forecasting.displacements(paths, np.array([[[-3.1], [3.0]]]), circular=(0,))
    assert fde[0, 0] == pytest.approx(2 * np.pi - 6.1)


def test_the_mean_of_draws_around_pi_is_pi_on_the_circle():
    rng = np.random.default_rng(0)
    draws = np.angle(-np.exp(1j * rng.normal(0.0, 0.3, (4000, 3, 1))))  # around +-pi
    mean = forecasting.sample_mean(draws, circular=(0,))
    assert np.all(np.abs(np.abs(mean) - np.pi) < 0.02)
    assert np.all(np.abs(draws.mean(axis=0)) < 0.5)  # the line's mean: near 0, far off
    truth = np.full((3, 1), np.pi - 0.01)
    assert forecasting.squared_error(mean, truth, (0,)).max() < 0.03 ** 2
    # the energy score on the circle: the same belief, rotated by pi, scores the same
    turned = np.angle(np.exp(1j * (draws + np.pi)))
    np.testing.assert_allclose(
        forecasting.energy_score(draws, truth, circular=(0,)),
        forecasting.energy_score(turned, np.angle(np.exp(1j * (truth + np.pi))),
                                 circular=(0,)), atol=1e-9)
    assert np.all(forecasting.energy_score(draws, truth, circular=(0,))
                  < forecasting.energy_score(draws, truth))
    kde = forecasting.kde_log_prob(draws, truth, circular=(0,))
    assert np.all(kde > forecasting.kde_log_prob(draws, truth) + 1.0)
