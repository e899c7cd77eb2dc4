"""The pedestrian benchmark's protocol on the ETH/UCY release: leave-one-scene-out, 8
observed steps (3.2 s), 12 predicted (4.8 s), every window of 20 consecutive steps of a
pedestrian a case; models trained on the scene's train files, selected on its val files
(the best validation log-likelihood), scored on its test files.

``run_benchmark(root, out)`` does it for every scene the release has (or ``scenes``): it
writes the splits to ``OUT/data/SCENE-SPLIT.h5``, trains ``flow`` (the ``trajectory-best``
preset), fits ``cv`` (constant velocity) and ``cv-kalman`` into ``OUT/runs/SCENE/MODEL``,
scores each on every test case, and writes ``OUT/report.md`` and, last, ``OUT/metrics.json``
(``{scene: {model: {"min_ade_20", "min_fde_20", "ade_1", "fde_1", "nll", ...}}}``, with
an ``"average"`` entry over the scenes, and a ``"manifest"``: the SHA-256 of every file the
result consists of).

A rerun reuses what is still what it would make now, so an interrupted benchmark continues
where it stopped, and redoes the rest, one line saying what and why:

* imported data (``OUT/data/SCENE-import.json``: keyed by the SHA-256 of every release
  file of the scene, the reader and its version, and the written files' SHA-256);
* trained runs (keyed by their full settings and the fingerprints of their train and val
  files; an interrupted run is resumed when they match);
* evaluations (keyed by the evaluation settings, the model file's and the test file's
  fingerprints).

The previous ``metrics.json`` is checked against its manifest (a file changed since is
named) and removed before anything is redone: the directory is finished when it exists.

Constant velocity is deterministic, as the field's: its ``min_ade_20`` and ``min_fde_20``
are its ADE and FDE (twenty identical draws); its NLL uses the Gaussian spread fitted on the
training residuals (``flowbelief.filters.constant_velocity``).
"""

from __future__ import annotations

__all__ = ["MODELS", "TASK", "run_benchmark"]

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from flowbelief import __version__
from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig, load_config
from flowbelief.data import eth_ucy, hdf5
from flowbelief.data.seal import fingerprint
from flowbelief.data.tasks import TaskConfig
from flowbelief.evaluation.scores import Scores, ScoresError, as_scores
from flowbelief.files import atomic_path, read_json, write_json
from flowbelief.manifest import changed_files, file_sha256, manifest_entries
from flowbelief.presets import preset
from flowbelief.runs import binding
from flowbelief.runs.pipeline import differences, evaluate_run, train_run
from flowbelief.schema import ConfigError

TASK = TaskConfig(kind="trajectory", steps=12, window=8, min_history=8, target=("px", "py"))
MODELS = ("flow", "cv", "cv-kalman")
KEYS = ("min_ade_20", "min_fde_20", "ade_1", "fde_1", "nll", "nll_per_step", "kde_nll",
        "energy_score", "coverage_0.95", "final_coverage_0.95", "n")


def _config(model: str, files: dict[str, Path], iterations: int | None, seed: int
            ) -> RunConfig:
    data = DataConfig(path=str(files["train"]), val_path=str(files["val"]),
                      test_path=str(files["test"]))
    if model == "flow":
        values = preset("trajectory-best")
        config = RunConfig.from_dict(values)
        train = dataclasses.replace(config.train, seed=seed,
                                    iterations=iterations or config.train.iterations)
        return dataclasses.replace(config, data=data, task=TASK, train=train)
    return RunConfig(data=data, task=TASK, model=ModelSpec(kind=model),
                     train=TrainConfig(seed=seed))


def _figures(scores: Scores, model: str) -> dict:
    """The protocol's figures of one run's evaluation (of the trajectory task)."""
    forecast, path = scores.forecast, scores.trajectory
    if forecast is None or path is None:
        raise ScoresError("scores: not of the trajectory task (no forecasting metrics or no "
                          "displacements)")
    out = {
        "min_ade_20": forecast.min_ade_20.mean, "min_fde_20": forecast.min_fde_20.mean,
        "ade_1": path.ade_1.mean, "fde_1": path.fde_1.mean,
        "nll": -scores.log_likelihood.mean, "nll_per_step": -path.log_likelihood_per_step,
        "kde_nll": path.kde_nll.mean, "energy_score": forecast.energy_score.mean,
        "coverage_0.95": scores.coverage.p95,
        "final_coverage_0.95": path.final_coverage.p95, "n": scores.n,
        "min_ade_20_se": forecast.min_ade_20.se, "min_fde_20_se": forecast.min_fde_20.se,
        "nll_se": scores.log_likelihood.se,
    }
    if model == "cv":  # deterministic: best of 20 identical forecasts is the forecast
        out["min_ade_20_sampled"], out["min_fde_20_sampled"] = out["min_ade_20"], \
            out["min_fde_20"]
        out["min_ade_20"], out["min_fde_20"] = out["ade_1"], out["fde_1"]
        out.pop("min_ade_20_se")
        out.pop("min_fde_20_se")
    return out


