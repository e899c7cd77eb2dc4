"""``flowbelief reproduce``: the paper's tables and figures from nothing, held-out, with
error bars, in one resumable command.

Steps: simulate the datasets (split by trajectory into train / validation / test), train
every run of the profile for each of its seeds, score each on the held-out test split,
draw the figures, write ``report.md`` and ``metrics.json``. Finished steps are skipped on
a re-run (datasets, runs and evaluations each mark their completion by an atomically
written file); ``force`` redoes everything. ``metrics.json`` is written last and removed
when a re-run starts, so an output directory holding it is always a finished one, whatever
moment an earlier run was killed at.
"""

from __future__ import annotations

__all__ = ["read_results", "reproduce", "reproduce_shard", "shard_status", "summarize"]

import dataclasses
import os
import platform
import shutil
import statistics
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np
import torch

from flowbelief.config import ConfigError, RunConfig, load_config, merge
from flowbelief.data import hdf5 as datasets
from flowbelief.data.seal import fingerprint
from flowbelief.errors import RunError
from flowbelief.evaluation.scores import Scores, ScoresError, as_scores, summary_keys
from flowbelief.experiments.profiles import Profile, RunSpec, load_profile
from flowbelief.experiments.report import write_report
from flowbelief.files import read_json, write_json
from flowbelief.locks import InUse, exclusive, holder
from flowbelief.manifest import ManifestError, check_manifest, manifest_entries
from flowbelief.runs.pipeline import evaluate_run, paired_gap, train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


DATASET_WAIT_S = 5.0  # how often a process polls a dataset that another one is simulating


def _simulate_once(spec: dict, path: Path, force: bool) -> None:
    """Simulate one dataset into ``path`` unless it exists, holding its lock: a process
    that finds another one simulating it (a shard beside it) waits for that one's file."""
    while True:
        try:
            with exclusive(path, what=f"dataset {path}"):
                if path.exists() and not force:
                    _say(f"[data] {path} exists, kept")
                    return
                options = {k: v for k, v in spec.items()
                           if k not in ("scenario", "trajectories", "seed")}
                config = VehicleConfig.for_scenario(spec["scenario"], **options)
                start = time.perf_counter()
                dataset = simulate(config, int(spec["trajectories"]),
                                   seed=int(spec.get("seed", 0)))
                datasets.save(dataset, path)
                _say(f"[data] {path}: {dataset.summary()} "
                     f"({time.perf_counter() - start:.1f} s)")
                return
        except InUse:
            _say(f"[data] {path} is being simulated by another process; waiting for it")
            time.sleep(DATASET_WAIT_S)
            force = False  # the other process writes it now


def make_datasets(profile: Profile, out: Path, force: bool = False,
                  only: set[str] | None = None) -> dict[str, Path]:
    """Simulate each dataset of the profile once (skipped when its file exists; ``only``:
    just these)."""
    paths = {}
    for name, spec in profile.datasets.items():
        if only is not None and name not in only:
            continue
        path = out / "data" / f"{name}.h5"
        paths[name] = path
        _simulate_once(spec, path, force)
    return paths


def run_dir(out: Path, spec: RunSpec, seed: int) -> Path:
    return out / "runs" / spec.name / f"seed{seed}"


def run_config(profile: Profile, spec: RunSpec, seed: int, data_path: Path) -> RunConfig:
    """The resolved configuration of one (run, seed)."""
    config = spec.run_config(str(data_path), seed, profile.defaults)
    if config.model.kind == "pf" and "pf_particles" in profile.evaluation:
        particles = {"model": {"options": {"particles": int(profile.evaluation["pf_particles"])}}}
        config = RunConfig.from_dict(merge(config.to_dict(), particles))
    return config


