"""Score an estimator on held-out data: log-likelihood, HPD coverage, forecasting metrics
from samples (energy score, RMSE, minADE / minFDE, sharpness; by horizon where the task has
one), and the temporal task's kNN KL at t = 13 s with its noise floor.

A target with angles (``TaskData.circular``) is scored on the circle: wrapped errors and
displacements, circular means, the energy score on the unit circle
(``forecasting``), SBC on the log-density and TARP with wrapped distances for the angles
(``calibration``); log-likelihoods and HPD coverage need nothing (densities are on the
circle already). Without angles every score is what it was before.
"""

from __future__ import annotations

__all__ = ["NonFiniteDraws", "coverage_ranks", "horizon_groups", "sampled_scores", "score",
           "time_ahead"]

from collections.abc import Callable

import numpy as np
import torch
from torch.distributions import Distribution

from flowbelief.angles import wrapped_difference
from flowbelief.data.tasks import Batch, Standardizer, TaskData
from flowbelief.evaluation import forecasting
from flowbelief.evaluation.blocks import block_rows, blocked_log_prob, draw_blocks
from flowbelief.evaluation.calibration import (
    calibration_entries,
    sbc_ranks,
    sbc_statistics,
    tarp_fractions,
)
from flowbelief.evaluation.metrics import (
    LEVELS,
    calibration_curve,
    coverage,
    hpd_ranks,
    knn_kl_repeated,
    mean_and_se,
)
from flowbelief.tasks.temporal import KL_TIME  # noqa: F401 - as flowbelief.evaluation.KL_TIME

ENERGY_SPREAD = 100  # samples per context that estimate the energy score's spread term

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
def sampled_scores(predict: Predict, data: TaskData, contexts: int = 2000, samples: int = 500,
                   seed: int = 0, batch_size: int = 500, device: torch.device | str = "cpu",
                   best_of: int = 20) -> dict[str, np.ndarray]:
    """Scores of up to ``contexts`` random pairs from ``samples`` draws of each belief.

    Raises:
        NonFiniteDraws: a belief gave a draw (or a draw's log-density) that is not finite.

    Returns:
        ``(C,)`` arrays: ``index`` (the pairs), ``rank`` (HPD ranks, see
        ``metrics.hpd_ranks``), ``energy`` (energy score), ``sq_mean`` and ``sq_mode``
        (squared errors of the sample mean and of the most likely sample), ``min_ade`` and
        ``min_fde`` (best of ``best_of`` samples), ``hpd_volume`` (the 0.95 region's),
        ``tarp_f`` (TARP fractions, see ``calibration.tarp_fractions``) and ``(C, D)``
        ``sbc_rank`` (each flat target dimension's rank among the draws);
        for the trajectory task also ``ade_mean``, ``fde_mean``, ``ade_mode``, ``fde_mode``
        (K = 1), ``final_rank`` (the final position's HPD rank under a KDE) and ``(C, H)``
        ``step_error`` (the mean's displacement), ``step_min_20`` and ``step_kde`` (the
        per-step KDE log-density).
    """
    picker = torch.Generator().manual_seed(seed)
    index = torch.randperm(len(data), generator=picker)[:contexts]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (
        "rank", "energy", "sq_mean", "sq_mode", "min_ade", "min_fde", "hpd_volume",
        "sbc_rank", "tarp_f")}
    k = min(best_of, samples)
    calibration_rng = np.random.default_rng(seed)  # SBC's ties, TARP's reference points
    shape = data.config.event_shape
    angles = Angles(data.circular, shape)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for part in index.split(batch_size):
            batch = data.batch(part).to(device)
            dist = predict(batch)
            draws = dist.sample((samples,))
            draw_logp = blocked_log_prob(dist, draws).double().cpu().numpy()
            target_logp = dist.log_prob(batch.target).double().cpu().numpy()
            target = batch.target.double().cpu().numpy()
            draws = draws.double().cpu().numpy()
            del dist
            for block in _context_blocks(len(target), samples, shape):
                _score_block(parts, draws[:, block], draw_logp[:, block], target_logp[block],
                             target[block], shape, k, calibration_rng, angles)
    out = {key: np.concatenate(v) for key, v in parts.items()}
    out["index"] = index.numpy()
    return out


def _context_blocks(count: int, samples: int, shape: tuple[int, ...]) -> list[slice]:
    """Consecutive blocks of ``count`` contexts whose sample-based scores (about 18
    ``[N, b, *E]`` float64 arrays: a dozen for the forecasting scores, the rest for SBC's
    comparisons and TARP's standardized points and distances; the energy score's
    ``[b, 100, 100]`` distances) fit in ``blocks.block_budget`` (at least 16 contexts a
    block)."""
    event = int(np.prod(shape))
    per_context = 8 * (18 * samples * (event + 1) + ENERGY_SPREAD ** 2)
    sizes = draw_blocks(count, block_rows(per_context))  # whole 16s: the same last bits
    ends = np.cumsum(sizes)
    return [slice(int(end - size), int(end)) for size, end in zip(sizes, ends, strict=True)]