def run_benchmark(root: str | Path, out: str | Path, scenes: Sequence[str] | None = None,
                  iterations: int | None = None, seed: int = 0, samples: int = 100,
                  echo: Callable[[str], None] = print, progress: bool = True) -> dict:
    """Train and score the models on every scene; returns what ``metrics.json`` holds.

    Args:
        root: the release's root (``ROOT/SCENE/{train,val,test}/*.txt``).
        out: where the data, runs, ``metrics.json`` and ``report.md`` go.
        scenes: the scenes to run (default: every one ``root`` has).
        iterations: the flow's training steps (default: the preset's).
        seed: the flow's seed.
        samples: samples per case for the sampled metrics (at least 20).
        echo: where the progress lines go.
        progress: show the flow's training progress bar.

    Raises:
        ConfigError: a scene the release lacks, or too few samples.
    """
    root, out = Path(root), Path(out)
    known = eth_ucy.available_scenes(root)
    chosen = list(scenes) if scenes else known
    missing = [s for s in chosen if s not in known]
    if missing or not chosen:
        raise ConfigError(f"{root}: no scene folder {missing or ''} (it has: "
                          f"{', '.join(known) or 'none'}; scenes are "
                          f"{', '.join(eth_ucy.SCENES)})")
    if samples < 20:
        raise ConfigError(f"samples must be at least 20 (best of 20), got {samples}")
    changed = _previous_result(out, echo)
    options = {"coverage_contexts": 10 ** 9, "coverage_samples": samples, "seed": seed}
    metrics: dict = {}
    for scene in chosen:
        files = _scene_files(root, scene, out / "data", echo, changed)
        metrics[scene] = {}
        for model in MODELS:
            run = out / "runs" / scene / model
            config = binding.absolute(_config(model, files, iterations, seed))
            started = time.perf_counter()
            _train(config, run, scene, model, echo, progress and model == "flow")
            trained = time.perf_counter() - started
            scores = _scores(run, files["test"], options, f"{scene}: {model}", echo)
            metrics[scene][model] = _figures(scores, model)
            echo(f"{scene}: {model}: minADE/minFDE@20 {metrics[scene][model]['min_ade_20']:.3f}"
                 f" / {metrics[scene][model]['min_fde_20']:.3f} m, NLL "
                 f"{metrics[scene][model]['nll_per_step']:.3f} nats per step "
                 f"({trained:.0f} s)")
    metrics["average"] = {model: {key: float(np.mean([metrics[s][model][key] for s in chosen]))
                                  for key in KEYS} for model in MODELS}
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report(metrics, chosen, iterations, seed, samples))
    # metrics.json last: the result, with its files' hashes
    manifest = manifest_entries(out, _result_files(out, chosen))
    write_json({"scenes": chosen, "protocol": _protocol(iterations, seed, samples),
                "manifest": manifest, **metrics}, out / "metrics.json")
    echo(f"wrote {out / 'report.md'} and {out / 'metrics.json'}")
    return metrics


def _result_files(out: Path, scenes: Sequence[str]) -> list[Path]:
    """The files a finished benchmark's result consists of (relative to ``out``)."""
    names = [Path("report.md")]
    for scene in scenes:
        names += [Path("data") / f"{scene}-{split}.h5" for split in eth_ucy.SPLITS]
        for model in MODELS:
            names += [Path("runs") / scene / model / name for name in
                      ("config.toml", "data.json", "model.pt", "metrics.json",
                       "evaluation.json")]
    return names


def _previous_result(out: Path, echo: Callable[[str], None]) -> set[str]:
    """Check an earlier run's ``metrics.json`` against its manifest, naming each file
    changed since, and remove it (the rerun decides what to reuse); the changed names."""
    path = out / "metrics.json"
    if not path.exists():
        return set()
    try:
        manifest = read_json(path).get("manifest", {})
    except ValueError as error:
        echo(f"{error}: its result is not reused as it stands")
        manifest = {}
    changed = changed_files(out, manifest)
    for name, now in changed.items():
        echo(f"{path}: {name} changed since it was written (now {now}, the manifest's "
             f"{manifest[name]})")
    path.unlink()  # the directory is unfinished until the rerun writes it again
    return changed


