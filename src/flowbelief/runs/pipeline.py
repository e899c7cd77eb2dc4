"""One configurable pipeline: data -> task -> model -> training -> run directory -> scores.

The CLI's ``train`` and ``evaluate`` and the ``reproduce`` experiments all go through here.
Under ``torchrun`` every rank runs ``train_run``; rank 0 alone writes the run directory.
"""

from __future__ import annotations

__all__ = ["TrainingData", "check_finished", "data_part", "differences", "evaluate_run",
           "prepare_data", "resolve", "train_run", "training_data"]

import dataclasses
import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from flowbelief.config import ConfigError, RunConfig, load_config, save_config
from flowbelief.contract import Trainable
from flowbelief.data import hdf5 as datasets
from flowbelief.data.blocks import BlockTaskData, part_sizes, read_part
from flowbelief.data.seal import fingerprint
from flowbelief.data.source import BatchSource
from flowbelief.data.tasks import NoPairsError, Standardizer, TaskData, build_task
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.errors import RunError
from flowbelief.evaluation.metrics import clustered_mean_and_se
from flowbelief.evaluation.scoring import score, target_log_prob
from flowbelief.files import atomic_path, read_json, write_json
from flowbelief.filters.system_model import true_model
from flowbelief.runs import binding, distributed
from flowbelief.runs.estimator import TrainedEstimator, build_model, load
from flowbelief.runs.pair_scores import reference_log_prob
from flowbelief.runs.training import fit
from flowbelief.schema import dotted

PARTS = ("train", "val", "test")
SPLITS = (*PARTS, "all")


def prepare_data(config: RunConfig) -> tuple[TrajectoryDataset, ...]:
    """Load ``config.data.path`` and split it by trajectory: ``(train, val, test)``.

    With ``data.streaming`` the parts follow the streamed (per-block) split.
    """
    return _parts(config, PARTS)


def data_part(config: RunConfig, part: str) -> TrajectoryDataset:
    """One part (``train``, ``val``, ``test``) of the run's split, in memory."""
    return _parts(config, (part,))[0]


def _parts(config: RunConfig, parts: tuple[str, ...]) -> tuple[TrajectoryDataset, ...]:
    """The parts ``parts`` of the run's split (per block where streamed), in memory."""
    data = config.data
    if not data.path:
        raise ConfigError("data.path is not set: give --data FILE.h5")
    if data.streaming:
        return tuple(read_part(data.path, data.split, data.split_seed, part,
                               block_trajectories=data.block_trajectories) for part in parts)
    if data.val_path or data.test_path:  # a benchmark's own split files
        whole = datasets.load(data.path)
        files = {"val": data.val_path, "test": data.test_path}
        return tuple(whole if part == "train" else
                     datasets.load(files[part]) if files[part] else whole.subset([])
                     for part in parts)
    split = dict(zip(PARTS, datasets.load(data.path).split(data.split, seed=data.split_seed),
                     strict=True))
    return tuple(split[part] for part in parts)


def resolve(config: RunConfig, dataset: TrajectoryDataset) -> RunConfig:
    """``config`` with its task resolved for ``dataset`` (the default target named)."""
    return dataclasses.replace(config, task=config.task.resolved(dataset))


def data_description(config: RunConfig, parts: tuple[TrajectoryDataset, ...],
                     skipped: dict[str, int], sizes: tuple[int, ...] | None = None) -> dict:
    """What a run was trained on (``RUN_DIR/data.json``): column names and sizes.

    Args:
        parts: the split's parts, or (streamed runs) any dataset with the file's columns
            and metadata, with ``sizes`` the parts' numbers of trajectories.
    """
    train = parts[0]
    sizes = tuple(len(p) for p in parts) if sizes is None else sizes
    return {"path": config.data.path, "observation_names": list(train.observation_names),
            "state_names": list(train.state_names), "target": list(config.task.target),
            "time_name": train.metadata.get("time_name", "time"),
            "trajectories": dict(zip(("train", "val", "test"), sizes, strict=True)),
            "short_trajectories": skipped, "layout": train.metadata.get("layout")}


