"""Simulation-based calibration (SBC) and TARP expected coverage from a belief's draws.

Both take, for ``B`` held-out pairs, ``N`` draws of each pair's belief ``draws [N, B, D]``
and the true targets ``target [B, D]``; under a calibrated belief the truth is one more
draw, exchangeable with the others, so the statistics below are exactly uniform.

SBC (Talts et al. 2018), per marginal ``d``: the rank of the truth among the draws (draws
strictly below it; ties, e.g. of discrete draws, broken at random with the seeded
generator), uniform on ``0..N``; its normalized form ``u = (rank + V) / (N + 1)`` with
``V ~ U(0, 1)`` seeded (a randomized PIT, exactly U(0, 1)). The tests: a chi-square of the
rank histogram against its (exact, per bin) expectation and a KS of ``u`` against U(0, 1),
combined by Bonferroni (``p = min(1, 2 min(p_chi2, p_KS))``); a dimension is rejected at
``level / D`` (Bonferroni over the marginals: the whole run's false-alarm rate is at most
``level``). The ECDF of ``u`` minus the identity on a grid is drawn with the simultaneous
0.95 band of Säilynoja et al. (2022), found by simulation (``SIMULATIONS`` multinomial ECDFs,
a fixed seed).

TARP (Lemos et al. 2023), per pair: the draws and the truth are standardized per dimension
by the standard deviation of that pair's draws and truth together, a reference point is
drawn uniformly (seeded) in the bounding box of those ``N + 1`` points (a symmetric
function of them, so exchangeability and the exact uniformity below survive), and
``f = (#draws closer to the reference than the truth + V) / (N + 1)``, ``V ~ U(0, 1)``
seeded (the paper's fraction of draws, randomized so that it is exactly U(0, 1)). The
expected coverage ``ECP(alpha)`` is the fraction of pairs with ``f < alpha``, that is the
ECDF of ``f``: its deviation from the diagonal is tested by KS and drawn with the same band.

Angles (circular dimensions, ``flowbelief.angles``). A coordinate's rank on a circle depends
on where the circle is cut, so SBC ranks a circular dimension's statistic that does not:
the belief's joint log-density (the truth's log-density among the draws', ``sbc_statistics``;
any fixed function of the point keeps the exchangeability, so the ranks stay exactly
uniform; the verdicts then read on the log-density: ``biased`` ``low``, the truth falls in
the belief's dense part too often, a belief too wide; ``high``, in its sparse part, a belief
too narrow or off). TARP measures an angle's distance by its wrapped difference, scaled by
the points' circular spread (the root mean square of their wrapped deviations from their
circular mean), and draws the reference's angle uniformly on the shortest arc that holds
the ``N + 1`` points (the circle less its widest gap): both symmetric functions of the
points, so the uniformity survives, as the bounding box does on the line.

Verdicts, only where the test rejects (else ``calibrated``): SBC compares the z-scores of
the mean of ``u`` (0.5, SE ``sqrt(1 / 12B)``) and of the fraction of ``u`` in the central
half [0.25, 0.75] (0.5, SE ``sqrt(1 / 4B)``): the larger decides, ``biased`` (direction
``low``: the truth lies above the draws, the belief too low; ``high``: the other way),
``overdispersed`` (ranks pile in the middle: the belief too wide) or ``underdispersed``
(ranks pile at both ends: too narrow); ``miscalibrated`` where neither is 2 SE away. TARP:
``overdispersed`` where ECP lies above the diagonal on average over the grid, else
``underdispersed`` (a biased belief also lies below).
"""

from __future__ import annotations

__all__ = ["LEVEL", "MIN_PAIRS", "SIMULATIONS", "calibration_entries", "ecdf_band", "sbc",
           "sbc_dict", "sbc_ranks", "sbc_statistics", "tarp", "tarp_dict", "tarp_fractions",
           "verdict_of"]

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from flowbelief.angles import PI, circular_mean, wrapped_difference

LEVEL = 0.01  # the tests' level (a run's; per marginal, level / D)
BAND = 0.95  # the simultaneous ECDF band's coverage
SIMULATIONS = 2000  # uniform ECDFs simulated for the band
GRID = 51  # points of the ECDF grid in [0, 1]
MAX_BINS = 20  # rank histogram bins (fewer for few draws or few pairs)