def _train(config: RunConfig, run: Path, scene: str, model: str,
           echo: Callable[[str], None], progress: bool) -> None:
    """Train ``run`` unless a finished run with ``config``'s settings on the same data is
    there (another one is retrained, an interrupted one with them resumed)."""
    if not (run / "config.toml").exists():
        echo(f"{scene}: training {model} ...")
        train_run(config, run, progress=progress)
        return
    finished = (run / "metrics.json").exists()
    stale = _stale_run(config, run, ignore_paths=finished)
    if stale is None:
        if not finished:
            echo(f"{scene}: {model}: resuming its interrupted training ...")
            train_run(config, run, resume=True, progress=progress)
        return
    echo(f"{scene}: {model}: retraining ({stale})")
    train_run(config, run, force=True, progress=progress)


def _stale_run(config: RunConfig, run: Path, ignore_paths: bool) -> str | None:
    """Why the run in ``run`` is not the one ``config`` makes now (None: it is): a setting,
    or its train or val file's fingerprint. With ``ignore_paths``, the data files' paths
    are not compared (a moved benchmark directory keeps its finished runs)."""
    saved = load_config(run / "config.toml")
    if ignore_paths:
        config = dataclasses.replace(config, data=dataclasses.replace(
            config.data, path=saved.data.path, val_path=saved.data.val_path,
            test_path=saved.data.test_path))
    if saved != config:
        return differences(saved, config)
    described = read_json(run / "data.json") if (run / "data.json").exists() else {}
    for key, path in (("fingerprint", config.data.path), ("val_fingerprint",
                                                         config.data.val_path)):
        if described.get(key) != fingerprint(Path(path)):
            return f"{Path(path).name} is not the file it was trained on"
    return None


def _scores(run: Path, test: Path, options: dict, what: str, echo: Callable[[str], None]
            ) -> Scores:
    """The run's evaluation on ``test``: ``evaluation.json`` where it scored this model
    file on this test file with ``options``, else scored again (and saved with its key)."""
    key = {"model_fingerprint": fingerprint(run / "model.pt"),
           "test_fingerprint": fingerprint(test)}
    path = run / "evaluation.json"
    if path.exists():
        saved = _saved_scores(path)
        stale = "it is not a score dict this version reads" if saved is None else \
            _stale_scores(saved, key, options)
        if stale is None:
            return saved
        echo(f"{what}: re-scoring ({stale})")
    scores = dataclasses.replace(as_scores(evaluate_run(run, write=False, **options)), **key)
    write_json(scores.to_dict(), path)
    return scores


def _saved_scores(path: Path) -> Scores | None:
    """The scores in ``path``; None where they are not a score dict this version reads.

    Raises:
        ValueError: the file is corrupted (its checksum).
    """
    try:
        return Scores.from_dict(read_json(path))
    except ScoresError:
        return None


def _stale_scores(saved: Scores, key: dict, options: dict) -> str | None:
    """Why the evaluation ``saved`` is not the one the benchmark makes now (None: it is)."""
    run = saved.run
    settings = run.settings.to_dict() if run is not None and run.settings is not None else {}
    differs = [f"{k} is {v!r}, the evaluation's {settings.get(k)!r}"
               for k, v in options.items() if settings.get(k) != v]
    if differs:
        return "; ".join(differs)
    split = None if run is None else run.split
    if split != "test":
        return f"it scored the {split} split"
    if saved.model_fingerprint is None or saved.test_fingerprint is None:
        return "it does not name the model and test file it scored"
    if saved.model_fingerprint != key["model_fingerprint"]:
        return "the model changed since it was scored"
    if saved.test_fingerprint != key["test_fingerprint"]:
        return "the test data changed since it was scored"
    return None


def _import_key(root: Path, scene: str) -> dict:
    """What the scene's imported files are made from: every release file's SHA-256 (the
    files ``eth_ucy.read_split`` reads) and the reader."""
    release = {}
    for split in eth_ucy.SPLITS:
        folder = root / scene / split
        for path in sorted(folder.glob("*.txt")) if folder.is_dir() else []:
            if path.is_file():
                release[f"{split}/{path.name}"] = file_sha256(path)
    return {"release": release, "reader": {"format": eth_ucy.FORMAT, "dt": eth_ucy.DT,
                                           "flowbelief": __version__}}