class Angles:
    """Which target values are angles: ``flat``, indices into the flat event (as
    ``TaskData.circular``), and ``step``, into the ``D`` values of one step of a joint
    target ``(H, D)`` (``flat`` itself for a one-point target)."""

    def __init__(self, flat: tuple[int, ...], shape: tuple[int, ...]) -> None:
        self.flat = tuple(flat)
        self.step = tuple(sorted({i % shape[-1] for i in flat})) if len(shape) == 2 \
            else self.flat


def _score_block(parts: dict[str, list[np.ndarray]], draws: np.ndarray,
                 draw_logp: np.ndarray, target_logp: np.ndarray, target: np.ndarray,
                 shape: tuple[int, ...], k: int, rng: np.random.Generator,
                 angles: Angles) -> None:
    """Append the scores of a block of ``b`` contexts to ``parts``: their draws
    ``[N, b, *E]`` (flat events), the draws' and the targets' log-densities ``[N, b]``,
    ``(b,)``, the targets ``[b, *E]``; ``rng`` for SBC and TARP; ``angles``: which values
    are angles."""
    _check_finite(draws, draw_logp)
    flat = angles.flat
    ranks, fractions = _calibration_parts(draws, target, rng, flat, draw_logp, target_logp)
    parts["sbc_rank"].append(ranks)
    parts["tarp_f"].append(fractions)
    parts["rank"].append(hpd_ranks(target_logp, draw_logp))
    parts["energy"].append(forecasting.energy_score(draws, target, ENERGY_SPREAD, flat))
    parts["sq_mean"].append(forecasting.squared_error(forecasting.sample_mean(draws, flat),
                                                      target, flat))
    parts["sq_mode"].append(forecasting.squared_error(
        forecasting.most_likely(draws, draw_logp), target, flat))
    if len(shape) == 2:  # [N, b, H, D] paths; sharpness: the final position's region
        draws = draws.reshape(*draws.shape[:2], *shape)
        target = target.reshape(len(target), *shape)
        parts["hpd_volume"].append(_trajectory_scores(parts, draws, target, draw_logp, k,
                                                      angles.step))
    else:
        parts["hpd_volume"].append(forecasting.hpd_volume(draw_logp, 0.95))
    ade, fde = forecasting.best_of_k(draws, target, k, angles.step)
    parts["min_ade"].append(ade)
    parts["min_fde"].append(fde)


class NonFiniteDraws(ValueError):
    """A belief gave draws that are not finite: its sample-based scores are undefined."""


def _check_finite(draws: np.ndarray, logp: np.ndarray) -> None:
    """Refuse draws ``[N, b, *E]`` (or their log-densities ``[N, b]``) that are not all
    finite, saying how many: a score from the finite ones alone would score a truncated
    belief, and replacing them would hide the defect.

    Raises:
        NonFiniteDraws: naming the count.
    """
    bad = ~np.isfinite(draws.reshape(*draws.shape[:2], -1)).all(axis=-1) | ~np.isfinite(logp)
    if bad.any():
        raise NonFiniteDraws(
            f"{int(bad.sum())} of {bad.size} draws of the beliefs ({int(bad.any(axis=0).sum())}"
            f" of {bad.shape[1]} pairs) are not finite, or their log-densities are not: "
            "their sample-based scores are undefined. Flows saved before MADE inputs were "
            "bounded (flow.made_input_bound = 0) can overflow so far from their data; "
            "retrain with the default bound")


