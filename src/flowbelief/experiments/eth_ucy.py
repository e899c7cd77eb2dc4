"""The pedestrian benchmark's protocol on the ETH/UCY release: leave-one-scene-out, 8
observed steps (3.2 s), 12 predicted (4.8 s), every window of 20 consecutive steps of a
pedestrian a case; models trained on the scene's train files, selected on its val files
(the best validation log-likelihood), scored on its test files.

``run_benchmark(root, out)`` does it for every scene the release has (or ``scenes``): it
writes the splits to ``OUT/data/SCENE-SPLIT.h5``, trains ``flow`` (the ``trajectory-best``
preset), fits ``cv`` (constant velocity) and ``cv-kalman`` into ``OUT/runs/SCENE/MODEL``,
scores each on every test case, and writes ``OUT/metrics.json``
(``{scene: {model: {"min_ade_20", "min_fde_20", "ade_1", "fde_1", "nll", ...}}}``, with
an ``"average"`` entry over the scenes) and ``OUT/report.md``. Finished runs and scores are
reused, so an interrupted benchmark continues where it stopped.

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

from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import eth_ucy, hdf5
from flowbelief.data.tasks import TaskConfig
from flowbelief.files import atomic_path, read_json, write_json
from flowbelief.presets import preset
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


def _figures(scores: dict, model: str) -> dict:
    """The protocol's figures of one run's evaluation."""
    out = {
        "min_ade_20": scores["min_ade_20"], "min_fde_20": scores["min_fde_20"],
        "ade_1": scores["ade_1"], "fde_1": scores["fde_1"],
        "nll": -scores["log_likelihood"], "nll_per_step": -scores["log_likelihood_per_step"],
        "kde_nll": scores["kde_nll"], "energy_score": scores["energy_score"],
        "coverage_0.95": scores["coverage"]["0.95"],
        "final_coverage_0.95": scores["final_coverage"]["0.95"], "n": scores["n"],
        "min_ade_20_se": scores["min_ade_20_se"], "min_fde_20_se": scores["min_fde_20_se"],
        "nll_se": scores["log_likelihood_se"],
        "nonfinite_samples": scores.get("nonfinite_samples", 0.0),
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
    from flowbelief.runs.pipeline import evaluate_run, train_run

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
    metrics: dict = {}
    for scene in chosen:
        files = _scene_files(root, scene, out / "data", echo)
        metrics[scene] = {}
        for model in MODELS:
            run = out / "runs" / scene / model
            config = _config(model, files, iterations, seed)
            started = time.perf_counter()
            if not (run / "metrics.json").exists():
                echo(f"{scene}: training {model} ...")
                train_run(config, run, resume=(run / "config.toml").exists(),
                          progress=progress and model == "flow")
            trained = time.perf_counter() - started
            scored = run / "evaluation.json"
            if scored.exists():
                scores = read_json(scored)
            else:
                scores = evaluate_run(run, coverage_contexts=10 ** 9,
                                      coverage_samples=samples, seed=seed)
            metrics[scene][model] = _figures(scores, model)
            echo(f"{scene}: {model}: minADE/minFDE@20 {metrics[scene][model]['min_ade_20']:.3f}"
                 f" / {metrics[scene][model]['min_fde_20']:.3f} m, NLL "
                 f"{metrics[scene][model]['nll_per_step']:.3f} nats per step "
                 f"({trained:.0f} s)")
    metrics["average"] = {model: {key: float(np.mean([metrics[s][model][key] for s in chosen]))
                                  for key in KEYS} for model in MODELS}
    write_json({"scenes": chosen, "protocol": _protocol(iterations, seed, samples),
                **metrics}, out / "metrics.json")
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text(report(metrics, chosen, iterations, seed, samples))
    echo(f"wrote {out / 'metrics.json'} and {out / 'report.md'}")
    return metrics


def _scene_files(root: Path, scene: str, data_dir: Path, echo: Callable[[str], None]
                 ) -> dict[str, Path]:
    """The scene's splits as HDF5 files (written once, then reused)."""
    files = {split: data_dir / f"{scene}-{split}.h5" for split in eth_ucy.SPLITS}
    if all(f.exists() for f in files.values()):
        return files
    splits = eth_ucy.read_scene(root, scene)  # every file checked before anything is written
    data_dir.mkdir(parents=True, exist_ok=True)
    for split, dataset in splits.items():
        hdf5.save(dataset, files[split])
        echo(f"{scene}: {split}: {len(dataset)} trajectories, {dataset.num_points} points")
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
              "models that only sample). A flow's sampled paths that are not finite (its "
              "autoregressive inverse can overflow on rare base draws) are replaced by finite "
              "draws of the same belief; their fraction is `nonfinite_samples` in "
              "`metrics.json`, with every other figure and its standard error.", ""]
    return "\n".join(lines)