def _stale_import(record: Path, key: dict, files: dict[str, Path], changed: set[str]
                  ) -> str | None:
    """Why the imported files are not what the release makes now (None: they are)."""
    if not record.exists():
        return "no import record beside them (imported by an older flowbelief?)"
    saved = read_json(record)
    then, now = saved.get("release", {}), key["release"]
    differs = sorted(name for name in then.keys() | now.keys() if then.get(name) !=
                     now.get(name))
    if differs:
        return "release files changed since: " + ", ".join(differs)
    if saved.get("reader") != key["reader"]:
        return f"imported by another reader ({saved.get('reader')}, now {key['reader']})"
    for split, path in files.items():
        name = f"data/{path.name}"
        if name in changed or saved.get("files", {}).get(split) != file_sha256(path):
            return f"{name} changed since it was imported"
    return None


def _scene_files(root: Path, scene: str, data_dir: Path, echo: Callable[[str], None],
                 changed: set[str] = frozenset()) -> dict[str, Path]:
    """The scene's splits as HDF5 files: imported once, and again where the release (or
    a written file) changed since (``_stale_import``)."""
    files = {split: data_dir / f"{scene}-{split}.h5" for split in eth_ucy.SPLITS}
    record = data_dir / f"{scene}-import.json"
    key = _import_key(root, scene)
    if all(f.exists() for f in files.values()):
        stale = _stale_import(record, key, files, changed)
        if stale is None:
            return files
        echo(f"{scene}: data: re-importing ({stale})")
    splits = eth_ucy.read_scene(root, scene)  # every file checked before anything is written
    data_dir.mkdir(parents=True, exist_ok=True)
    for split, dataset in splits.items():
        hdf5.save(dataset, files[split])
        echo(f"{scene}: {split}: {len(dataset)} trajectories, {dataset.num_points} points")
    write_json({**key, "files": {split: file_sha256(path) for split, path in files.items()}},
               record)  # last: the import is complete
    return files


def _protocol(iterations: int | None, seed: int, samples: int) -> dict:
    return {"observed_steps": TASK.window, "predicted_steps": TASK.steps, "dt_s": eth_ucy.DT,
            "cases": "every window of 20 consecutive steps of a pedestrian",
            "selection": "best validation log-likelihood (the val files)",
            "flow": "the trajectory-best preset" + (f", {iterations} iterations"
                                                    if iterations else ""),
            "seed": seed, "samples_per_case": samples}


def report(metrics: dict, scenes: Sequence[str], iterations: int | None, seed: int,
           samples: int) -> str:
    """``report.md``: the table per scene and averaged, and how it was made."""
    lines = ["# ETH/UCY: joint 12-step beliefs, leave-one-scene-out", "",
             "8 observed steps (3.2 s), 12 predicted (4.8 s); every window of 20 consecutive "
             "steps of a pedestrian is a case; trained on each scene's train files, the "
             "flow's weights selected on its val files, scored on its test files. "
             "Flow: the `trajectory-best` preset"
             + (f" at {iterations} iterations" if iterations else "")
             + f", seed {seed}; {samples} samples per case.", "",
             "| scene | model | cases | minADE@20 (m) | minFDE@20 (m) | ADE@1 (m) | FDE@1 (m) | "
             "NLL per step (nats) | KDE NLL (nats) | 0.95 coverage (joint / final) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for scene in [*scenes, "average"]:
        for model in MODELS:
            m = metrics[scene][model]
            lines.append(
                f"| {scene} | {model} | {int(m['n'])} | {m['min_ade_20']:.3f} | "
                f"{m['min_fde_20']:.3f} | {m['ade_1']:.3f} | {m['fde_1']:.3f} | "
                f"{m['nll_per_step']:.3f} | {m['kde_nll']:.3f} | "
                f"{m['coverage_0.95']:.3f} / {m['final_coverage_0.95']:.3f} |")
    lines += ["", "ADE@1 / FDE@1 are the mean path's (K = 1). Constant velocity (`cv`) is "
              "deterministic: its best of 20 is its ADE / FDE, and its NLL uses a Gaussian "
              "spread per step fitted on the training residuals. `cv-kalman` is the "
              "constant-velocity Kalman filter with noise levels fitted by maximum likelihood, "
              "its 12 steps one joint Gaussian. The NLL is the exact joint log-density "
              "divided by 12; the KDE NLL is from samples, per step (for comparison with "
              "models that only sample). Every sampled path is finite: scoring refuses a "
              "belief with a draw that is not (none here); `metrics.json` has every figure "
              "with its standard error.", ""]
    return "\n".join(lines)
