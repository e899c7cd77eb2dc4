"""SBC and TARP (``evaluation.calibration``): the exact posterior passes both (closed-form
Gaussians, and the Kalman posterior of a linear-Gaussian model on its own simulated data);
a belief 30 % too wide, 30 % too narrow or shifted fails with the verdict that says so;
bad input is named; the typed blocks round-trip and old evaluations still load."""

import numpy as np
import pytest
from scipy import stats

from flowbelief.evaluation.calibration import (
    LEVEL,
    ecdf_band,
    sbc,
    sbc_ranks,
    sbc_statistics,
    tarp,
    tarp_fractions,
)
from flowbelief.filters.linear import LinearGaussianModel
from flowbelief.filters.time_grid import TimeGrid

PAIRS, DRAWS, DIMS = 2000, 200, 3


def gaussian_case(scale: float = 1.0, shift: float = 0.0, seed: int = 1
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Truths from N(mu_i, I), draws ``[N, B, D]`` from N(mu_i + shift, scale^2 I)."""
    rng = np.random.default_rng(seed)
    mu = 3 * rng.normal(size=(PAIRS, DIMS))
    truth = mu + rng.normal(size=(PAIRS, DIMS))
    draws = mu[None] + shift + scale * rng.normal(size=(DRAWS, PAIRS, DIMS))
    return draws, truth


def both(draws: np.ndarray, truth: np.ndarray):
    return (sbc(sbc_ranks(draws, truth, seed=2), len(draws), seed=3),
            tarp(tarp_fractions(draws, truth, seed=4)))


def test_the_exact_gaussian_posterior_passes_both():
    s, t = both(*gaussian_case())
    assert s.verdict == "calibrated" and s.direction is None
    assert s.worst_p > 0.1  # far from the rejection level (0.01 / 3)
    assert all(m.verdict == "calibrated" and not m.outside_band for m in s.marginals)
    assert t.verdict == "calibrated" and t.ks_p > 0.1 and not t.outside_band
    assert t.max_deviation < 0.03
    assert s.histogram_low.shape == s.expected.shape == (s.bins,) and s.bins == 20
    assert all(m.histogram.sum() == PAIRS for m in s.marginals)


@pytest.mark.parametrize(("scale", "shift", "verdict", "direction", "tarp_verdict"), [
    (1.3, 0.0, "overdispersed", None, "overdispersed"),
    (0.7, 0.0, "underdispersed", None, "underdispersed"),
    (1.0, 0.5, "biased", "high", "underdispersed"),  # the belief above the truth
    (1.0, -0.5, "biased", "low", "underdispersed"),
])
def test_a_wrong_gaussian_fails_both_with_its_verdict(scale, shift, verdict, direction,
                                                      tarp_verdict):
    s, t = both(*gaussian_case(scale, shift))
    assert s.worst_p < 1e-8 and s.verdict == verdict and s.direction == direction
    assert all(m.verdict == verdict and m.outside_band for m in s.marginals)
    assert t.ks_p < 1e-4 and t.verdict == tarp_verdict and t.outside_band
    above = (t.ecp - t.alpha).mean() > 0
    assert above == (verdict == "overdispersed")  # over-dispersed: above the diagonal


def _kalman_case(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A constant-velocity model observed at steps 1..5 (noise 0.5 m), the target its
    position at step 8: ``(draws [N, B, 2]`` from the exact Kalman posterior, ``truth
    [B, 2])``."""
    steps = 8
    a = np.eye(4)
    a[0, 2] = a[1, 3] = 1.0
    noise = np.zeros((4, 2))
    noise[2, 0] = noise[3, 1] = 0.3
    model = LinearGaussianModel(a, noise, np.eye(2, 4), 0.25 * np.eye(2),
                                np.array([0.0, 0.0, 1.0, 0.5]), steps)
    rng = np.random.default_rng(seed)
    obs, truth = [], []
    for _ in range(count):
        x, states = model.initial.copy(), []
        for _ in range(steps):
            x = a @ x + noise @ rng.normal(size=2)
            states.append(x)
        obs.append([s[:2] + rng.normal(0, 0.5, 2) for s in states[:5]])
        truth.append(states[-1][:2])
    schedule = TimeGrid(steps, np.tile(np.arange(1, 6), (count, 1)), np.array(obs),
                        np.full(count, 5), np.full(count, steps))
    means, covs = model.posterior(schedule)
    chol = np.linalg.cholesky(covs[:, 0])
    z = rng.normal(size=(DRAWS, count, 2))
    return means[None, :, 0] + np.einsum("bij,nbj->nbi", chol, z), np.array(truth)


def test_the_kalman_posterior_passes_both():
    draws, truth = _kalman_case(1000, seed=5)
    s, t = both(draws, truth)
    assert s.verdict == "calibrated" and s.worst_p > 0.05, [m.p for m in s.marginals]
    assert t.verdict == "calibrated" and t.ks_p > 0.05


def test_ties_are_shared_at_random_and_ranks_are_in_range():
    draws = np.zeros((10, 500, 1))  # every draw equals the truth
    ranks = sbc_ranks(draws, np.zeros((500, 1)), seed=0)
    assert ranks.min() >= 0 and ranks.max() <= 10 and ranks.dtype == np.int64
    assert abs(ranks.mean() - 5) < 0.5  # uniform on 0..10
    assert (sbc_ranks(draws, np.zeros((500, 1)), seed=0) == ranks).all()  # seeded
    summary = sbc(ranks, 10)
    assert summary.bins == 11 and summary.verdict == "calibrated"


def test_few_draws_and_pairs_use_fewer_bins():
    draws, truth = gaussian_case()
    s = sbc(sbc_ranks(draws[:7, :40], truth[:40]), 7)
    assert s.bins == 8 and s.expected.sum() == pytest.approx(40)
    s = sbc(sbc_ranks(draws[:, :30], truth[:30]), DRAWS)
    assert s.bins == 6


def test_the_band_holds_its_coverage():
    """The simultaneous band of 200 uniforms holds about 95 % of fresh uniform ECDFs."""
    z, lower, upper = ecdf_band(200)
    assert lower[0] == upper[0] == 0 and lower[-1] == upper[-1] == 0
    rng = np.random.default_rng(9)
    inside = 0
    for _ in range(400):
        u = np.sort(rng.random(200))
        difference = np.searchsorted(u, z) / 200 - z
        inside += bool(((difference >= lower - 1e-12) & (difference <= upper + 1e-12)).all())
    assert 0.91 < inside / 400 < 0.99
    assert LEVEL == 0.01


def test_bad_input_is_named():
    draws, truth = gaussian_case()
    for args, message in [
        ((draws[0], truth), r"draws must be \[N, B, D\]"),
        ((draws, truth[:, :2]), "target"),
        ((draws[:, :0], truth[:0]), "at least one"),
    ]:
        with pytest.raises(ValueError, match=message):
            sbc_ranks(*args)
        with pytest.raises(ValueError, match=message):
            tarp_fractions(*args)
    bad = draws.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="draws contain NaN"):
        sbc_ranks(bad, truth)
    bad = truth.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="target contains NaN"):
        tarp_fractions(draws, bad)
    with pytest.raises(ValueError, match=r"ranks must lie in 0\.\.5"):
        sbc(np.array([[6]]), 5)
    with pytest.raises(ValueError, match="integers"):
        sbc(np.array([[0.5]]), 5)
    with pytest.raises(ValueError, match="fractions"):
        tarp(np.array([1.5]))