def train_run(config: RunConfig, run_dir: str | Path, resume: bool = False,
              force: bool = False, progress: bool = True,
              accept_data_change: bool = False) -> dict:
    """Train the run ``config`` into ``run_dir``.

    Refuses to overwrite a finished run (``force`` redoes it) and to restart an interrupted
    one silently (``resume`` continues it, with the configuration it was started with, on
    the same data file: another file's fingerprint is refused unless
    ``accept_data_change``). The data path is stored absolute, with the file's fingerprint
    (``flowbelief.runs.binding``).
    With ``data.streaming`` the training pairs are read from the file as needed and the
    validation set holds the first ``train.val_size`` or so pairs of the validation part.

    Returns:
        The training summary.
    """
    run_dir = Path(run_dir)
    config = binding.absolute(config)
    ctx = distributed.context(config.train.device)
    finished = (run_dir / "metrics.json").exists()
    started = (run_dir / "checkpoint.pt").exists() or (run_dir / "config.toml").exists()
    distributed.barrier(ctx)  # every rank has looked before rank 0 changes anything
    replaces = None
    if force and run_dir.exists():
        # train beside it and replace it only at the end: a run that cannot start (a bad
        # option, a missing file) or is interrupted leaves the old one as it was
        replaces, run_dir = run_dir, run_dir.with_name(f".{run_dir.name}.forced")
        if ctx.main and run_dir.exists():
            shutil.rmtree(run_dir)  # an earlier --force that did not finish
        finished = started = False
    if resume:
        if finished:  # nothing to continue: only the same settings on the same data pass
            check_finished(config, run_dir)
            return read_json(run_dir / "metrics.json")
        if not (run_dir / "config.toml").exists():
            raise RunError(f"{run_dir}: nothing to resume (no config.toml); start without "
                           "--resume")
    elif finished:
        raise RunError(f"{run_dir}: a finished run is there; pass --force (force=True from "
                       "Python) to redo it")
    elif started:
        raise RunError(f"{run_dir}: an interrupted run is there; pass --resume to continue it "
                       "or --force to start anew (resume=True, force=True from Python)")
    described, saved = {}, None
    if resume:
        described, saved = _described(run_dir), _saved_config(run_dir)
        config, saved = _own_data(run_dir, config, saved, described, accept_data_change)
    data = training_data(config)
    data.description.update(binding.binding(data.config, run_dir))
    # the run's key, kept from its start (a resumed run's file may be an accepted change)
    key = described.get("run_key") if resume else binding.run_key(data.config,
                                                                     data.description)
    if key is not None:
        data.description["run_key"] = key
    # the saved configuration names the default target: compare the resolved one
    if resume and saved != data.config:
        raise RunError(f"{run_dir}: the configuration differs from the run's config.toml "
                       f"({differences(saved, data.config)}); resume with the same options "
                       f"(or --config {run_dir / 'config.toml'}), or --force to start anew")
    config, train_data, val_data = data.config, data.train, data.val
    standardizer, skipped = data.standardizer, data.skipped
    torch.manual_seed(config.train.seed)
    model = build_model(config.model, train_data, standardizer, data.vehicle,
                        dataset=data.trajectories)
    distributed.barrier(ctx)  # rank 0's rmtree (--force) is done
    if ctx.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        # the standardizer first: config.toml marks a started run, which must be complete
        if not resume or not (run_dir / "standardizer.json").exists():
            write_json(standardizer.to_dict(), run_dir / "standardizer.json")
        if not resume:
            save_config(config, run_dir / "config.toml")
        write_json(data.description, run_dir / "data.json")
    if not isinstance(model, Trainable):
        # classical filters: nothing to train (cv-kalman was fitted when built); the run
        # records the configuration
        from flowbelief.files import save_torch

        summary = {**model.summary(), "short_trajectories": skipped}
        if ctx.main:
            extra = {} if key is None else {"run_key": key}
            save_torch({**model.checkpoint(), **extra}, run_dir / "model.pt")
            write_json(summary, run_dir / "metrics.json")
            if replaces is not None:
                _replace_directory(run_dir, replaces)
        distributed.barrier(ctx)
        return summary
    distributed.barrier(ctx)  # the run directory exists for every rank
    resume = resume and (run_dir / "checkpoint.pt").exists()  # killed before a checkpoint
    summary = fit(model, train_data, val_data, config.train, run_dir, resume=resume,
                  progress=progress, summary_extra={"short_trajectories": skipped},
                  run_key=key)
    if replaces is not None:
        distributed.barrier(ctx)
        if ctx.main:
            _replace_directory(run_dir, replaces)
    return summary