def check_finished_runs(profile: Profile, specs: list[RunSpec], out: Path) -> None:
    """Refuse to reuse a finished run whose configuration is not the profile's (the profile
    changed since): its scores would be reported under the new settings.

    The data path is not compared: it always lies in ``out``, which may have been moved.
    """
    for spec in specs:
        for seed in spec.seeds:
            directory = run_dir(out, spec, seed)
            if not (directory / "metrics.json").exists():
                continue
            saved = load_config(directory / "config.toml")
            config = run_config(profile, spec, seed, Path(saved.data.path))
            if not config.task.target:  # "the dataset's default": the run saved what it was
                config = dataclasses.replace(config, task=dataclasses.replace(
                    config.task, target=saved.task.target))
            if saved != config:
                raise RunError(f"{directory}: a finished run with another configuration is "
                               "there (the profile changed?); use another --out, or --force "
                               "to redo everything")


def train_and_score(profile: Profile, spec: RunSpec, seed: int, data_path: Path, out: Path,
                    progress: bool, done: dict | None = None) -> Scores:
    """Train one (run, seed) unless finished, then score it unless already scored.

    ``done``, when given, is filled with what an earlier invocation had finished:
    ``{"trained": bool, "scored": bool}`` (for the report)."""
    directory = run_dir(out, spec, seed)
    # one writer per run: shards beside each other, or a collecting reproduce beside a shard
    with exclusive(directory, what=f"run {spec.name} seed {seed} ({directory})"):
        return _train_and_score(profile, spec, seed, data_path, directory, progress, done)


def _train_and_score(profile: Profile, spec: RunSpec, seed: int, data_path: Path,
                     directory: Path, progress: bool, done: dict | None) -> Scores:
    trained = (directory / "metrics.json").exists()
    if done is not None:
        done.update(trained=trained, scored=False)
    if not trained:  # finished runs: see check_finished_runs
        interrupted = (directory / "config.toml").exists()
        _say(f"[train] {spec.name} seed {seed}" + (" (resuming)" if interrupted else ""))
        train_run(run_config(profile, spec, seed, data_path), directory, resume=interrupted,
                  progress=progress)
    evaluation, pairs = directory / "evaluation.json", directory / "pairs.npz"
    options = evaluation_options(profile, spec, seed)
    model = directory / "model.pt"
    model_fingerprint = fingerprint(model)
    saved = _reusable(evaluation) if pairs.exists() else None
    if saved is not None:
        if saved.model_fingerprint is not None:  # scores of this very model file
            same_model = saved.model_fingerprint == model_fingerprint
        else:  # written before evaluations named their model: scored after it was saved
            same_model = evaluation.stat().st_mtime >= model.stat().st_mtime
        # only the scores reproduce would compute now: this data file, its test split,
        # these settings (not, say, a manual 'evaluate --data other.h5')
        run = saved.run
        if same_model and run is not None and _settings(saved) == options and \
                run.split == "test" and run.data_fingerprint == fingerprint(data_path):
            if done is not None:
                done["scored"] = True
            return saved
    _say(f"[evaluate] {spec.name} seed {seed}")
    start = time.perf_counter()
    result = as_scores(evaluate_run(directory, write=False, pairs_file=pairs, **options))
    # model_fingerprint names the model scored: a run copied from another machine (new
    # timestamps) keeps its scores, a retrained one does not
    result = dataclasses.replace(
        result, evaluation_time_s=round(time.perf_counter() - start, 2),
        model_fingerprint=model_fingerprint, training=read_json(directory / "metrics.json"))
    write_json(result.to_dict(), evaluation)
    return result


def _reusable(path: Path) -> Scores | None:
    """The scores in ``path`` where it holds a score dict (None where it is missing, or not
    one this version reads: scored again).

    Raises:
        ValueError: the file is corrupted (its checksum).
    """
    if not path.exists():
        return None
    try:
        return Scores.from_dict(read_json(path))
    except ScoresError:
        return None


def _settings(scores: Scores) -> dict | None:
    """The evaluation settings ``scores`` were made with (None where they do not say)."""
    run = scores.run
    return None if run is None or run.settings is None else run.settings.to_dict()