def _recorded() -> dict:
    import json
    from pathlib import Path

    return json.loads((Path(__file__).parent / "scores_recorded.json").read_text())


def test_scores_carry_the_blocks_and_old_evaluations_still_load():
    from flowbelief.evaluation.calibration import calibration_entries
    from flowbelief.evaluation.render_scores import render
    from flowbelief.evaluation.scores import Sbc, Scores, ScoresError, Tarp

    old = _recorded()["trajectory-flow"]
    assert "sbc" not in old and Scores.from_dict(old).sbc is None  # an older evaluation
    draws, truth = gaussian_case(1.3)
    entries = calibration_entries(sbc_ranks(draws, truth), tarp_fractions(draws, truth),
                                  DRAWS)
    data = {**old, **entries}
    scores = Scores.from_dict(data)
    assert isinstance(scores.sbc, Sbc) and isinstance(scores.tarp, Tarp)
    assert scores.to_dict() == data and Scores.from_dict(scores.to_dict()) == scores
    assert scores.sbc.verdict == "overdispersed" and len(scores.sbc.dimensions) == DIMS
    assert scores.sbc.dimensions[0].histogram == tuple(entries["sbc"]["dimensions"][0][
        "histogram"])
    lines = render(scores, learned=True)
    assert sum(line.startswith("SBC") for line in lines) == 1 + DIMS
    assert any(line.startswith("TARP") and line.endswith("overdispersed") for line in lines)
    broken = {**data, "sbc": {**entries["sbc"], "worst_p": "low"}}
    with pytest.raises(ScoresError, match="'sbc.worst_p' must be a number"):
        Scores.from_dict(broken)


