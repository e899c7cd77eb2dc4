"""One configurable pipeline: data -> task -> model -> training -> run directory -> scores.

The CLI's ``train`` and ``evaluate`` and the ``reproduce`` experiments all go through here.
Under ``torchrun`` every rank runs ``train_run``; rank 0 alone writes the run directory.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from flowbelief import datasets, distributed
from flowbelief.config import ConfigError, RunConfig, load_config, save_config
from flowbelief.datasets import DatasetError, TrajectoryDataset
from flowbelief.estimators import Estimator, RunError, build_model, load
from flowbelief.evaluation import KL_TIME, score
from flowbelief.streaming import StreamingTaskData, read_part
from flowbelief.tasks import build_task
from flowbelief.training import fit, write_json

__all__ = ["data_part", "evaluate_run", "prepare_data", "train_run"]

SPLITS = ("train", "val", "test", "all")


def prepare_data(config: RunConfig) -> tuple[TrajectoryDataset, ...]:
    """Load ``config.data.path`` and split it by trajectory: ``(train, val, test)``.

    With ``data.streaming`` the parts follow the streamed (per-block) split.
    """
    if not config.data.path:
        raise ConfigError("data.path is not set: give --data FILE.h5")
    if config.data.streaming:
        return tuple(data_part(config, part) for part in ("train", "val", "test"))
    dataset = datasets.load(config.data.path)
    return dataset.split(config.data.split, seed=config.data.split_seed)


def data_part(config: RunConfig, part: str) -> TrajectoryDataset:
    """One part (``train``, ``val``, ``test``) of the run's split, in memory."""
    if not config.data.path:
        raise ConfigError("data.path is not set: give --data FILE.h5")
    if config.data.streaming:
        return read_part(config.data.path, config.data.split, config.data.split_seed, part,
                         block_trajectories=config.data.block_trajectories)
    return dict(zip(("train", "val", "test"), prepare_data(config), strict=True))[part]


def train_run(config: RunConfig, run_dir: str | Path, resume: bool = False,
              force: bool = False, progress: bool = True) -> dict:
    """Train the run ``config`` into ``run_dir``.

    Refuses to overwrite a finished run (``force`` redoes it) and to restart an interrupted
    one silently (``resume`` continues it, with the configuration it was started with).
    With ``data.streaming`` the training pairs are read from the file as needed and the
    validation set holds the first ``train.val_size`` or so pairs of the validation part.

    Returns:
        The training summary.
    """
    run_dir = Path(run_dir)
    ctx = distributed.context(config.train.device)
    finished = (run_dir / "metrics.json").exists()
    started = (run_dir / "checkpoint.pt").exists() or (run_dir / "config.toml").exists()
    distributed.barrier(ctx)  # every rank has looked before rank 0 changes anything
    if force and run_dir.exists():
        if ctx.main:
            shutil.rmtree(run_dir)
        finished = started = False
    if resume:
        if finished:
            return json.loads((run_dir / "metrics.json").read_text())
        if not (run_dir / "config.toml").exists():
            raise RunError(f"{run_dir}: nothing to resume (no config.toml); start without "
                           "--resume")
        saved = load_config(run_dir / "config.toml")
        if saved != config:
            raise RunError(f"{run_dir}: the configuration differs from the run's config.toml; "
                           "resume with the same options (or --config "
                           f"{run_dir / 'config.toml'}), or --force to start anew")
    elif finished:
        raise RunError(f"{run_dir}: a finished run is there; pass --force to redo it")
    elif started:
        raise RunError(f"{run_dir}: an interrupted run is there; pass --resume to continue it "
                       "or --force to start anew")
    if config.data.streaming:
        train_data, val_data, vehicle = _streamed(config)
        standardizer = train_data.fit_standardizer()
    else:
        train, val, _ = prepare_data(config)
        train_data = build_task(train, config.task)
        val_data = build_task(val, config.task) if len(val) else None
        standardizer = train_data.fit_standardizer(train)
        vehicle = train.metadata.get("vehicle")
    torch.manual_seed(config.train.seed)
    model = build_model(config.model, train_data, standardizer, vehicle)
    distributed.barrier(ctx)  # rank 0's rmtree (--force) is done
    if ctx.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_config(config, run_dir / "config.toml")
            write_json(standardizer.to_dict(), run_dir / "standardizer.json")
    if not any(p.requires_grad for p in model.parameters()):
        # classical filters: nothing to train, the run records the configuration
        from flowbelief.training import save_torch

        summary = {"iterations": 0, "trained": False, "parameters": 0}
        if ctx.main:
            save_torch(model.checkpoint(), run_dir / "model.pt")
            write_json(summary, run_dir / "metrics.json")
        distributed.barrier(ctx)
        return summary
    distributed.barrier(ctx)  # the run directory exists for every rank
    resume = resume and (run_dir / "checkpoint.pt").exists()  # killed before a checkpoint
    return fit(model, train_data, val_data, config.train, run_dir, resume=resume,
               progress=progress)


def _streamed(config: RunConfig) -> tuple[StreamingTaskData, object, dict | None]:
    """Streamed training data, an in-memory validation set of about ``val_size`` pairs,
    and the vehicle metadata."""
    data = config.data
    train = StreamingTaskData(data.path, config.task, data.split, data.split_seed, "train",
                              cache_blocks=data.cache_blocks,
                              block_trajectories=data.block_trajectories,
                              round_iterations=data.round_iterations,
                              prefetch=data.prefetch)
    val = None
    if data.split[1] > 0:
        try:
            val_set = read_part(data.path, data.split, data.split_seed, "val",
                                task=config.task, max_pairs=config.train.val_size,
                                block_trajectories=data.block_trajectories)
        except DatasetError:  # the validation part is empty (a tiny file): no validation
            val_set = None
        val = build_task(val_set, config.task) if val_set is not None else None
    with datasets.TrajectoryFile(data.path) as f:
        vehicle = f.metadata.get("vehicle")
    return train, val, vehicle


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
        if split == "all":
            dataset = datasets.load(config.data.path)
        else:
            dataset = data_part(config, split)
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
                  conditioner=config.model.conditioner.kind)
    if write:
        write_json(result, Path(run_dir) / "evaluation.json")
    return result
