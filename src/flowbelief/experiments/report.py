"""``report.md``: the tables and figures of a ``reproduce`` run, readable on GitHub."""

from __future__ import annotations

__all__ = ["render_report", "write_report"]

from pathlib import Path

from flowbelief import registry
from flowbelief.files import atomic_path


def _pm(value: float | None, spread: float | None, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if spread is None:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {spread:.{digits}f}"


def _coverage(summary: dict) -> str:
    cov = summary.get("coverage", {})
    return " / ".join(f"{cov[k]:.3f}" for k in ("0.68", "0.95", "0.997") if k in cov)


def _spread(summary: dict, key: str, fallback: str) -> tuple[float | None, str]:
    """Seed spread when there are several seeds, else the single run's standard error."""
    seed_std = summary.get(f"{key}_seed_std")
    if seed_std is not None:
        return seed_std, "seed std"
    return summary.get(fallback), "SE"


def _ceiling(runs: dict, table: str, variant: str = "") -> float | None:
    for run in runs.values():
        if run["table"] == table and run["ceiling"] and run.get("variant", "") == variant:
            return run["summary"].get("log_likelihood_std")
    return None


def _gap(run: dict, ceiling: float | None) -> str:
    """The ceiling's score minus the run's, as a table cell: paired on the same pairs, with
    its standard error, where the runs' pairs were kept."""
    if run["ceiling"]:
        return "ceiling"
    if "gap_to_ceiling" in run["summary"]:
        s = run["summary"]
        return _pm(s["gap_to_ceiling"], s["gap_to_ceiling_se"])
    if ceiling is None:
        return "n/a"
    return f"{ceiling - run['summary']['log_likelihood_std']:.3f}"


def _table_one(runs: dict) -> list[str]:
    rows = [(n, r) for n, r in runs.items() if r["table"] == "I"]
    if not rows:
        return []
    lines = ["## Table I: temporal task (unimodal dataset), t = 13 s", "",
             "KL: the kNN estimate (k = 1, 1,000 held-out points against 1,000 model samples,"
             " in metres; lower is better), mean ± std over repeated draws, averaged over "
             "seeds, with the spread of that mean over seeds. Log-likelihood: exact, of the "
             "held-out true positions at t = 13 s (nats, physical units; higher is better). "
             "Coverage: fraction of held-out targets (all times) inside the model's 0.68 / "
             "0.95 / 0.997 highest-density regions.", "",
             "| model | seeds | KL (ours) | KL seed spread | log-lik. at 13 s (nats) | "
             "coverage 0.68 / 0.95 / 0.997 | KL (published) |",
             "|---|---|---|---|---|---|---|"]
    floor = None
    for _, run in rows:
        s = run["summary"]
        floor = floor or (s.get("kl_noise_floor_mean"), s.get("kl_noise_floor_std"))
        ll_spread, _ = _spread(s, "log_likelihood_t13", "log_likelihood_t13_se")
        bound = " (bound)" if s.get("log_likelihood_is_bound") else ""
        kl = _pm(s.get("kl_t13_mean"), s.get("kl_t13_std"))
        lines.append(
            f"| {run['label']} | {len(s['seeds'])} | {kl}"
            f" | {_pm(s.get('kl_t13_mean_seed_std'), None)} | "
            f"{_pm(s.get('log_likelihood_t13'), ll_spread)}{bound} | {_coverage(s)} | "
            f"{_pm(run['published'], None, 4)} |")
    if floor and floor[0] is not None:
        lines.append(f"| *noise floor: held-out data against more held-out data (the true "
                     f"model)* | | {_pm(floor[0], floor[1])} | | | | |")
    lines += ["", "Differences in KL smaller than the noise floor's spread are not real; the "
              "exact log-likelihood ranks the models more reliably.", ""]
    return lines


def _table_two(runs: dict) -> list[str]:
    rows = [(n, r) for n, r in runs.items() if r["table"] == "II"]
    if not rows:
        return []
    ceiling = _ceiling(runs, "II")
    lines = ["## Table II: history task (bimodal dataset, noisy observations)", "",
             "Mean log-likelihood of the held-out true position at the next kept point "
             "(whose time is unknown), in the paper's standardized units (comparable with the "
             "published column, which was computed on training data) and in physical units "
             "(nats, metres). ± is the seed spread for several seeds, else the standard error."
             " Gap: the particle filter's (Bayes-optimal) score minus the model's, paired on the "
             "same held-out pairs (nats; ± its standard error, clustered by trajectory).", "",
             "| model | seeds | log-lik. (standardized) | log-lik. (nats) | gap to ceiling |"
             " coverage 0.68 / 0.95 / 0.997 | published (standardized, train data) |",
             "|---|---|---|---|---|---|---|"]
    for _, run in rows:
        s = run["summary"]
        spread, _ = _spread(s, "log_likelihood_std", "log_likelihood_std_se")
        spread_phys, _ = _spread(s, "log_likelihood", "log_likelihood_se")
        gap = _gap(run, ceiling)
        lines.append(
            f"| {run['label']} | {len(s['seeds'])} | {_pm(s.get('log_likelihood_std'), spread)}"
            f" | {_pm(s.get('log_likelihood'), spread_phys)} | {gap} | {_coverage(s)} | "
            f"{_pm(run['published'], None, 4)} |")
    lines.append("")
    return lines


def _variants(runs: dict) -> list[str]:
    rows = [(n, r) for n, r in runs.items() if r["table"] == "variants"]
    if not rows:
        return []
    lines = ["## Beyond the paper: target time known, and filtering", "",
             "| variant | model | log-lik. (standardized) | gap to ceiling | coverage 0.68 / "
             "0.95 / 0.997 |", "|---|---|---|---|---|"]
    for _, run in rows:
        s = run["summary"]
        ceiling = _ceiling(runs, "variants", run["variant"])
        spread, _ = _spread(s, "log_likelihood_std", "log_likelihood_std_se")
        gap = _gap(run, ceiling)
        lines.append(f"| {run['variant']} | {run['label']} | "
                     f"{_pm(s.get('log_likelihood_std'), spread)} | {gap} | {_coverage(s)} |")
    lines.append("")
    return lines


def _ceiling_statement(runs: dict) -> list[str]:
    ceiling = _ceiling(runs, "II")
    if ceiling is None:
        return []
    learned = [(r["summary"]["log_likelihood_std"], r["label"]) for r in runs.values()
               if r["table"] == "II" and not r["ceiling"]
               and registry.kind(r["config"].get("model", {}).get("kind", "flow")).learned]
    if not learned:
        return []
    best_score, best_label = max(learned)
    best = next(r for r in runs.values() if r["label"] == best_label)["summary"]
    gap = best.get("gap_to_ceiling", ceiling - best_score)
    se = f" ± {best['gap_to_ceiling_se']:.3f} (paired)" if "gap_to_ceiling_se" in best else ""
    verdict = ("within" if gap <= 0.05 else "not yet within")
    return [f"**How far from the ceiling.** The particle filter scores {ceiling:.3f} "
            f"(standardized). The best learned model here, {best_label}, scores "
            f"{best_score:.3f}: "
            f"{gap:.3f}{se} nats below it, {verdict} the 0.05-nat goal at these settings.", ""]


def render_report(metrics: dict) -> str:
    """The Markdown report of a ``reproduce`` directory's ``metrics``."""
    runs = metrics["runs"]
    env = metrics["environment"]
    figures = metrics.get("figures", {})
    lines = [f"# flowbelief reproduction report: profile `{metrics['profile']}`", "",
             f"{metrics['description']}.", "",
             f"This invocation took {metrics['elapsed_s']:.0f} s on {env['cpus']} CPUs "
             f"({env['processor']}, {env['platform']}, torch threads {env['torch_threads']}); "
             "runs finished by an earlier invocation were reused. Every score is on held-out "
             "trajectories (a test split by trajectory that no model saw in training).", ""]
    if metrics["profile"] != "full":
        lines += [f"> These are **{metrics['profile']}** settings (fewer trajectories and "
                  "iterations than the paper; see the datasets and configurations below), "
                  "not the paper's. `flowbelief reproduce --full` uses the paper's.", ""]
    lines += _table_one(runs) + _table_two(runs) + _ceiling_statement(runs) + _variants(runs)
    captions = {
        "datasets": "Fig. 2: the datasets (points coloured by time, nominal trajectories).",
        "hpd_t13": "Fig. 3: true highest-density regions at t = 13 s with the held-out data.",
        "history_hpd": "Fig. 4: the history models' beliefs for one left-branching held-out "
                       "trajectory.",
        "loss_curves": "Fig. 5: training loss curves.",
        "calibration": "Calibration: observed HPD coverage against the nominal level.",
        "belief_gif": "The best history model's belief along the trajectory (animated).",
    }
    lines += ["## Figures", ""]
    for key, caption in captions.items():
        if key in figures:
            lines += [f"{caption}", "", f"![{key}]({figures[key]})", ""]
    lines += ["## How this was made", "", "```", metrics.get("command", ""), "```", "",
              "Datasets:", ""]
    for name, spec in metrics["datasets"].items():
        lines.append(f"- `{name}`: " + ", ".join(f"{k} = {v}" for k, v in spec.items()))
    lines += ["", "Runs (configuration overrides of the defaults; each run directory holds its "
              "full resolved `config.toml`):", ""]
    for name, run in runs.items():
        time_s = run["summary"].get("train_time_s", 0.0)
        lines.append(f"- `{name}` ({run['label']}), seeds {run['summary']['seeds']}, "
                     f"{time_s:.0f} s training per seed: `{run['config']}`")
    lines += ["", f"Evaluation settings: `{metrics['evaluation']}`", "", "Package versions: "
              + ", ".join(f"{k} {v}" for k, v in env["packages"].items())
              + f"; Python {env['python']}.", ""]
    return "\n".join(lines)


def write_report(metrics: dict, path: Path) -> Path:
    """Write ``render_report(metrics)`` to ``path``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(render_report(metrics))
    return path