def differences(saved: RunConfig, config: RunConfig) -> str:
    """The settings in which ``config`` differs from a run's ``saved`` one, as
    ``key is new, the run's old``, separated by semicolons."""
    then, now = dotted(saved.to_dict()), dotted(config.to_dict())
    keys = [k for k in sorted(then.keys() | now.keys()) if then.get(k) != now.get(k)]
    return "; ".join(f"{k} is {now.get(k)!r}, the run's {then.get(k)!r}" for k in keys)


def check_finished(config: RunConfig, run_dir: Path) -> None:
    """Refuse ``train --resume`` of the finished run ``run_dir`` with settings other than
    its own, or on another data file (a finished run has nothing to continue).

    Raises:
        RunError: a setting differs (each is named); or the data file's fingerprint
            differs from the run's (``binding.DataMismatch``).
    """
    config, saved, described = binding.absolute(config), _saved_config(run_dir), \
        _described(run_dir)
    if config.data.path == saved.data.path:  # the run's own file, where a copy of it is
        path = binding.locate(run_dir, saved, described)
        config, saved = _at(config, path), _at(saved, path)
    if not config.task.target:  # the data's default target: the run saved what it was
        config = dataclasses.replace(config, task=dataclasses.replace(
            config.task, target=saved.task.target))
    if saved != config:
        raise RunError(f"{run_dir}: a finished run with other settings is there "
                       f"({differences(saved, config)}); --force retrains it with these, "
                       "or resume with the run's own options")
    then, now = described.get("fingerprint"), fingerprint(Path(config.data.path))
    if then and now != then:
        raise binding.DataMismatch(
            f"{config.data.path}: not the data file the finished run {run_dir} was trained "
            f"on (its fingerprint is {now}, the run's {then}); --force retrains it on this "
            "file")


def _saved_config(run_dir: Path) -> RunConfig:
    """The run's ``config.toml``, its data path made absolute (runs from before absolute
    paths stored it as typed)."""
    saved = load_config(run_dir / "config.toml")
    if saved.data.path and not Path(saved.data.path).is_absolute():
        saved = binding.absolute(saved)
    return saved


def _described(run_dir: Path) -> dict:
    """The run's ``data.json`` (empty for runs from before it)."""
    return read_json(run_dir / "data.json") if (run_dir / "data.json").exists() else {}


def _at(config: RunConfig, path: Path) -> RunConfig:
    """``config`` with the data file ``path``."""
    return dataclasses.replace(config, data=dataclasses.replace(config.data, path=str(path)))


def _own_data(run_dir: Path, config: RunConfig, saved: RunConfig, described: dict,
              accept: bool) -> tuple[RunConfig, RunConfig]:
    """``config`` and the run's ``saved`` one for resuming on the run's data: where
    ``config`` names the run's own file, the place that holds it (``binding.find``: a moved
    or copied project's copy); another file is checked as given.

    Raises:
        RunError: no such file; or ``binding.DataMismatch``: not the run's file (unless
            ``accept``).
    """
    if config.data.path == saved.data.path:
        path, _ = binding.find(run_dir, saved, described, accept)
        return _at(config, path), _at(saved, path)
    binding.check(run_dir, Path(config.data.path), described, accept)
    return config, saved