def test_many_dimensions_show_the_worst_few():
    from flowbelief.evaluation.calibration import calibration_entries
    from flowbelief.evaluation.render_scores import SBC_WORST, sbc_rows
    from flowbelief.evaluation.scores import Sbc

    rng = np.random.default_rng(3)
    mu = rng.normal(size=(300, 24))
    truth = mu + rng.normal(size=mu.shape)
    draws = mu[None] + rng.normal(size=(50, 300, 24))
    draws[..., 5] *= 0.5  # one dimension too narrow
    ranks = sbc_ranks(draws, truth)
    sbc = Sbc.from_dict(calibration_entries(ranks, tarp_fractions(draws, truth), 50)["sbc"])
    rows = sbc_rows(sbc)
    assert len(rows) == 1 + SBC_WORST and "24 dims (all: --json)" in rows[0][0]
    assert rows[1][0].startswith("SBC dim 5:") and rows[1][1].endswith("underdispersed")
    assert sbc.verdict == "underdispersed" and sbc.worst_dim == 5


def test_few_pairs_give_no_blocks():
    from flowbelief.evaluation.calibration import calibration_entries

    draws, truth = gaussian_case()
    ranks, f = sbc_ranks(draws[:, :9], truth[:9]), tarp_fractions(draws[:, :9], truth[:9])
    assert calibration_entries(ranks, f, DRAWS) == {}  # 9 pairs: fewer than MIN_PAIRS
    assert set(calibration_entries(sbc_ranks(draws[:, :10], truth[:10]),
                                   tarp_fractions(draws[:, :10], truth[:10]), DRAWS)) == {
        "sbc", "tarp"}


def circular_case(kappa: float = 4.0, seed: int = 2):
    """Truths ``[B, 2]``: a normal value and a von Mises angle (kappa 4) about a centre near
    +-pi; draws ``[N, B, 2]`` of the same value and of an angle of concentration ``kappa``,
    with the draws' and the truths' joint log-densities under the drawn belief."""
    rng = np.random.default_rng(seed)
    centre = np.angle(-np.exp(1j * rng.normal(0.0, 0.3, PAIRS)))
    value = rng.normal(0.0, 1.0, PAIRS)

    def point(angle_kappa, size):
        real = value + rng.normal(0.0, 1.0, size)
        return np.stack([real, np.angle(np.exp(1j * (centre + rng.vonmises(0.0, angle_kappa,
                                                                          size))))], -1)

    def log_density(x):
        return stats.norm.logpdf(x[..., 0], value) + stats.vonmises.logpdf(x[..., 1], kappa,
                                                                           loc=centre)

    truth, draws = point(4.0, (PAIRS,)), point(kappa, (DRAWS, PAIRS))
    return draws, truth, log_density(draws), log_density(truth)


def test_an_angle_is_ranked_by_the_log_density_and_tarp_goes_round():
    draws, truth, draw_logp, truth_logp = circular_case()
    ranked = sbc_statistics(draws, truth, draw_logp, truth_logp, (1,))
    assert np.array_equal(ranked[0][..., 0], draws[..., 0])  # the real value as it was
    assert np.array_equal(ranked[1][:, 1], truth_logp)
    assert sbc_statistics(draws, truth, draw_logp, truth_logp)[0] is draws
    assert sbc(sbc_ranks(*ranked), DRAWS).verdict == "calibrated"
    assert tarp(tarp_fractions(draws, truth, 3, circular=(1,))).verdict == "calibrated"
    # a belief too sure of its angle (kappa 12 for 4) fails both
    draws, truth, draw_logp, truth_logp = circular_case(kappa=12.0)
    ranked = sbc_statistics(draws, truth, draw_logp, truth_logp, (1,))
    assert sbc(sbc_ranks(*ranked), DRAWS).marginals[1].verdict != "calibrated"
    assert sbc(sbc_ranks(*ranked), DRAWS).marginals[0].verdict == "calibrated"
    assert tarp(tarp_fractions(draws, truth, 3, circular=(1,))).verdict == "underdispersed"
