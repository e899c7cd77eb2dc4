r"""Evaluation results as text: the table ``flowbelief evaluate`` prints.

``evaluation_lines(result, learned=...)`` turns the scores of
``flowbelief.runs.pipeline.evaluate_run`` (a dict) into lines: one row per score (a label,
padded to the longest, then its value), then the per-step table of a trajectory task and
the per-horizon table of a history task with several horizons.

Example:
    >>> result = {"data": "b.h5 [test split]", "model": "cv", "task": "filter", "n": 3,
    ...           "log_likelihood_is_bound": False, "log_likelihood_std": -1.0,
    ...           "log_likelihood_std_se": 0.1, "log_likelihood": -2.0,
    ...           "log_likelihood_se": 0.1, "coverage": {"0.95": 1.0}}
    >>> print("\n".join(evaluation_lines(result, learned=False)))
    data                             b.h5 [test split]
    model                            cv on the filter task
    targets scored                   3
    log-likelihood, standardized     -1.0000 +- 0.1000
    log-likelihood, physical (nats)  -2.0000 +- 0.1000
    HPD coverage at 0.95 (nominal)   1.000
"""

from __future__ import annotations

__all__ = ["evaluation_lines"]

from collections.abc import Mapping
from typing import Any

Rows = list[tuple[str, str]]


def evaluation_lines(result: Mapping[str, Any], *, learned: bool) -> list[str]:
    """The lines of the evaluation table of ``result`` (``evaluate_run``'s scores);
    ``learned``: the model is a learned estimator (its conditioner is named)."""
    rows = _rows(result, learned)
    width = max(len(k) for k, _ in rows)
    lines = [f"{key:<{width}}  {value}" for key, value in rows]
    if result.get("by_step"):
        lines += ["", *_by_step(result["by_step"])]
    if result.get("by_horizon"):
        lines += ["", *_by_horizon(result["by_horizon"])]
    return lines


def _rows(result: Mapping[str, Any], learned: bool) -> Rows:
    """The ``(label, value)`` rows: the data, the model, the log-likelihoods and coverage,
    then what the task and the model add."""
    bound = " (a lower bound)" if result["log_likelihood_is_bound"] else ""
    rows = [
        ("data", result["data"]),
        ("model", f"{result['model']}" + (f" / {result['conditioner']}" if learned else "")
         + f" on the {result['task']} task"),
        ("targets scored", f"{result['n']}"),
        (f"log-likelihood, standardized{bound}",
         f"{result['log_likelihood_std']:.4f} +- {result['log_likelihood_std_se']:.4f}"),
        (f"log-likelihood, physical (nats){bound}",
         f"{result['log_likelihood']:.4f} +- {result['log_likelihood_se']:.4f}"),
    ]
    if result.get("short_trajectories"):
        rows.append(("trajectories too short for the task (skipped)",
                     f"{result['short_trajectories']} of {result['trajectories']}"))
    rows += [(f"HPD coverage at {k} (nominal)", f"{v:.3f}")
             for k, v in result["coverage"].items()]
    if "energy_score" in result:
        rows += _sampled_rows(result)
    if "ade_1" in result:
        rows += _trajectory_rows(result)
    if "kl_t13_mean" in result:
        rows += [("KL at t = 13 s (mean +- std over draws)",
                  f"{result['kl_t13_mean']:.4f} +- {result['kl_t13_std']:.4f}"),
                 ("KL noise floor (data vs data)",
                  f"{result['kl_noise_floor_mean']:.4f} +- {result['kl_noise_floor_std']:.4f}"),
                 ("log-likelihood at t = 13 s, physical",
                  f"{result['log_likelihood_t13']:.4f} +- {result['log_likelihood_t13_se']:.4f}")]
    if "against" in result:
        other = result["against"]
        rows += [(f"against {other['run']} ({other['model']}), its log-likelihood (nats)",
                  f"{other['log_likelihood']:.4f}"),
                 ("paired difference, this minus that (nats)",
                  f"{other['difference']:+.4f} +- {other['difference_se']:.4f} (SE clustered "
                  f"by trajectory, {other['n']} pairs)")]
    return rows


def _sampled_rows(result: Mapping[str, Any]) -> Rows:
    """The forecasting scores computed from samples."""
    rows = [("energy score (lower is better)",
             f"{result['energy_score']:.4f} +- {result['energy_score_se']:.4f}"),
            ("RMSE of the mean / of the most likely sample",
             f"{result['rmse_mean']:.4f} / {result['rmse_mode']:.4f}"),
            ("minADE / minFDE, best of 20",
             f"{result['min_ade_20']:.4f} / {result['min_fde_20']:.4f}"),
            (f"sharpness: mean 0.95 HPD volume ({result['sharpness_units']})",
             f"{result['sharpness_hpd95']:.4g} +- {result['sharpness_hpd95_se']:.2g}")]
    if result.get("nonfinite_samples"):
        rows.append(("non-finite samples (replaced by finite draws of their belief)",
                     f"{result['nonfinite_samples']:.2%}"))
    return rows


def _trajectory_rows(result: Mapping[str, Any]) -> Rows:
    """The trajectory task's scores (a joint belief over ``steps`` points)."""
    rows = [(f"log-likelihood per step ({result['steps']} steps, nats)",
             f"{result['log_likelihood_per_step']:.4f}"),
            ("ADE / FDE of the mean path (K = 1)",
             f"{result['ade_1']:.4f} / {result['fde_1']:.4f}"),
            ("ADE / FDE of the most likely sampled path",
             f"{result['ade_1_mode']:.4f} / {result['fde_1_mode']:.4f}"),
            ("KDE NLL from samples (nats per step)",
             f"{result['kde_nll']:.4f} +- {result['kde_nll_se']:.4f}")]
    rows += [(f"final position's HPD coverage at {k} (KDE)", f"{v:.3f}")
             for k, v in result["final_coverage"].items()]
    return rows


def _by_step(table: list[Mapping[str, Any]]) -> list[str]:
    """The trajectory task's errors per step ahead, one line per step."""
    lines = ["by step ahead:",
             f"{'step':>5} {'mean path error':>16} {'best of 20':>11} {'KDE NLL':>8}"]
    for row in table:
        lines.append(f"{row['step']:>5} {row['displacement_mean']:>16.3f} "
                     f"{row['min_displacement_20']:>11.3f} {row['kde_nll']:>8.3f}")
    return lines


def _by_horizon(table: list[Mapping[str, Any]]) -> list[str]:
    """The scores per time ahead of the last observation, one line per horizon."""
    lines = ["by time ahead of the last observation (s):",
             f"{'ahead':>10} {'pairs':>7} {'log-lik. (nats)':>20} {'cov. 0.95':>9} "
             f"{'energy':>8} {'RMSE':>8} {'minFDE20':>8}"]
    for row in table:
        sampled = (f"{row['coverage_0.95']:>9.3f} {row['energy_score']:>8.3f} "
                   f"{row['rmse_mean']:>8.3f} {row['min_fde_20']:>8.3f}"
                   if row["n_sampled"] else f"{'(none sampled)':>35}")
        lines.append(f"{row['ahead_s']:>10} {row['n']:>7} "
                     f"{row['log_likelihood']:>10.3f} +- {row['log_likelihood_se']:<6.3f} "
                     f"{sampled}")
    return lines