def _replace_directory(new: Path, old: Path) -> None:
    """Move the finished run ``new`` onto ``old`` (which it replaces)."""
    retired = old.with_name(f".{old.name}.replaced")
    if retired.exists():
        shutil.rmtree(retired)
    old.rename(retired)
    new.rename(old)
    shutil.rmtree(retired)


@dataclass
class TrainingData:
    """What a run trains on, read once (``training_data``).

    Attributes:
        config: the run configuration, its task resolved for the data.
        train: the training pairs (in memory, or streamed from the file).
        val: the validation pairs (None: no validation part).
        standardizer: fitted on the training data.
        description: ``RUN_DIR/data.json`` (column names and sizes).
        vehicle: the dataset's true model (``filters.system_model.true_model``: the
            vehicle's parameters, or a system's record and schedule), else None.
        trajectories: the training trajectories in memory (None when streamed: models
            fitted on them, ``cv-kalman``, refuse).
        skipped: trajectories without a pair, per part.
    """

    config: RunConfig
    train: BatchSource
    val: TaskData | None
    standardizer: Standardizer
    description: dict
    vehicle: dict | None
    trajectories: TrajectoryDataset | None
    skipped: dict[str, int]


def training_data(config: RunConfig) -> TrainingData:
    """Read the run's training and validation data, resolve its task for them and fit the
    standardizer (streamed or in memory, as ``data.streaming`` says)."""
    if config.data.streaming:
        train, val, template, sizes = _streamed(config)
        config = dataclasses.replace(config, task=train.config)  # resolved for the file
        skipped = {"train": train.skipped, "val": val.skipped if val else 0}
        return TrainingData(config, train, val,
                            train.fit_standardizer(inputs=config.model.inputs),
                            data_description(config, (template,), skipped, sizes),
                            true_model(template.metadata), None, skipped)
    parts = prepare_data(config)
    trajectories, val_set, _ = parts
    config = resolve(config, trajectories)
    train = build_task(trajectories, config.task)
    val = build_task(val_set, config.task) if len(val_set) else None
    skipped = {"train": train.skipped, "val": val.skipped if val else 0}
    return TrainingData(config, train, val, train.fit_standardizer(inputs=config.model.inputs),
                        data_description(config, parts, skipped),
                        true_model(trajectories.metadata), trajectories, skipped)


def _streamed(config: RunConfig) -> tuple[BlockTaskData, TaskData | None, TrajectoryDataset,
                                           tuple[int, ...]]:
    """Streamed training data (its task resolved for the file), an in-memory validation set
    of about ``val_size`` pairs, an empty dataset with the file's columns and metadata, and
    the parts' numbers of trajectories. The file is opened (and verified) once."""
    data = config.data
    train = BlockTaskData(data.path, config.task, data.split, data.split_seed, "train",
                              cache_blocks=data.cache_blocks,
                              block_trajectories=data.block_trajectories,
                              round_iterations=data.round_iterations,
                              prefetch=data.prefetch)
    val = None
    if data.split[1] > 0:
        try:
            val_set = read_part(train.file, data.split, data.split_seed, "val",
                                task=train.config, max_pairs=config.train.val_size,
                                block_trajectories=data.block_trajectories)
        except NoPairsError:  # the validation part is empty (a tiny file): no validation
            val_set = None
        val = build_task(val_set, train.config) if val_set is not None else None
    sizes = part_sizes(len(train.file), data.split, data.block_trajectories)
    return train, val, train.file.template(), sizes