def evaluation_options(profile: Profile, spec: RunSpec, seed: int) -> dict:
    """The ``evaluate_run`` options the profile scores ``spec``'s seed with (its
    ``[evaluation]`` and the run's own); an evaluation made with others is scored again."""
    settings = {**profile.evaluation, **spec.evaluation}
    return {"seed": seed, "kl_draws": int(settings.get("kl_draws", 10)),
            "coverage_contexts": int(settings.get("coverage_contexts", 1000)),
            "coverage_samples": int(settings.get("coverage_samples", 500)),
            "max_pairs": settings.get("max_test_pairs"), "subset_seed": 0}


def summarize(results: dict[int, Scores]) -> dict:
    """Mean and spread (sample std) over seeds of the headline metrics, the first seed's
    standard errors and counts, the coverage per level averaged over seeds (which metrics
    are which: the ``seeds`` metadata of the ``Scores`` fields, ``scores.summary_keys``)."""
    summary: dict = {"seeds": sorted(results)}
    flat = {seed: scores.to_dict() for seed, scores in results.items()}
    keys = summary_keys()
    for key in keys["mean"]:
        values = [r[key] for r in flat.values() if key in r]
        if values:
            summary[key] = float(np.mean(values))
            summary[f"{key}_seed_std"] = float(np.std(values, ddof=1)) if len(values) > 1 \
                else None
    first = flat[min(flat)]
    for key in keys["first"]:
        if key in first:
            summary[key] = first[key]
    for key in keys["levels"]:  # final_coverage: the trajectory task's
        if key in first:
            summary[key] = {level: float(np.mean([r[key][level] for r in flat.values()]))
                            for level in first[key]}
    summary["train_time_s"] = float(np.mean([(r.training or {}).get("train_time_s", 0.0)
                                             for r in results.values()]))
    return summary


def paired_gaps(profile: Profile, specs: list[RunSpec], runs: dict, out: Path) -> None:
    """Add to each run's summary its paired gap to its reference run (``against``, else its
    table's ceiling: the particle filter): ``gap_to_ceiling`` (the reference minus the run,
    mean over seeds, nats) with ``gap_to_ceiling_se`` (first seed, clustered by trajectory),
    ``gap_to_ceiling_n``, and each seed's ``gap_to_ceiling_seeds`` /
    ``gap_to_ceiling_se_seeds`` (``{seed: nats}``)."""
    chosen = {spec.name for spec in specs}
    for spec in specs:
        reference = profile.reference(spec)
        if reference is None or reference.name not in chosen:
            continue
        pairs = run_dir(out, reference, reference.seeds[0]) / "pairs.npz"
        gaps = {seed: paired_gap(pairs, run_dir(out, spec, seed) / "pairs.npz")
                for seed in spec.seeds}
        first = gaps[spec.seeds[0]]
        summary = runs[spec.name]["summary"]
        summary["gap_to_ceiling"] = float(np.mean([g["difference"] for g in gaps.values()]))
        summary["gap_to_ceiling_se"] = first["difference_se"]
        summary["gap_to_ceiling_n"] = first["n"]
        summary["gap_to_ceiling_seeds"] = {str(s): g["difference"] for s, g in gaps.items()}
        summary["gap_to_ceiling_se_seeds"] = {str(s): g["difference_se"]
                                              for s, g in gaps.items()}
        runs[spec.name]["against"] = reference.name