def _calibration_parts(draws: np.ndarray, target: np.ndarray, rng: np.random.Generator,
                       circular: tuple[int, ...] = (), draw_logp: np.ndarray | None = None,
                       target_logp: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """SBC ranks ``[b, D]`` and TARP fractions ``(b,)`` of finite draws ``[N, b, *E]``
    (``_check_finite``) and targets ``[b, *E]``, events flattened (``circular``: the flat
    event's angles, ranked by the log-densities ``draw_logp [N, b]``, ``target_logp
    (b,)``; see ``calibration``)."""
    draws = draws.reshape(*draws.shape[:2], -1)
    target = target.reshape(len(target), -1)
    ranked = sbc_statistics(draws, target, draw_logp, target_logp, circular)
    return sbc_ranks(*ranked, rng), tarp_fractions(draws, target, rng, circular)


def _trajectory_scores(parts: dict[str, list[np.ndarray]], draws: np.ndarray,
                       target: np.ndarray, draw_logp: np.ndarray, k: int,
                       circular: tuple[int, ...] = ()) -> np.ndarray:
    """The trajectory-forecasting protocol's scores of ``draws [N, B, H, D]``: ADE / FDE of
    the mean and of the most likely path (K = 1), each step's displacement and best-of-``k``
    displacement, the per-step KDE log-density, and the final position's HPD rank under a
    KDE of half the samples (ranked against the other half). Returns the 0.95 HPD area of
    the final position under that KDE ``(B,)``. ``circular``: the angles among the ``D``."""
    mean = forecasting.sample_mean(draws, circular)
    ade, fde = forecasting.displacements(mean[None], target, circular)
    parts.setdefault("ade_mean", []).append(ade[0])
    parts.setdefault("fde_mean", []).append(fde[0])
    mode = forecasting.most_likely(draws, draw_logp)
    ade, fde = forecasting.displacements(mode[None], target, circular)
    parts.setdefault("ade_mode", []).append(ade[0])
    parts.setdefault("fde_mode", []).append(fde[0])
    parts.setdefault("step_error", []).append(
        _step_displacements(mean[None], target, circular)[0])
    parts.setdefault("step_min_20", []).append(
        _step_displacements(draws[:k], target, circular).min(axis=0))
    steps = target.shape[1]
    per_step = np.stack([forecasting.kde_log_prob(draws[:, :, h], target[:, h],
                                                  circular=circular)
                         for h in range(steps)], axis=1)  # [B, H]
    parts.setdefault("step_kde", []).append(per_step)
    half = len(draws) // 2
    fit, ref = draws[:half, :, -1], draws[half:, :, -1]
    truth = forecasting.kde_log_prob(fit, target[:, -1], circular=circular)
    at_ref = np.stack([forecasting.kde_log_prob(fit, ref[m], circular=circular)
                       for m in range(len(ref))])
    parts.setdefault("final_rank", []).append(hpd_ranks(truth, at_ref))
    return forecasting.hpd_volume(at_ref, 0.95)


def _step_displacements(paths: np.ndarray, target: np.ndarray,
                        circular: tuple[int, ...] = ()) -> np.ndarray:
    """``[N, B, H]`` each step's displacement of ``paths [N, B, H, D]`` from ``target
    [B, H, D]`` (angles ``circular`` by wrapped differences)."""
    return np.linalg.norm(wrapped_difference(paths, target[None], circular), axis=-1)


def coverage_ranks(predict: Predict, data: TaskData, contexts: int = 2000, samples: int = 500,
                   seed: int = 0, batch_size: int = 500, device: torch.device | str = "cpu"
                   ) -> np.ndarray:
    """HPD ranks ``u_b`` (see ``metrics.hpd_ranks``) for up to ``contexts`` random pairs."""
    return sampled_scores(predict, data, contexts, samples, seed, batch_size, device)["rank"]


def time_ahead(data: TaskData) -> np.ndarray | None:
    """``(P,)`` seconds from each pair's last observation to its target (history tasks;
    None for the others, which have no horizon)."""
    if not data.config.scored_by_time_ahead:
        return None
    last = data.features[data.starts + data.lengths - 1, -1].double().numpy()
    return np.round(np.asarray(data.target_time, np.float64) - last, 3)


def horizon_groups(ahead: np.ndarray, max_groups: int = 8) -> tuple[np.ndarray, list[str]]:
    """Group pairs by their time ahead: one group per value when there are at most
    ``max_groups`` values, else quantile bins. Returns ``(P,)`` group ids and the groups'
    labels (seconds: ``"0.1"``, or ``"0.2-0.3"`` for the range of a bin's values)."""
    values = np.unique(ahead)
    if len(values) <= max_groups:
        return np.searchsorted(values, ahead), [f"{v:g}" for v in values]
    edges = np.unique(np.quantile(ahead, np.linspace(0, 1, max_groups - 1)))
    ids = np.clip(np.searchsorted(edges, ahead, side="right") - 1, 0, len(edges) - 2)
    labels = []
    for g in range(len(edges) - 1):
        inside = ahead[ids == g]
        low, high = (inside.min(), inside.max()) if inside.size else (edges[g], edges[g + 1])
        labels.append(f"{low:g}" if low == high else f"{low:g}-{high:g}")
    return ids, labels


def _forecast_summary(sampled: dict[str, np.ndarray], shape: tuple[int, ...]) -> dict:
    """Means (and standard errors) of the sampled scores."""
    out = {}
    for key, name in (("energy", "energy_score"), ("min_ade", "min_ade_20"),
                      ("min_fde", "min_fde_20"), ("hpd_volume", "sharpness_hpd95")):
        out[name], out[f"{name}_se"] = mean_and_se(sampled[key])
    for key, name in (("sq_mean", "rmse_mean"), ("sq_mode", "rmse_mode")):
        out[name] = float(np.sqrt(np.mean(sampled[key])))
    dim = shape[-1] if len(shape) == 2 else shape[0]  # a trajectory's: its final position's
    out["sharpness_units"] = f"target units^{dim}" if dim != 1 else "target units"
    if "ade_mean" in sampled:
        for key, name in (("ade_mean", "ade_1"), ("fde_mean", "fde_1"),
                          ("ade_mode", "ade_1_mode"), ("fde_mode", "fde_1_mode")):
            out[name], out[f"{name}_se"] = mean_and_se(sampled[key])
        kde = sampled["step_kde"].mean(axis=1)
        out["kde_nll"], out["kde_nll_se"] = mean_and_se(-kde)
        out["final_coverage"] = coverage(sampled["final_rank"], LEVELS)
        out["by_step"] = [
            {"step": h + 1, "displacement_mean": float(sampled["step_error"][:, h].mean()),
             "min_displacement_20": float(sampled["step_min_20"][:, h].mean()),
             "kde_nll": float(-sampled["step_kde"][:, h].mean())}
            for h in range(sampled["step_error"].shape[1])]
    return out


def _by_horizon(data: TaskData, logp: np.ndarray, sampled: dict[str, np.ndarray]
                ) -> list[dict] | None:
    ahead = time_ahead(data)
    if ahead is None:
        return None
    ids, labels = horizon_groups(ahead)
    sampled_ids = ids[sampled["index"]]
    rows = []
    for g, label in enumerate(labels):
        mine = ids == g
        if not mine.any():
            continue
        mean, se = mean_and_se(logp[mine])
        row = {"ahead_s": label, "n": int(mine.sum()), "log_likelihood": mean,
               "log_likelihood_se": se}
        picked = sampled_ids == g
        row["n_sampled"] = int(picked.sum())
        if picked.any():
            row["coverage_0.95"] = float(np.mean(sampled["rank"][picked] <= 0.95))
            row["energy_score"] = float(np.mean(sampled["energy"][picked]))
            row["rmse_mean"] = float(np.sqrt(np.mean(sampled["sq_mean"][picked])))
            row["min_fde_20"] = float(np.mean(sampled["min_fde"][picked]))
        rows.append(row)
    return rows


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
        (``{"0.68", "0.95", "0.997"}``), ``calibration`` (levels, observed); ``sbc`` and
        ``tarp`` (``calibration.calibration_entries``; absent with fewer than 10 sampled
        pairs); from the same
        sampled pairs as the coverage: ``energy_score``, ``rmse_mean``, ``rmse_mode``,
        ``min_ade_20``, ``min_fde_20`` (equal for one-step targets), ``sharpness_hpd95``
        (each with ``_se`` except the RMSEs); for the history task ``by_horizon`` (a row
        per time ahead of the last observation); and for the
        temporal task ``kl_t13_mean``, ``kl_t13_std``, ``kl_noise_floor_mean``,
        ``kl_noise_floor_std``, ``log_likelihood_t13``, ``log_likelihood_t13_se``.
    """
    logp = target_log_prob(predict, data, device=device) if log_probs is None else log_probs
    offset = standardizer.log_scale()
    mean, se = mean_and_se(logp)
    sampled = sampled_scores(predict, data, coverage_contexts, coverage_samples, seed,
                             device=device)
    ranks = sampled["rank"]
    levels, observed = calibration_curve(ranks)
    result = {
        "n": int(len(data)),
        "log_likelihood": mean, "log_likelihood_se": se,
        "log_likelihood_std": mean + offset, "log_likelihood_std_se": se,
        "log_likelihood_is_bound": not exact_log_prob,
        "coverage": coverage(ranks, LEVELS),
        "coverage_contexts": int(len(ranks)),
        "calibration": {"levels": levels.tolist(), "observed": observed.tolist()},
        **calibration_entries(sampled["sbc_rank"], sampled["tarp_f"], coverage_samples, seed),
        **_forecast_summary(sampled, data.config.event_shape),
    }
    if len(data.config.event_shape) == 2:
        steps = data.config.event_shape[0]
        result["log_likelihood_per_step"] = mean / steps
        result["steps"] = steps
    by_horizon = _by_horizon(data, logp, sampled)
    if by_horizon is not None:
        result["by_horizon"] = by_horizon
    if data.config.kl_time is not None:
        at = np.isclose(data.target_time, data.config.kl_time, atol=1e-6)
        if at.sum() >= 4:
            t13 = torch.as_tensor(np.nonzero(at)[0])
            m13, se13 = mean_and_se(logp[at])
            result.update(log_likelihood_t13=m13, log_likelihood_t13_se=se13,
                          log_likelihood_t13_std=m13 + offset, n_t13=int(at.sum()))
            truth = data.targets[t13].double().numpy()
            context = torch.as_tensor(data.config.kl_context()[None], dtype=torch.float32)
            batch = Batch(context, torch.tensor([context.shape[1]]), None,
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