def evaluate_run(run_dir: str | Path, data_path: str | Path | None = None,
                 split: str = "test", seed: int = 0, kl_draws: int = 10,
                 coverage_contexts: int = 2000, coverage_samples: int = 500,
                 max_pairs: int | None = None, write: bool = True,
                 against: str | Path | None = None, subset_seed: int | None = None,
                 pairs_file: str | Path | None = None,
                 device: str | torch.device | None = None,
                 accept_data_change: bool = False) -> dict:
    """Score a run on held-out data and write it to ``evaluation_path(...)`` in the run
    (``evaluation.json`` for the run's own test split, ``evaluation-val.json``,
    ``evaluation-<file>-<hash>.json`` for another file).

    Args:
        run_dir: a finished run.
        data_path: trajectories to score on; default: the run's own data file. With the
            run's own file, ``split`` picks the part (default the held-out test split); a
            different file is used whole.
        split: ``train``, ``val``, ``test`` or ``all``.
        max_pairs: score a seeded random subset of at most this many (context, target)
            pairs (the temporal task's t = 13 s points are always all kept).
        subset_seed: the seed of the ``max_pairs`` subset (default ``seed``): runs scored
            with the same one are scored on the same pairs.
        pairs_file: also write every scored pair's log-likelihood here (``.npz``:
            ``target_index``, ``trajectory``, ``log_prob``), for paired comparisons.
        against: another finished run of the same task (e.g. the particle filter): the
            result's ``against`` entry holds the paired difference of the log-likelihoods
            (this run minus that one) on the same pairs, with its standard error clustered
            by trajectory.
        device: where the models compute (``"cuda"``, ``"cuda:1"``, ``"mps"``; default the
            CPU).
        accept_data_change: score the run's own file even where its fingerprint differs
            from the one the run was trained on (refused by default).

    Raises:
        RunError: the data's angles (``metadata["angles"]``) are not the run's target
            angles, or ``against`` is not a finished run, or its task gives other pairs, or
            ``device`` does not exist here, or the run's data file is missing or changed
            (``binding.DataMismatch``).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    run_dir = Path(run_dir)
    estimator: TrainedEstimator = load(run_dir, device=device)
    config = estimator.config
    own = data_path is None or binding.is_own(run_dir, config, estimator.data, Path(data_path))
    if own:
        if data_path is None:
            run_path, data_fingerprint = binding.find(run_dir, config, estimator.data,
                                                      accept_data_change)
        else:
            run_path = Path(data_path)
            data_fingerprint = binding.check(run_dir, run_path, estimator.data,
                                             accept_data_change)
        config = dataclasses.replace(config, data=dataclasses.replace(config.data,
                                                                      path=str(run_path)))
        if split == "all":
            dataset = datasets.load(run_path)
        else:
            dataset = data_part(config, split)
        where = f"{run_path} [{split} split]"
    else:
        dataset = datasets.load(data_path)
        data_fingerprint = fingerprint(Path(data_path))
        where = str(data_path)
    if len(dataset) == 0:
        raise ValueError(f"the {split} split of {config.data.path} is empty")
    data = build_task(dataset, config.task)
    _check_angles(data, estimator.standardizer, where)
    if max_pairs is not None and len(data) > max_pairs:
        rng = np.random.default_rng(seed if subset_seed is None else subset_seed)
        keep = np.zeros(len(data), bool)
        keep[rng.choice(len(data), max_pairs, replace=False)] = True
        if config.task.kl_time is not None:
            keep |= np.isclose(data.target_time, config.task.kl_time, atol=1e-6)
        data = data.subset(np.nonzero(keep)[0])
    log_probs = target_log_prob(estimator.predict, data, device=estimator.device)
    if pairs_file is not None:
        write_pairs(pairs_file, data, log_probs)
    result = score(estimator.predict, data, estimator.standardizer, log_probs=log_probs,
                   exact_log_prob=estimator.model.exact_log_prob,
                   kl_draws=kl_draws, coverage_contexts=coverage_contexts,
                   coverage_samples=coverage_samples, seed=seed, device=estimator.device)
    result.update(data=where, model=config.model.kind, task=config.task.kind,
                  conditioner=config.model.conditioner.kind,
                  short_trajectories=data.skipped, trajectories=len(dataset),
                  data_fingerprint=data_fingerprint, split=split if own else "all",
                  settings={"seed": seed, "kl_draws": kl_draws,
                            "coverage_contexts": coverage_contexts,
                            "coverage_samples": coverage_samples, "max_pairs": max_pairs,
                            "subset_seed": subset_seed})
    if against is not None:
        result["against"] = paired_difference(estimator, load(against, device=device), data,
                                              against, log_probs)
    target = evaluation_path(run_dir, None if own else data_path, split)
    result["evaluation_file"] = target.name
    if write:
        write_json(result, target)
    return result


def _check_angles(data: TaskData, standardizer: Standardizer, where: str) -> None:
    """Refuse data whose target's angles (``TaskData.circular``, from the data's
    ``metadata["angles"]``) are not the run's (its standardizer's), with a ``RunError``."""
    if data.circular != standardizer.circular:
        raise RunError(f"{where}: its target's angles (circular dimensions "
                       f"{list(data.circular)}, from its metadata['angles']) are not the "
                       f"run's ({list(standardizer.circular)})")


def evaluation_path(run_dir: str | Path, data_path: str | Path | None, split: str = "test"
                    ) -> Path:
    """Where ``evaluate`` writes a run's scores: ``evaluation.json`` for its own test split,
    ``evaluation-<split>.json`` for its other splits, ``evaluation-<file>-<hash>.json`` for
    another file (``<hash>``: of its absolute path)."""
    run_dir = Path(run_dir)
    if data_path is None:
        return run_dir / ("evaluation.json" if split == "test" else f"evaluation-{split}.json")
    where = str(Path(data_path).resolve())
    tag = hashlib.sha256(where.encode()).hexdigest()[:8]
    return run_dir / f"evaluation-{Path(data_path).stem}-{tag}.json"


def write_pairs(path: str | Path, data: TaskData, log_probs: np.ndarray) -> Path:
    """Save each pair's log-likelihood with its target row and trajectory (atomically)."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, target_index=np.asarray(data.target_index),
                 trajectory=np.asarray(data.trajectory), log_prob=np.asarray(log_probs))
    return path