def environment() -> dict:
    """Package versions and the machine, for the report."""
    versions = {}
    for name in ("flowbelief", "torch", "zuko", "filterpy", "numpy", "scipy", "h5py",
                 "matplotlib"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {"python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "packages": versions}


def parse_shard(text: str, runs: int) -> tuple[int, int]:
    """``"I/N"`` (1 <= I <= N <= runs) as ``(I, N)``.

    Raises:
        ConfigError: not of that form, or more shards than there are runs.
    """
    index, sep, count = str(text).partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        i = n = 0
    if not sep or not 1 <= i <= n:
        raise ConfigError(f"--shard takes I/N with 1 <= I <= N (e.g. 2/4), got {text!r}")
    if n > runs:
        raise ConfigError(f"--shard {text}: the profile has {runs} runs (one per seed), so "
                          f"N must be at most {runs}")
    return i, n


def run_items(specs: list[RunSpec]) -> list[tuple[RunSpec, int]]:
    """Every (run, seed) pair of ``specs``, in profile order (what shards divide)."""
    return [(spec, seed) for spec in specs for seed in spec.seeds]


def _last_logged(directory: Path) -> dict[str, float]:
    """The last row of a run's ``loss.csv`` (``iteration``, and ``it_per_s``, the recent
    training speed, where logged); ``{}`` when there is none."""
    try:
        lines = (directory / "loss.csv").read_text().strip().splitlines()
        if len(lines) < 2:
            return {}
        header, last = lines[0].split(","), lines[-1].split(",")
        row = {key: float(value) for key, value in zip(header, last, strict=False)
               if key in ("iteration", "it_per_s") and value}
        return row if "iteration" in row else {}
    except (OSError, ValueError, IndexError):
        return {}


def _scores(profile: Profile, spec: RunSpec, seed: int, out: Path) -> dict:
    """A scored item's headline for ``--status``: its held-out log-likelihood
    (standardized, with SE), the temporal task's KL at 13 s, and its paired gap to its
    reference (the reference minus this run, nats) once that one is scored too."""
    directory = run_dir(out, spec, seed)
    try:
        evaluation = _reusable(directory / "evaluation.json")
    except (OSError, ValueError):
        return {}
    if evaluation is None:
        return {}
    row = {"log_likelihood_std": evaluation.log_likelihood_std.mean,
           "log_likelihood_std_se": evaluation.log_likelihood_std.se}
    if evaluation.temporal is not None:
        row["kl_t13_mean"] = evaluation.temporal.kl_t13.mean
    if _settings(evaluation) != evaluation_options(profile, spec, seed):
        row["other_settings"] = True  # the profile's scoring changed: it is scored again
    reference = profile.reference(spec)
    if reference is not None:
        theirs = run_dir(out, reference, reference.seeds[0]) / "pairs.npz"
        mine = directory / "pairs.npz"
        if theirs.exists() and mine.exists():
            try:
                gap = paired_gap(theirs, mine)
            except (OSError, ValueError, KeyError, RunError):
                return row  # a pairs file being rewritten: the next --status shows it
            row["gap"] = {"against": reference.name, "nats": gap["difference"],
                          "se": gap["difference_se"]}
    return row


def shard_status(profile_name: str | Path, out: str | Path) -> list[dict]:
    """Where each (run, seed) item of the profile stands in ``out``, in shard order (item
    ``k`` is shard ``k/N`` with ``N`` items): ``{"item", "run", "seed", "state"}`` with
    state ``scored``, ``trained`` (not yet scored), ``training`` (started, with
    ``iteration`` / ``iterations`` from its log and ``it_per_s`` its recent speed) or
    ``not started``; ``train_time_s`` once trained,
    ``process`` while a live process holds the run; scored items add their scores (see
    ``_scores``: ``log_likelihood_std``, ``gap`` ..., and ``other_settings`` where the
    scores were made with evaluation settings other than the profile's now, so that its
    shard or the collecting run scores it again). Items still to train add
    ``training_left_s``, an estimate of the training time left (see ``_training_left``).
    Reads only; locks nothing."""
    profile = load_profile(profile_name)
    out = Path(out)
    rows = []
    for item, (spec, seed) in enumerate(run_items(list(profile.runs)), 1):
        directory = run_dir(out, spec, seed)
        row: dict = {"item": item, "run": spec.name, "seed": seed}
        pid = holder(directory)
        if (directory / "metrics.json").exists():
            row["state"] = ("scored" if (directory / "evaluation.json").exists()
                            else "trained")
            try:
                row["train_time_s"] = read_json(directory / "metrics.json").get(
                    "train_time_s")
            except (OSError, ValueError):
                pass
            if row["state"] == "scored":
                row.update(_scores(profile, spec, seed, out))
        elif (directory / "config.toml").exists():
            config = spec.run_config("status.h5", seed, profile.defaults)
            last = _last_logged(directory)
            row.update(state="training", iteration=int(last.get("iteration", 0)),
                       iterations=config.train.iterations)
            if last.get("it_per_s"):
                row["it_per_s"] = last["it_per_s"]
        else:
            row["state"] = "not started"
        if pid is not None:
            row["process"] = pid
        rows.append(row)
    _training_left(rows)
    return rows


def _training_left(rows: list[dict]) -> None:
    """Add ``training_left_s`` to the ``shard_status`` rows still to train: a started run
    at its last logged speed, else (and for runs not started) the mean training time of
    the same run's trained seeds, scaled by the share of iterations left; rows with
    neither get none. ``estimated_from`` says which (``"speed"`` or ``"seeds"``)."""
    took: dict[str, list[float]] = {}
    for row in rows:
        if row["state"] in ("scored", "trained") and row.get("train_time_s"):
            took.setdefault(row["run"], []).append(float(row["train_time_s"]))
    for row in rows:
        if row["state"] not in ("training", "not started"):
            continue
        share = 1.0
        if row["state"] == "training":
            done = min(row["iteration"], row["iterations"])
            if row.get("it_per_s"):
                row.update(training_left_s=(row["iterations"] - done) / row["it_per_s"],
                           estimated_from="speed")
                continue
            share = 1.0 - done / row["iterations"]
        if row["run"] in took:
            row.update(training_left_s=share * statistics.mean(took[row["run"]]),
                       estimated_from="seeds")


def reproduce_shard(profile_name: str | Path, out: str | Path, shard: str,
                    progress: bool = True) -> dict:
    """Train and score shard ``"I/N"`` of the profile's runs into ``out`` (no figures, no
    report). Every run is independent and resumable, so shards can run at once, in
    processes or on machines that share ``out`` (or whose ``out/runs`` are copied
    together); ``reproduce`` on the same ``out`` afterwards reuses them all and writes the
    figures and the report.

    Two processes never write one run: a run that another process is writing is skipped
    (listed in ``busy``), not waited for.

    Returns:
        ``{"shard", "runs": ["RUN/seedS" it trained or scored], "busy": ["RUN/seedS"
        another process held], "elapsed_s"}``.
    """
    profile = load_profile(profile_name)
    out = Path(out)
    every = run_items(list(profile.runs))
    i, n = parse_shard(shard, len(every))
    items = every[i - 1::n]  # every N-th, from the I-th
    check_finished_runs(profile, list(profile.runs), out)
    start = time.perf_counter()
    paths = make_datasets(profile, out, only={spec.dataset for spec, _ in items})
    done, busy = [], []
    for number, (spec, seed) in enumerate(items, 1):
        _say(f"== shard {i}/{n}, run {number}/{len(items)}: {spec.label} seed {seed}")
        name = f"{spec.name}/seed{seed}"
        try:
            train_and_score(profile, spec, seed, paths[spec.dataset], out, progress)
        except InUse as error:  # another process (a shard run twice?) is on it: leave it
            _say(f"[skip] {error}; left to it")
            busy.append(name)
            continue
        done.append(name)
    return {"shard": f"{i}/{n}", "runs": done, "busy": busy,
            "elapsed_s": round(time.perf_counter() - start, 1)}


def read_results(out: str | Path) -> dict:
    """A finished ``reproduce`` directory's ``metrics.json``, its report and figures checked
    against the manifest in it (``manifest``: their SHA-256 when it was written).

    Raises:
        ValueError: ``metrics.json`` is missing, corrupted, or a file it lists is missing or
            differs (a later invocation killed half-way, or a file changed since).
    """
    out = Path(out)
    metrics = read_json(out / "metrics.json")
    if "manifest" not in metrics:
        raise ManifestError(f"{out / 'metrics.json'}: has no manifest of its files (written "
                            "by an older version): run reproduce again to collect it")
    check_manifest(out, metrics["manifest"], what=f"the reproduce run in {out}")
    return metrics


def clear_outputs(out: Path) -> None:
    """Remove what ``reproduce`` wrote in ``out`` (the report and metrics first, then the
    data, runs, figures and shard logs), for ``--force``."""
    if not out.exists():
        return
    for name in ("metrics.json", "report.md"):  # the completion marker first
        (out / name).unlink(missing_ok=True)
    for sub in ("data", "runs", "figures", "logs"):
        shutil.rmtree(out / sub, ignore_errors=True)


def reproduce(profile_name: str | Path, out: str | Path, force: bool = False,
              progress: bool = True, only: Callable[[RunSpec], bool] | None = None,
              jobs: dict | None = None) -> dict:
    """Run the whole experiment of ``profile_name`` into ``out``; return ``metrics.json``.

    Args:
        profile_name: ``quick``, ``full``, ``tiny`` or a TOML path.
        out: the output directory (datasets, runs, figures, report).
        force: redo everything (the output directory's data, runs and figures are removed).
        progress: show progress bars.
        only: restrict to the runs it accepts (for debugging).
        jobs: where this invocation ran its runs in shard processes first (``reproduce
            --jobs``): ``{"jobs", "threads", "elapsed_s", "shards": run_jobs's records}``;
            the report counts those runs as this invocation's, and its time too.
    """
    profile = load_profile(profile_name)
    out = Path(out)
    if force:
        clear_outputs(out)
    specs = [s for s in profile.runs if only is None or only(s)]
    check_finished_runs(profile, specs, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").unlink(missing_ok=True)  # the completion marker, written last
    start = time.perf_counter()
    paths = make_datasets(profile, out)
    runs = {}
    reused = {}  # {run: {seed: {"trained", "scored"}}}: what an earlier invocation had done
    for number, spec in enumerate(specs, 1):
        _say(f"== run {number}/{len(specs)}: {spec.label}")
        results, done = {}, {}
        for seed in spec.seeds:
            done[str(seed)] = {}
            results[seed] = train_and_score(profile, spec, seed, paths[spec.dataset], out,
                                            progress, done=done[str(seed)])
        runs[spec.name] = {"label": spec.label, "table": spec.table,
                           "published": spec.published, "ceiling": spec.ceiling,
                           "best": spec.best, "variant": spec.variant,
                           "dataset": spec.dataset, "config": spec.config,
                           "evaluation": spec.evaluation, "summary": summarize(results),
                           "seeds": {str(k): v.to_dict() for k, v in results.items()}}
        reused[spec.name] = done
    for shard in (jobs or {}).get("shards", []):  # this invocation's, in shard processes
        if shard["returncode"] == 0 and str(shard["seed"]) in reused.get(shard["run"], {}):
            reused[shard["run"]][str(shard["seed"])] = {
                "trained": shard["before"] in ("trained", "scored"), "scored": False}
    paired_gaps(profile, specs, runs, out)
    compute_time = time.perf_counter() - start
    # matplotlib, only when the figures are drawn
    from flowbelief.experiments.figures import draw_figures

    _say("[figures] drawing")
    figures = draw_figures(profile, out, runs, paths)
    metrics = {"profile": profile.name, "description": profile.description,
               "command": " ".join(["flowbelief", *sys.argv[1:]]) if sys.argv else "",
               "environment": environment(), "datasets": profile.datasets,
               "evaluation": profile.evaluation, "runs": runs, "reused": reused,
               "ablation": {"title": profile.ablation_title,
                            "steps": [{"run": s.run, "change": s.change}
                                      for s in profile.ablation if s.run in runs]},
               "figures": figures,
               "elapsed_s": round(time.perf_counter() - start +
                                  (jobs or {}).get("elapsed_s", 0.0), 1),
               "compute_elapsed_s": round(compute_time, 1)}
    if jobs:
        metrics["jobs"] = jobs
    write_report(metrics, out / "report.md")
    metrics["manifest"] = manifest_entries(out, ["report.md", *figures.values()])
    write_json(metrics, out / "metrics.json")  # the completion marker, with the manifest
    _say(f"[report] {out / 'report.md'} ({metrics['elapsed_s']:.0f} s)")
    return metrics
