"""``report.md``: the tables and figures of a ``reproduce`` run, readable on GitHub."""

from __future__ import annotations

__all__ = ["format_duration", "render_report", "write_report"]

import json
import math
import statistics
from pathlib import Path

from flowbelief import registry
from flowbelief.evaluation.scores import Scores, as_scores
from flowbelief.files import atomic_path
from flowbelief.schema import dotted


def _pm(value: float | None, spread: float | None, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if spread is None:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {spread:.{digits}f}"


def _value(value: object) -> str:
    """A configuration value as TOML writes it (``"lstm"``, ``true``, ``[8, 8]``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + " }"
    return str(value)


def _settings(values: dict) -> str:
    """``values`` as a list of ``key = value`` code spans, for text or a table cell."""
    items = list(dotted(values).items())
    if not items:
        return "none (the defaults)"
    return ", ".join(f"`{k} = {_value(v)}`".replace("|", "\\|") for k, v in items)


def _seed_list(seeds: list) -> str:
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(str(s) for s in seeds)


def _coverage(summary: dict, contexts: bool = False) -> str:
    """The coverage cell, mean over seeds; with ``contexts``, the held-out contexts per
    seed it was counted on, in brackets."""
    cov = summary.get("coverage", {})
    cell = " / ".join(f"{cov[k]:.3f}" for k in ("0.68", "0.95", "0.997") if k in cov)
    if contexts and cell and "coverage_contexts" in summary:
        cell += f" ({int(summary['coverage_contexts']):,})"
    return cell


def _coverage_note(rows: list[tuple[str, dict]]) -> tuple[str, bool]:
    """A phrase saying how many held-out contexts per seed each row's coverage counts
    (with the standard error that gives at 0.68), and whether the rows differ, so that
    each cell names its own count."""
    counts = sorted({int(r["summary"]["coverage_contexts"]) for _, r in rows
                     if "coverage_contexts" in r["summary"] and r["summary"].get("coverage")})
    if not counts:
        return "", False
    se = ", ".join(f"{(0.68 * 0.32 / n) ** 0.5:.3f} from {n:,}" for n in counts)
    if len(counts) == 1:
        return (f"of {counts[0]:,} held-out contexts per seed (its standard error at 0.68: "
                f"{se}), mean over seeds", False)
    return ("mean over seeds, each of the held-out contexts per seed in brackets (its "
            f"standard error at 0.68: {se})", True)


def _spread(summary: dict, key: str, fallback: str) -> tuple[float | None, str]:
    """Seed spread when there are several seeds, else the single run's standard error."""
    seed_std = summary.get(f"{key}_seed_std")
    if seed_std is not None:
        return seed_std, "seed std"
    return summary.get(fallback), "SE"


def _seed_scores(run: dict) -> list[Scores]:
    """The evaluations of a run's seeds (``run["seeds"]``, in seed order as stored)."""
    return [as_scores(seed) for seed in run.get("seeds", {}).values()]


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
    points = _kl_points(rows)
    note, contexts = _coverage_note(rows)
    lines = ["## Table I: temporal task (unimodal dataset), t = 13 s", "",
             f"KL: the kNN estimate (k = 1, {points} held-out points against {points} model "
             "samples, in metres; lower is better), mean ± std over repeated draws, averaged over "
             "seeds, with the spread of that mean over seeds. Log-likelihood: exact, of the "
             "held-out true positions at t = 13 s (nats, physical units; higher is better). "
             "Coverage: fraction of held-out targets (all times) inside the model's 0.68 / "
             "0.95 / 0.997 highest-density regions" + (f", {note}." if note else "."), "",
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
            f"{_pm(s.get('log_likelihood_t13'), ll_spread)}{bound} | "
            f"{_coverage(s, contexts)} | "
            f"{_pm(run['published'], None, 4)} |")
    if floor and floor[0] is not None:
        lines.append(f"| *noise floor: held-out data against more held-out data (the true "
                     f"model)* | | {_pm(floor[0], floor[1])} | | | | |")
    lines += ["", "Differences in KL smaller than the noise floor's spread are not real; the "
              "exact log-likelihood ranks the models more reliably.", ""]
    lines += _negative_kl_note(rows, floor, points)
    return lines


def _kl_points(rows: list[tuple[str, dict]]) -> str:
    """How many points each side of the KL estimates had (from the runs' evaluations)."""
    counts = sorted({int(seed.temporal.kl_points) for _, run in rows
                     for seed in _seed_scores(run) if seed.temporal is not None})
    if not counts:
        return "1,000"
    if len(counts) == 1:
        return f"{counts[0]:,}"
    return f"{counts[0]:,}-{counts[-1]:,}"


def _negative_kl_note(rows: list[tuple[str, dict]], floor: tuple | None, points: str
                      ) -> list[str]:
    """One line on why a KL estimate can be negative, when one is."""
    negative = [f"{run['label']} {run['summary']['kl_t13_mean']:.3f}" for _, run in rows
                if run["summary"].get("kl_t13_mean") is not None
                and run["summary"]["kl_t13_mean"] < 0]
    floor_mean = floor[0] if floor else None
    if floor_mean is not None and floor_mean < 0:
        negative.append(f"the noise floor {floor_mean:.3f}")
    if not negative:
        return []
    if floor_mean is not None:
        floor_text = (f"the noise floor (the same estimate between two draws of the held-out "
                      f"data, whose true KL is 0) is {_pm(floor_mean, floor[1])} here")
    else:
        floor_text = "no noise floor was computed for these runs"
    return [f"*Negative KL ({'; '.join(negative)}):* the true KL is never below 0, but this "
            f"nearest-neighbour estimate from finite samples ({points} points each side) is "
            f"biased and noisy and can fall below it; {floor_text}, so a KL below 0, or within "
            "the floor's spread of it, means indistinguishable from the data at this sample "
            "size, not better than it.", ""]


def _table_two(runs: dict) -> list[str]:
    rows = [(n, r) for n, r in runs.items() if r["table"] == "II"]
    if not rows:
        return []
    ceiling = _ceiling(runs, "II")
    note, contexts = _coverage_note(rows)
    lines = ["## Table II: history task (bimodal dataset, noisy observations)", "",
             "Mean log-likelihood of the held-out true position at the next kept point "
             "(whose time is unknown), in the paper's standardized units (comparable with the "
             "published column, which was computed on training data) and in physical units "
             "(nats, metres). ± is the seed spread for several seeds, else the standard error."
             " Gap: the particle filter's (Bayes-optimal) score minus the model's, paired on the "
             "same held-out pairs (nats; ± its standard error, clustered by trajectory)."
             + (f" Coverage: {note}." if note else ""), "",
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
            f" | {_pm(s.get('log_likelihood'), spread_phys)} | {gap} | "
            f"{_coverage(s, contexts)} | "
            f"{_pm(run['published'], None, 4)} |")
    lines.append("")
    return lines


def _variants(runs: dict) -> list[str]:
    rows = [(n, r) for n, r in runs.items() if r["table"] == "variants"]
    if not rows:
        return []
    note, contexts = _coverage_note(rows)
    lines = ["## Beyond the paper: target time known, and filtering", ""]
    if note:
        lines += [f"Coverage: {note}.", ""]
    lines += ["| variant | model | log-lik. (standardized) | gap to ceiling | coverage 0.68 / "
              "0.95 / 0.997 |", "|---|---|---|---|---|"]
    for _, run in rows:
        s = run["summary"]
        ceiling = _ceiling(runs, "variants", run["variant"])
        spread, _ = _spread(s, "log_likelihood_std", "log_likelihood_std_se")
        gap = _gap(run, ceiling)
        lines.append(f"| {run['variant']} | {run['label']} | "
                     f"{_pm(s.get('log_likelihood_std'), spread)} | {gap} | "
                     f"{_coverage(s, contexts)} |")
    lines.append("")
    return lines


def _mean_std(values: list[float]) -> str:
    """``mean ± std`` over seeds (sample std); the value alone for one seed."""
    if not values:
        return "n/a"
    return _pm(statistics.mean(values), statistics.stdev(values) if len(values) > 1 else None)


def _range(values: list[float], form: str) -> str:
    """``low-high`` of ``values`` in ``form``; one value alone; ``n/a`` for none."""
    if not values:
        return "n/a"
    low, high = form.format(min(values)), form.format(max(values))
    return low if low == high else f"{low}-{high}"


def _training_times(run: dict) -> str:
    """The range of a run's training times over its seeds, in one unit: ``2 s``,
    ``5.6-7.9 min``, ``3.6-3.9 h``; ``not trained`` for a filter (nothing to learn),
    ``n/a`` where no time was recorded."""
    records = [seed.training or {} for seed in _seed_scores(run)]
    times = [record["train_time_s"] for record in records if "train_time_s" in record]
    if not times:
        untrained = records and all(record.get("trained") is False for record in records)
        return "not trained" if untrained else "n/a"
    longest = max(times)
    scale, unit, form = ((3600, "h", "{:.1f}") if longest >= 3600 else
                         (60, "min", "{:.1f}") if longest >= 60 else (1, "s", "{:.0f}"))
    return _range([t / scale for t in times], form) + f" {unit}"


def _ablation_table(metrics: dict) -> list[str]:
    """What bought what: the profile's ``[ablation]`` steps, each the step before plus one
    change, with its paired gap to the shared reference and its gain over the step before,
    paired by seed (each seed's gap minus the same seed's gap one step before)."""
    ablation = metrics.get("ablation") or {}
    runs = metrics["runs"]
    steps = [s for s in ablation.get("steps", [])
             if "gap_to_ceiling_seeds" in runs.get(s["run"], {}).get("summary", {})]
    if len(steps) < 2:
        return []
    reference = runs[steps[0]["run"]].get("against", "")
    label = runs[reference]["label"] if reference in runs else "the reference run"
    lines = [f"## {ablation.get('title') or 'What bought what'}", "",
             "Each step is the step before plus one change. Gap: the score of the reference, "
             f"the {label}, minus the step's, paired on the same held-out pairs, in nats "
             "(mean ± std over seeds; each seed's own standard error, clustered by "
             "trajectory, is in the SE column). Gain: each seed's gap one step before minus "
             "its gap now, over the seeds both steps ran (mean ± std; positive: the change "
             "helped).", "",
             "| step | run | change | seeds | gap to the reference (nats) | SE per seed | "
             "gain over the step before (nats) | coverage at 0.68 | training per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    before: dict[str, float] | None = None
    for number, step in enumerate(steps):
        run = runs[step["run"]]
        summary = run["summary"]
        gaps = summary["gap_to_ceiling_seeds"]
        ses = summary.get("gap_to_ceiling_se_seeds", {})
        if before is None:
            gain = "n/a"
        else:
            common = [seed for seed in gaps if seed in before]
            gain = _mean_std([before[seed] - gaps[seed] for seed in common])
            if len(common) < max(len(gaps), len(before)):
                gain += f" ({len(common)} seeds)"
        se = _range([float(v) for v in ses.values()], "{:.3f}")
        coverage = [seed.coverage.p68 for seed in _seed_scores(run)]
        lines.append(f"| {number} | `{step['run']}` | {step['change']} | {len(gaps)} | "
                     f"{_mean_std(list(gaps.values()))} | {se} | {gain} | "
                     f"{_range(coverage, '{:.3f}')} | {_training_times(run)} |")
        before = gaps
    lines.append("")
    return lines


def _number(value: float | None, digits: int = 3) -> str:
    """A table cell's number; ``n/a`` where it is missing or not finite."""
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f}"


def _pair(summary: dict, first: str, second: str) -> str:
    return f"{_number(summary.get(first))} / {_number(summary.get(second))}"


def _trajectory_table(runs: dict) -> list[str]:
    """The joint H-step beliefs (``table = "trajectory"``): one row per model, every number
    from the runs' evaluations."""
    rows = [(n, r) for n, r in runs.items() if r["table"] == "trajectory"]
    if not rows:
        return []
    steps = next((r["summary"]["steps"] for _, r in rows if "steps" in r["summary"]), 12)
    datasets = sorted({r["dataset"] for _, r in rows})
    contexts = sorted({int(r["summary"]["coverage_contexts"]) for _, r in rows
                       if "coverage_contexts" in r["summary"]})
    sampled = (f"{contexts[0]:,}" if len(contexts) == 1 else
               f"{contexts[0]:,}-{contexts[-1]:,}") if contexts else "a subset of the"
    lines = [f"## Joint {steps}-step beliefs ({', '.join(datasets)} dataset)", "",
             f"The trajectory task: from the last observations of a history, the next {steps} "
             f"kept points jointly (one event of {steps} x 2 values, step-major), whose times "
             "are not given (the kept points are about a second apart, irregularly). "
             "Log-likelihood: the exact joint log-density of the held-out true path divided by "
             f"{steps} (nats, metres; higher is better). From sampled paths, on "
             f"{sampled} held-out pairs per model: minADE@20 / minFDE@20, the best of 20 "
             "sampled paths' average and final displacement; ADE@1 / FDE@1, the mean path's "
             "(K = 1); KDE NLL, the per-step negative log-density of a kernel density "
             "estimate of the samples (nats; lower is better), the score of models that only "
             "sample; 0.95 coverage, the fraction of true paths inside the belief's joint 0.95 "
             "highest-density region, and of true final positions inside the 0.95 region of "
             "the final position (from a KDE of the samples). Displacements in metres.", "",
             "| model | seeds | pairs (sampled) | log-lik. per step (nats) | "
             "minADE@20 / minFDE@20 (m) | ADE@1 / FDE@1 (m) | KDE NLL (nats per step) | "
             "0.95 coverage: joint / final position |",
             "|---|---|---|---|---|---|---|---|"]
    deterministic = []
    undefined = []
    for _, run in rows:
        s = run["summary"]
        kind = run["config"].get("model", {}).get("kind", "flow")
        pairs = f"{int(s['n']):,}" if "n" in s else "n/a"
        if "coverage_contexts" in s:
            pairs += f" ({int(s['coverage_contexts']):,})"
        best = _pair(s, "min_ade_20", "min_fde_20")
        if kind == "cv":  # deterministic in the field: best of 20 is its one forecast
            deterministic.append(run["label"])
            best = (f"{_pair(s, 'ade_1', 'fde_1')} (deterministic; sampled from its fitted "
                    f"spread: {best})")
        if any(not math.isfinite(s[k]) for k in ("min_ade_20", "min_fde_20", "ade_1",
                                                 "fde_1", "kde_nll") if k in s):
            undefined.append(run["label"])
        cov = s.get("coverage", {}).get("0.95")
        final = s.get("final_coverage", {}).get("0.95")
        lines.append(
            f"| {run['label']} | {len(s['seeds'])} | {pairs} | "
            f"{_number(s.get('log_likelihood_per_step'))} | {best} | "
            f"{_pair(s, 'ade_1', 'fde_1')} | {_number(s.get('kde_nll'))} | "
            f"{_number(cov)} / {_number(final)} |")
    lines += ["", "No ceiling is shown: the particle filter's belief over a joint path (the "
              f"{steps} unknown target times and the states between them) is not tractable, "
              "so this table has no Bayes-optimal reference; the models are compared with each "
              "other only."]
    if deterministic:
        lines += ["", f"Constant velocity (here: {'; '.join(deterministic)}) is "
                  "deterministic in the trajectory-forecasting literature: read as the field "
                  "reads it, its "
                  "best of 20 is its one forecast, so its minADE@20 / minFDE@20 equal its "
                  "ADE@1 / FDE@1 (shown first; in brackets the best of 20 draws from the "
                  "Gaussian spread fitted to its training residuals, which its "
                  "log-likelihood, KDE NLL and coverage use). It and the Kalman filter place "
                  "step k at k times the training data's median time step, since the targets' "
                  "times are not given."]
    if undefined:
        lines += ["", f"*n/a* ({', '.join(undefined)}): a sample-based metric is not finite "
                  "for this run (some sampled paths were not finite numbers), so it is not "
                  "shown."]
    lines.append("")
    return lines


def _calibration_table(runs: dict) -> list[str]:
    """SBC and TARP of each run with them (``evaluate``'s ``sbc`` and ``tarp``), the seed
    with the worst SBC p-value: its p-value and verdict, TARP's largest deviation and
    verdict."""
    lines = []
    for run in runs.values():
        scored = [s for s in _seed_scores(run) if s.sbc is not None and s.tarp is not None]
        if not scored:
            continue
        worst = min(scored, key=lambda s: s.sbc.worst_p)
        direction = f" ({worst.sbc.direction})" if worst.sbc.direction else ""
        lines.append(f"| {run['label']} | {len(scored)} | {worst.sbc.worst_p:.3g} (dim "
                     f"{worst.sbc.worst_dim} of {len(worst.sbc.dimensions)}) | "
                     f"{worst.sbc.verdict}{direction} | {worst.tarp.max_deviation:.3f} | "
                     f"{worst.tarp.verdict} |")
    if not lines:
        return []
    return ["## Calibration: SBC and TARP", "",
            "From each model's sampled held-out pairs: the worst SBC p-value over the target's "
            "dimensions (rank of the truth among the draws; chi-square and KS, level 0.01 "
            "Bonferroni over the dimensions) and TARP's largest |expected coverage - alpha|, "
            "of the seed with the worst SBC p-value (see docs/tasks.md#metrics; "
            "`flowbelief plot-calibration RUN` draws them).", "",
            "| model | seeds | SBC worst p | SBC verdict | TARP max deviation | TARP verdict |",
            "|---|---|---|---|---|---|", *lines, ""]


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


def _reused(reused: dict, what: str) -> dict[str, list]:
    """``{run: [seeds]}`` that an earlier invocation had ``what`` ("trained", "scored")."""
    found = {name: [seed for seed, done in seeds.items() if done.get(what)]
             for name, seeds in reused.items()}
    return {name: seeds for name, seeds in found.items() if seeds}


def _reuse_statement(reused: dict | None) -> str:
    """What this invocation reused from an earlier one, naming the runs; "" where the
    metrics do not say (written before they recorded it).

    ``reused``: ``{run: {seed: {"trained": bool, "scored": bool}}}``, what an earlier
    invocation had finished (``metrics["reused"]``)."""
    if not reused:
        return ""
    trained = _reused(reused, "trained")
    total = sum(len(seeds) for seeds in reused.values())
    count = sum(len(seeds) for seeds in trained.values())
    if not count:
        return "; every run was trained and scored by this invocation"
    which = f"all {total}" if count == total else f"{count} of the {total}"
    names = ", ".join(f"`{name}` ({_seed_list(seeds)})" for name, seeds in trained.items())
    text = (f"; {which} trained runs (one per run and seed) were finished by an earlier "
            f"invocation in this directory and reused, not retrained: {names}")
    scored = _reused(reused, "scored")
    rescored = [f"`{name}` ({_seed_list(missing)})" for name, seeds in trained.items()
                if (missing := [s for s in seeds if s not in scored.get(name, [])])]
    if rescored:
        text += f" (scored again by this invocation: {', '.join(rescored)})"
    return text


def _jobs_statement(jobs: dict | None) -> str:
    """How ``reproduce --jobs`` ran its runs (``metrics["jobs"]``); "" without it."""
    if not jobs:
        return ""
    shards = jobs.get("shards", [])
    threads = jobs.get("threads")
    each = f" with {threads} thread{'s' * (threads != 1)} each" if threads else ""
    return (f", {len(shards)} of its runs (one per seed) each in its own shard process, "
            f"{jobs['jobs']} at a time{each} (`--jobs {jobs['jobs']}`; how long each took is "
            "in logs/jobs.json), then collecting them")


def _invocation(seeds: dict | None) -> str:
    """What this invocation did for a run (``seeds``: its entry of ``metrics["reused"]``):
    trained it, or reused an earlier invocation's."""
    if not seeds:
        return "n/a"

    def one(done: dict) -> str:
        if not done.get("trained"):
            return "trained and scored"
        return "reused" if done.get("scored") else "reused, scored again"

    states = {seed: one(done) for seed, done in seeds.items()}
    if len(set(states.values())) == 1:
        return next(iter(states.values()))
    return "; ".join(f"seed {seed}: {state}" for seed, state in states.items())


def format_duration(seconds: float) -> str:
    """``42 s``, ``7.5 min``, ``3.6 h``."""
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _compute_statement(runs: dict) -> str:
    """The compute behind the runs, whichever invocation (or shard) did it: training and
    scoring summed over every run and seed, and the longest single training."""
    train, score, cpu = [], [], []
    for run in runs.values():
        for seed in _seed_scores(run):
            training = seed.training or {}
            train.append(training.get("train_time_s") or 0.0)
            score.append(seed.evaluation_time_s or 0.0)
            if training.get("train_time_s"):
                cpu.append(training.get("train_cpu_time_s"))
    if not any(train) and not any(score):
        return ""
    cpu_time = (f" ({format_duration(sum(cpu))} of CPU time: core-seconds, without waits "
                "for a core)" if cpu and None not in cpu else "")
    return (f" Over all {len(train)} runs (one per seed), whichever invocation or shard ran "
            f"them: {format_duration(sum(train))} of training{cpu_time} and "
            f"{format_duration(sum(score))} of scoring, the longest training "
            f"{format_duration(max(train))} (each run on the threads it had; shards run side "
            "by side).")


def render_report(metrics: dict) -> str:
    """The Markdown report of a ``reproduce`` directory's ``metrics``."""
    runs = metrics["runs"]
    env = metrics["environment"]
    figures = metrics.get("figures", {})
    reused = metrics.get("reused") or {}
    lines = [f"# flowbelief reproduction report: profile `{metrics['profile']}`", "",
             f"{metrics['description']}.", "",
             f"This invocation took {metrics['elapsed_s']:.0f} s on {env['cpus']} CPUs "
             f"({env['processor']}, {env['platform']}, torch threads {env['torch_threads']})"
             f"{_jobs_statement(metrics.get('jobs'))}"
             f"{_reuse_statement(metrics.get('reused'))}.{_compute_statement(runs)} Every "
             "score is on held-out trajectories (a test split by trajectory that no model saw "
             "in training).", ""]
    if metrics["profile"] != "full":
        lines += [f"> These are **{metrics['profile']}** settings (fewer trajectories and "
                  "iterations than the paper; see the datasets and configurations below), "
                  "not the paper's. `flowbelief reproduce --full` uses the paper's.", ""]
    lines += _table_one(runs) + _table_two(runs) + _ceiling_statement(runs) + _variants(runs)
    lines += _ablation_table(metrics)
    lines += _trajectory_table(runs)
    lines += _calibration_table(runs)
    captions = {
        "datasets": "Fig. 2: the datasets (points coloured by time, nominal trajectories).",
        "hpd_t13": "Fig. 3: true highest-density regions at t = 13 s with the held-out data.",
        "history_hpd": "Fig. 4: the history models' beliefs for one left-branching held-out "
                       "trajectory.",
        "loss_curves": "Fig. 5: training loss curves.",
        "calibration": "Calibration: observed HPD coverage against the nominal level.",
        "belief_gif": "The best history model's belief along the trajectory (animated).",
        "trajectories": "Joint beliefs over the next kept points: for held-out histories, "
                        "sampled future paths of the flow coloured by their joint "
                        "log-density, the constant-velocity Kalman filter's mean path and "
                        "the true future path.",
    }
    lines += ["## Figures", ""]
    for key, caption in captions.items():
        if key in figures:
            lines += [f"{caption}", "", f"![{key}]({figures[key]})", ""]
    lines += ["## How this was made", "", "```", metrics.get("command", ""), "```", "",
              "Datasets:", ""]
    for name, spec in metrics["datasets"].items():
        lines.append(f"- `{name}`: " + ", ".join(f"{k} = {v}" for k, v in spec.items()))
    lines += ["", "Runs (configuration overrides of the defaults, as `config.toml` keys, and "
              "a run's own scoring settings as `evaluation` keys; each run directory holds "
              "its full resolved `config.toml`):", "",
              "| run | model | seeds | training per seed | this invocation | "
              "configuration overrides |", "|---|---|---|---|---|---|"]
    for name, run in runs.items():
        seeds = ", ".join(str(s) for s in run["summary"]["seeds"])
        # a run's own scoring settings (more coverage contexts, say) are overrides too
        overrides = {**run["config"], **({"evaluation": run["evaluation"]}
                                         if run.get("evaluation") else {})}
        lines.append(f"| `{name}` | {run['label']} | {seeds} | {_training_times(run)} | "
                     f"{_invocation(reused.get(name))} | {_settings(overrides)} |")
    lines += ["", f"Evaluation settings: {_settings(metrics['evaluation'])}", "",
              "Package versions: "
              + ", ".join(f"{k} {v}" for k, v in env["packages"].items())
              + f"; Python {env['python']}.", ""]
    return "\n".join(lines)


def write_report(metrics: dict, path: Path) -> Path:
    """Write ``render_report(metrics)`` to ``path``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(render_report(metrics))
    return path
