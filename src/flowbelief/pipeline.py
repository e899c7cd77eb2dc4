"""One configurable pipeline: data -> task -> model -> training -> run directory -> scores.

The CLI's ``train`` and ``evaluate`` and the ``reproduce`` experiments all go through here.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import torch

from flowbelief import datasets
from flowbelief.config import ConfigError, RunConfig, load_config, save_config
from flowbelief.datasets import TrajectoryDataset
from flowbelief.estimators import Estimator, RunError, build_model, load
from flowbelief.evaluation import KL_TIME, score
from flowbelief.tasks import build_task
from flowbelief.training import fit, read_json, write_json

__all__ = ["evaluate_run", "prepare_data", "resolve", "train_run"]

SPLITS = ("train", "val", "test", "all")


def prepare_data(config: RunConfig) -> tuple[TrajectoryDataset, ...]:
    """Load ``config.data.path`` and split it by trajectory: ``(train, val, test)``."""
    if not config.data.path:
        raise ConfigError("data.path is not set: give --data FILE.h5")
    dataset = datasets.load(config.data.path)
    return dataset.split(config.data.split, seed=config.data.split_seed)


def resolve(config: RunConfig, dataset: TrajectoryDataset) -> RunConfig:
    """``config`` with its task resolved for ``dataset`` (the default target named)."""
    return dataclasses.replace(config, task=config.task.resolved(dataset))


def data_description(config: RunConfig, parts: tuple[TrajectoryDataset, ...],
                     skipped: dict[str, int]) -> dict:
    """What a run was trained on (``RUN_DIR/data.json``): column names and sizes."""
    train = parts[0]
    return {"path": config.data.path, "observation_names": list(train.observation_names),
            "state_names": list(train.state_names), "target": list(config.task.target),
            "time_name": train.metadata.get("time_name", "time"),
            "trajectories": dict(zip(("train", "val", "test"), (len(p) for p in parts),
                                     strict=True)),
            "short_trajectories": skipped, "layout": train.metadata.get("layout")}


def train_run(config: RunConfig, run_dir: str | Path, resume: bool = False,
              force: bool = False, progress: bool = True) -> dict:
    """Train the run ``config`` into ``run_dir``.

    Refuses to overwrite a finished run (``force`` redoes it) and to restart an interrupted
    one silently (``resume`` continues it, with the configuration it was started with).

    Returns:
        The training summary.
    """
    run_dir = Path(run_dir)
    finished = (run_dir / "metrics.json").exists()
    started = (run_dir / "checkpoint.pt").exists() or (run_dir / "config.toml").exists()
    if force and run_dir.exists():
        # unmark it first, so that a kill midway leaves an unfinished run, not a finished one
        (run_dir / "metrics.json").unlink(missing_ok=True)
        shutil.rmtree(run_dir)
        finished = started = False
    parts = None
    if resume:
        if finished:
            return read_json(run_dir / "metrics.json")
        if not (run_dir / "config.toml").exists():
            raise RunError(f"{run_dir}: nothing to resume (no config.toml); start without "
                           "--resume")
        saved = load_config(run_dir / "config.toml")
        if saved != config:  # the saved one names the default target; resolve and compare
            parts = prepare_data(config)
            config = resolve(config, parts[0])
        if saved != config:
            raise RunError(f"{run_dir}: the configuration differs from the run's config.toml; "
                           "resume with the same options (or --config "
                           f"{run_dir / 'config.toml'}), or --force to start anew")
    elif finished:
        raise RunError(f"{run_dir}: a finished run is there; pass --force to redo it")
    elif started:
        raise RunError(f"{run_dir}: an interrupted run is there; pass --resume to continue it "
                       "or --force to start anew")
    parts = parts or prepare_data(config)
    train, val, _ = parts
    config = resolve(config, train)
    train_data = build_task(train, config.task)
    val_data = build_task(val, config.task) if len(val) else None
    skipped = {"train": train_data.skipped, "val": val_data.skipped if val_data else 0}
    standardizer = train_data.fit_standardizer(train)
    torch.manual_seed(config.train.seed)
    model = build_model(config.model, train_data, standardizer, train.metadata.get("vehicle"),
                        dataset=train)
    run_dir.mkdir(parents=True, exist_ok=True)
    # the standardizer first: config.toml marks a started run, which must be complete
    if not resume or not (run_dir / "standardizer.json").exists():
        write_json(standardizer.to_dict(), run_dir / "standardizer.json")
    if not resume:
        save_config(config, run_dir / "config.toml")
    write_json(data_description(config, parts, skipped), run_dir / "data.json")
    if not any(p.requires_grad for p in model.parameters()):
        # classical filters: nothing to train (cv-kalman was fitted when built); the run
        # records the configuration
        from flowbelief.training import save_torch

        save_torch(model.checkpoint(), run_dir / "model.pt")
        summary = {**model.summary(), "short_trajectories": skipped}
        write_json(summary, run_dir / "metrics.json")
        return summary
    resume = resume and (run_dir / "checkpoint.pt").exists()  # killed before a checkpoint
    return fit(model, train_data, val_data, config.train, run_dir, resume=resume,
               progress=progress, summary_extra={"short_trajectories": skipped})


def evaluate_run(run_dir: str | Path, data_path: str | Path | None = None,
                 split: str = "test", seed: int = 0, kl_draws: int = 10,
                 coverage_contexts: int = 2000, coverage_samples: int = 500,
                 max_pairs: int | None = None, write: bool = True) -> dict:
    """Score a run on held-out data and write ``run_dir/evaluation.json``.

    Args:
        run_dir: a finished run.
        data_path: trajectories to score on; default: the run's own data file. With the
            run's own file, ``split`` picks the part (default the held-out test split); a
            different file is used whole.
        split: ``train``, ``val``, ``test`` or ``all``.
        max_pairs: score a seeded random subset of at most this many (context, target)
            pairs (the temporal task's t = 13 s points are always all kept).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    estimator: Estimator = load(run_dir)
    config = estimator.config
    own = data_path is None or Path(data_path).resolve() == Path(config.data.path).resolve()
    if own:
        parts = dict(zip(("train", "val", "test"), prepare_data(config), strict=True))
        if split == "all":
            dataset = datasets.load(config.data.path)
        else:
            dataset = parts[split]
        where = f"{config.data.path} [{split} split]"
    else:
        dataset = datasets.load(data_path)
        where = str(data_path)
    if len(dataset) == 0:
        raise ValueError(f"the {split} split of {config.data.path} is empty")
    data = build_task(dataset, config.task)
    if max_pairs is not None and len(data) > max_pairs:
        rng = np.random.default_rng(seed)
        keep = np.zeros(len(data), bool)
        keep[rng.choice(len(data), max_pairs, replace=False)] = True
        if config.task.kind == "temporal":
            keep |= np.isclose(data.target_time, KL_TIME, atol=1e-6)
        data = data.subset(np.nonzero(keep)[0])
    result = score(estimator.predict, data, estimator.standardizer, dataset,
                   exact_log_prob=getattr(estimator.model, "exact_log_prob", True),
                   kl_draws=kl_draws, coverage_contexts=coverage_contexts,
                   coverage_samples=coverage_samples, seed=seed)
    result.update(data=where, model=config.model.kind, task=config.task.kind,
                  conditioner=config.model.conditioner.kind,
                  short_trajectories=data.skipped, trajectories=len(dataset))
    if write:
        write_json(result, Path(run_dir) / "evaluation.json")
    return result