def paired_gap(pairs: str | Path, reference: str | Path) -> dict:
    """The paired difference between two ``write_pairs`` files (``pairs`` minus
    ``reference``) on the pairs both scored (matched by target row), with its standard
    error clustered by trajectory."""
    with np.load(pairs) as a, np.load(reference) as b:
        common, ia, ib = np.intersect1d(a["target_index"], b["target_index"],
                                        return_indices=True)
        if common.size == 0:
            raise RunError(f"{pairs} and {reference} share no scored pair")
        diff = a["log_prob"][ia] - b["log_prob"][ib]
        mean, se = clustered_mean_and_se(diff, a["trajectory"][ia])
    return {"difference": mean, "difference_se": se, "n": int(common.size)}


def paired_difference(estimator: TrainedEstimator, other: TrainedEstimator, data: TaskData,
                      name: str | Path, log_probs: np.ndarray | None = None) -> dict:
    """``estimator``'s log-likelihood minus ``other``'s on the same pairs ``data`` (nats).

    Returns:
        ``run``, ``model``, ``n``, ``log_likelihood`` (the other's mean, nats) and the
        paired ``difference`` with ``difference_se`` (clustered by trajectory); a
        difference is the same in nats and in standardized units.

    Raises:
        RunError: the other run was trained for another task (its pairs differ).

    The other run's scores are kept in its directory (``pair_scores``) and reused by the
    next comparison on the same pairs.
    """
    mine, theirs = estimator.config.task, other.config.task
    differs = [key for key in ("kind", "known_time", "target", "min_history", "horizon",
                               "horizon_seconds", "min_time")
               if getattr(mine, key) != getattr(theirs, key)]
    if differs:
        keys = ", ".join(f"task.{k} = {getattr(theirs, k)!r}, not {getattr(mine, k)!r}"
                         for k in differs)
        raise RunError(f"{name}: a run of another task ({keys}); compare runs of the same "
                       "task")
    ours = target_log_prob(estimator.predict, data, device=estimator.device) \
        if log_probs is None else log_probs
    other_lp = reference_log_prob(other, name, data, device=other.device)
    mean, se = clustered_mean_and_se(ours - other_lp, data.trajectory)
    return {"run": str(name), "model": other.config.model.kind, "n": int(len(ours)),
            "log_likelihood": float(other_lp.mean()), "difference": mean,
            "difference_se": se}