def _check(draws: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``draws [N, B, D]`` and ``target [B, D]`` as float arrays, checked."""
    draws, target = np.asarray(draws, np.float64), np.asarray(target, np.float64)
    if draws.ndim != 3 or target.ndim != 2 or draws.shape[1:] != target.shape:
        raise ValueError(f"draws must be [N, B, D] and target [B, D], got draws "
                         f"{draws.shape} and target {target.shape}")
    if draws.shape[0] < 1 or target.shape[0] < 1:
        raise ValueError(f"need at least one draw and one pair, got draws {draws.shape}")
    if not np.isfinite(draws).all():
        raise ValueError("draws contain NaN or infinite values")
    if not np.isfinite(target).all():
        raise ValueError("target contains NaN or infinite values")
    return draws, target


def sbc_ranks(draws: np.ndarray, target: np.ndarray, seed: int | np.random.Generator = 0
              ) -> np.ndarray:
    """``[B, D]`` ranks in ``0..N`` of each marginal of the truth among its ``N`` draws:
    the draws strictly below it, plus a uniform share (seeded) of the draws equal to it.

    Args:
        draws: ``[N, B, D]``.
        target: ``[B, D]``.
        seed: a seed or a generator, for the ties.

    Raises:
        ValueError: the shapes disagree, or a value is NaN or infinite.
    """
    draws, target = _check(draws, target)
    rng = np.random.default_rng(seed)
    below = (draws < target[None]).sum(axis=0)
    ties = (draws == target[None]).sum(axis=0)
    if not ties.any():
        return below.astype(np.int64)
    return (below + rng.integers(0, ties + 1)).astype(np.int64)


def sbc_statistics(draws: np.ndarray, target: np.ndarray, draw_logp: np.ndarray,
                   target_logp: np.ndarray, circular: Sequence[int] = ()
                   ) -> tuple[np.ndarray, np.ndarray]:
    """What SBC ranks per dimension: ``draws [N, B, D]`` and ``target [B, D]`` with each
    circular dimension's coordinate replaced by the belief's joint log-density there
    (``draw_logp [N, B]``, ``target_logp (B,)``; see the module's docstring); the arrays
    themselves without ``circular``."""
    if not len(circular):
        return draws, target
    draws, target = np.array(draws, np.float64), np.array(target, np.float64)
    dims = list(circular)
    draws[..., dims] = np.asarray(draw_logp, np.float64)[..., None]
    target[..., dims] = np.asarray(target_logp, np.float64)[..., None]
    return draws, target


def tarp_fractions(draws: np.ndarray, target: np.ndarray, seed: int | np.random.Generator = 0,
                   circular: Sequence[int] = ()) -> np.ndarray:
    """``(B,)`` TARP fractions ``f`` in (0, 1): ``(draws closer to the reference than the
    truth + V) / (N + 1)`` (see the module's docstring), exactly U(0, 1) for a calibrated
    belief.

    Args:
        draws: ``[N, B, D]``.
        target: ``[B, D]``.
        seed: a seed or a generator, for the reference points and ``V``.
        circular: the angles among the ``D`` dimensions (distances on the circle).

    Raises:
        ValueError: the shapes disagree, or a value is NaN or infinite.
    """
    draws, target = _check(draws, target)
    rng = np.random.default_rng(seed)
    dims = list(circular)
    points = np.concatenate([draws, target[None]])  # [N + 1, B, D]
    scale = points.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    scale[..., dims] = 1.0  # an angle's difference is scaled once wrapped (below)
    points = points / scale
    low, high = points.min(axis=0), points.max(axis=0)
    if dims:
        low[..., dims], high[..., dims] = _shortest_arc(points[..., dims])
    reference = low + (high - low) * rng.random(low.shape)  # [B, D]
    difference = wrapped_difference(points, reference[None], circular)
    if dims:
        difference[..., dims] /= _circular_spread(points[..., dims])
    distance = np.linalg.norm(difference, axis=-1)  # [N + 1, B]
    closer = (distance[:-1] < distance[-1][None]).sum(axis=0)
    return (closer + rng.random(len(closer))) / (len(draws) + 1)


def _shortest_arc(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For angles ``[M, ...]`` (each column's ``M`` points of the circle): where the
    shortest arc holding them all starts, and where it ends (start plus its length, the
    circle less the widest gap between neighbours), ``[...]`` each."""
    ordered = np.sort(angles, axis=0)
    gaps = np.concatenate([np.diff(ordered, axis=0), ordered[:1] + 2 * PI - ordered[-1:]])
    widest = np.argmax(gaps, axis=0)
    start = np.take_along_axis(ordered, ((widest + 1) % len(ordered))[None], axis=0)[0]
    return start, start + 2 * PI - np.take_along_axis(gaps, widest[None], axis=0)[0]


def _circular_spread(angles: np.ndarray) -> np.ndarray:
    """``[...]`` the root mean square of angles ``[M, ...]``' wrapped deviations from their
    circular mean (1 where they all coincide)."""
    mean = circular_mean(angles, range(angles.shape[-1]))
    deviation = wrapped_difference(angles, mean[None], range(angles.shape[-1]))
    spread = np.sqrt((deviation ** 2).mean(axis=0))
    return np.where(spread > 0, spread, 1.0)


@functools.cache
def ecdf_band(pairs: int, grid: int = GRID, coverage: float = BAND,
              simulations: int = SIMULATIONS, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The simultaneous ``coverage`` band of the ECDF of ``pairs`` U(0, 1) values, minus the
    identity, at ``grid`` points of [0, 1] (Säilynoja et al. 2022, by simulation).

    Returns:
        ``(grid,)`` arrays: the points ``z``, the band's lower and upper edges of
        ``ECDF(z) - z``.
    """
    z = np.linspace(0.0, 1.0, grid)
    rng = np.random.default_rng(seed)
    counts = np.cumsum(rng.multinomial(pairs, np.diff(z), size=simulations), axis=1)
    counts = np.concatenate([np.zeros((simulations, 1), np.int64), counts], axis=1)
    inner = z[1:-1]  # the ends are exact: 0 and 1
    below = stats.binom.cdf(counts[:, 1:-1], pairs, inner)
    above = stats.binom.sf(counts[:, 1:-1] - 1, pairs, inner)
    tails = np.minimum(1.0, 2 * np.minimum(below, above)).min(axis=1)
    gamma = float(np.quantile(tails, 1 - coverage))
    lower = np.concatenate([[0], stats.binom.ppf(gamma / 2, pairs, inner) / pairs, [1]]) - z
    upper = np.concatenate([[0], stats.binom.ppf(1 - gamma / 2, pairs, inner) / pairs,
                            [1]]) - z
    return z, lower, upper


def _ecdf(values: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``(G,)`` the ECDF of ``values`` at ``z``: the fraction strictly below each point."""
    return np.searchsorted(np.sort(values), z, side="left") / len(values)


def verdict_of(u: np.ndarray, rejected: bool) -> tuple[str, str | None]:
    """The SBC verdict of normalized ranks ``u (B,)`` and its direction (``"low"``,
    ``"high"``; None unless biased); see the module's docstring."""
    if not rejected:
        return "calibrated", None
    count = len(u)
    z_mean = (u.mean() - 0.5) / np.sqrt(1 / (12 * count))
    central = np.mean((u >= 0.25) & (u <= 0.75))
    z_central = (central - 0.5) / np.sqrt(0.25 / count)
    if max(abs(z_mean), abs(z_central)) < 2:
        return "miscalibrated", None
    if abs(z_mean) >= abs(z_central):
        return "biased", "low" if z_mean > 0 else "high"
    return ("overdispersed", None) if z_central > 0 else ("underdispersed", None)


@dataclass(frozen=True)
class Marginal:
    """The SBC of one marginal: ``histogram (bins,)`` counts, ``expected (bins,)`` counts,
    the chi-square and KS p-values, their combination ``p``, the largest ``|ECDF(u) - u|``
    (the KS statistic), ``ecdf_difference (G,)`` on the band's grid, whether it leaves the
    band, the mean of ``u``, the fraction of ``u`` in [0.25, 0.75], the verdict and its
    direction."""

    histogram: np.ndarray
    expected: np.ndarray
    chi2_p: float
    ks_p: float
    p: float
    max_ecdf_deviation: float
    ecdf_difference: np.ndarray
    outside_band: bool
    mean_rank: float
    central_fraction: float
    verdict: str
    direction: str | None


@dataclass(frozen=True)
class SbcSummary:
    """SBC of ``D`` marginals from ``pairs`` pairs of ``samples`` draws: ``bins``, the
    histograms' ``expected (bins,)`` counts and their pointwise 0.95 band ``[low, high]``,
    the ECDF grid ``z (G,)`` and its band, each marginal's ``Marginal``, the worst ``p``
    and the run's verdict (the worst rejected marginal's, else ``calibrated``)."""

    samples: int
    pairs: int
    bins: int
    level: float
    expected: np.ndarray
    histogram_low: np.ndarray
    histogram_high: np.ndarray
    z: np.ndarray
    band_lower: np.ndarray
    band_upper: np.ndarray
    marginals: tuple[Marginal, ...]
    worst_p: float
    worst_dim: int
    verdict: str
    direction: str | None


def _bins(samples: int, pairs: int) -> tuple[int, np.ndarray]:
    """The histogram's bin count and ``(bins,)`` probabilities of a uniform rank in
    ``0..samples`` (about 5 pairs a bin at least, at most ``MAX_BINS``)."""
    bins = int(max(2, min(MAX_BINS, samples + 1, pairs // 5)))
    sizes = np.bincount(np.arange(samples + 1) * bins // (samples + 1), minlength=bins)
    return bins, sizes / (samples + 1)


def _marginal(rank: np.ndarray, u: np.ndarray, samples: int, bins: int, probs: np.ndarray,
              z: np.ndarray, band: tuple[np.ndarray, np.ndarray], cut: float) -> Marginal:
    """The ``Marginal`` of one dimension's ranks ``(B,)`` and normalized ranks ``u (B,)``;
    ``cut``: its rejection level."""
    histogram = np.bincount(rank * bins // (samples + 1), minlength=bins)
    expected = probs * len(rank)
    chi2_p = float(stats.chisquare(histogram, expected).pvalue)
    ks = stats.kstest(u, "uniform")
    p = min(1.0, 2 * min(chi2_p, float(ks.pvalue)))
    difference = _ecdf(u, z) - z
    outside = bool(((difference < band[0] - 1e-12) | (difference > band[1] + 1e-12)).any())
    verdict, direction = verdict_of(u, p < cut)
    return Marginal(histogram, expected, chi2_p, float(ks.pvalue), p, float(ks.statistic),
                    difference, outside, float(u.mean()),
                    float(np.mean((u >= 0.25) & (u <= 0.75))), verdict, direction)


def sbc(ranks: np.ndarray, samples: int, seed: int = 0, level: float = LEVEL) -> SbcSummary:
    """The SBC summary of ``ranks [B, D]`` (``sbc_ranks`` of ``samples`` draws).

    Raises:
        ValueError: ``ranks`` is not ``[B, D]`` integers in ``0..samples``.
    """
    ranks = np.asarray(ranks)
    if ranks.ndim != 2 or not len(ranks) or not np.issubdtype(ranks.dtype, np.integer):
        raise ValueError(f"ranks must be [B, D] integers, got {ranks.dtype} {ranks.shape}")
    if ranks.min() < 0 or ranks.max() > samples:
        raise ValueError(f"ranks must lie in 0..{samples} (the draws), got "
                         f"{ranks.min()}..{ranks.max()}")
    pairs, dims = ranks.shape
    u = (ranks + np.random.default_rng(seed).random(ranks.shape)) / (samples + 1)
    bins, probs = _bins(samples, pairs)
    z, lower, upper = ecdf_band(pairs)
    marginals = tuple(_marginal(ranks[:, d], u[:, d], samples, bins, probs, z,
                                (lower, upper), level / dims) for d in range(dims))
    worst = int(np.argmin([m.p for m in marginals]))
    rejected = [m for m in marginals if m.verdict != "calibrated"]
    first = min(rejected, key=lambda m: m.p) if rejected else None
    expected = probs * pairs
    return SbcSummary(
        samples, pairs, bins, level, expected,
        stats.binom.ppf(0.025, pairs, probs), stats.binom.ppf(0.975, pairs, probs),
        z, lower, upper, marginals, marginals[worst].p, worst,
        first.verdict if first else "calibrated", first.direction if first else None)


@dataclass(frozen=True)
class TarpSummary:
    """TARP of ``pairs`` pairs: ``alpha (G,)``, ``ecp (G,)``, the band of ``ECP - alpha``,
    the largest ``|ECP - alpha|`` (the KS statistic), its KS p-value, whether the curve
    leaves the band, and the verdict."""

    pairs: int
    level: float
    alpha: np.ndarray
    ecp: np.ndarray
    band_lower: np.ndarray
    band_upper: np.ndarray
    max_deviation: float
    ks_p: float
    outside_band: bool
    verdict: str


def tarp(fractions: np.ndarray, level: float = LEVEL) -> TarpSummary:
    """The TARP summary of ``fractions (B,)`` (``tarp_fractions``).

    Raises:
        ValueError: ``fractions`` is empty, not 1-D, or not all in [0, 1].
    """
    f = np.asarray(fractions, np.float64)
    if f.ndim != 1 or not len(f) or not np.all((f >= 0) & (f <= 1)):
        raise ValueError(f"fractions must be a non-empty (B,) array in [0, 1], got shape "
                         f"{f.shape}")
    alpha, lower, upper = ecdf_band(len(f))
    ecp = _ecdf(f, alpha)
    ks = stats.kstest(f, "uniform")
    difference = ecp - alpha
    outside = bool(((difference < lower - 1e-12) | (difference > upper + 1e-12)).any())
    if ks.pvalue >= level:
        verdict = "calibrated"
    else:
        verdict = "overdispersed" if difference.mean() > 0 else "underdispersed"
    return TarpSummary(len(f), level, alpha, ecp, lower, upper, float(ks.statistic),
                       float(ks.pvalue), outside, verdict)


MIN_PAIRS = 10  # fewer sampled pairs: no SBC or TARP block


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in values]


def sbc_dict(summary: SbcSummary) -> dict:
    """``summary`` as the ``sbc`` entry of an evaluation (JSON types; see ``scores.Sbc``)."""
    dimensions = [{
        "dim": d, "histogram": [int(c) for c in m.histogram], "chi2_p": m.chi2_p,
        "ks_p": m.ks_p, "p": m.p, "max_ecdf_deviation": m.max_ecdf_deviation,
        "ecdf_difference": _floats(m.ecdf_difference), "outside_band": m.outside_band,
        "mean_rank": m.mean_rank, "central_fraction": m.central_fraction,
        "verdict": m.verdict, "direction": m.direction}
        for d, m in enumerate(summary.marginals)]
    return {"samples": summary.samples, "pairs": summary.pairs, "bins": summary.bins,
            "level": summary.level, "expected": _floats(summary.expected),
            "histogram_low": _floats(summary.histogram_low),
            "histogram_high": _floats(summary.histogram_high), "grid": _floats(summary.z),
            "band_lower": _floats(summary.band_lower),
            "band_upper": _floats(summary.band_upper), "worst_p": summary.worst_p,
            "worst_dim": summary.worst_dim, "verdict": summary.verdict,
            "direction": summary.direction, "dimensions": dimensions}


def tarp_dict(summary: TarpSummary) -> dict:
    """``summary`` as the ``tarp`` entry of an evaluation (JSON types; see
    ``scores.Tarp``)."""
    return {"pairs": summary.pairs, "level": summary.level, "alpha": _floats(summary.alpha),
            "ecp": _floats(summary.ecp), "band_lower": _floats(summary.band_lower),
            "band_upper": _floats(summary.band_upper), "max_deviation": summary.max_deviation,
            "ks_p": summary.ks_p, "outside_band": summary.outside_band,
            "verdict": summary.verdict}


def calibration_entries(ranks: np.ndarray, fractions: np.ndarray, samples: int,
                        seed: int = 0) -> dict:
    """The ``sbc`` and ``tarp`` entries of an evaluation from the sampled pairs' ranks
    ``[C, D]`` and TARP fractions ``(C,)`` (scoring refuses beliefs with draws that are not
    finite, so every pair has both); empty with fewer than ``MIN_PAIRS`` pairs."""
    ranks, fractions = np.asarray(ranks), np.asarray(fractions, np.float64)
    if len(ranks) < MIN_PAIRS:
        return {}
    return {"sbc": sbc_dict(sbc(ranks, samples, seed)), "tarp": tarp_dict(tarp(fractions))}
