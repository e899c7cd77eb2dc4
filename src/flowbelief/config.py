"""Run configuration as data: TOML files with ``[data]``, ``[task]``, ``[model]``, ``[train]``.

Every section maps onto a frozen dataclass (``[task]``: ``flowbelief.data.tasks.TaskConfig``;
``[model]``: ``flowbelief.models.base.ModelSpec``, whose ``[model.options]`` its kind's
options dataclass checks); unknown keys, wrong types and impossible values
raise ``ConfigError`` naming the key before any work starts. The resolved configuration is
saved as ``config.toml`` in every run directory, with a first comment line holding the
SHA-256 of the rest: a configuration changed since (edited by hand, or corrupted) is used
as it now reads, with an ``EditedConfigWarning`` naming the file (the weights keep their own
checksums, and a change that no longer parses or validates is refused); files without that
line (written by hand) are read as they are. Only the keys that matter for the run's model
kind (and any set away from their defaults) are written.

Example::

    [data]
    path = "data/bimodal.h5"
    split = [0.8, 0.1, 0.1]     # train / validation / test, by trajectory

    [task]
    kind = "history"

    [model]
    kind = "flow"
    conditioner = { kind = "lstm", hidden = 16 }
    flow = { transforms = 10, hidden = [16] }

    [train]
    iterations = 10000
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DataConfig",
    "EditedConfigWarning",
    "ModelSpec",
    "RunConfig",
    "TrainConfig",
    "load_config",
    "read_values",
    "save_config",
]

import dataclasses
import hashlib
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import tomli_w

from flowbelief import registry
from flowbelief.data.tasks import TaskConfig
from flowbelief.data.trajectories import BLOCK_TRAJECTORIES
from flowbelief.files import atomic_path
from flowbelief.models.base import ModelSpec
from flowbelief.models.conditioners import CONDITIONER_OPTIONS
from flowbelief.schema import ConfigError, check_ranges, from_dict
from flowbelief.validation import MAX_SEED

MAX_BATCH = 1_000_000  # pairs per step; beyond this a batch alone needs gigabytes
MAX_ITERATIONS = 10_000_000  # optimizer steps of one run (and every count of steps)
MAX_VAL_SIZE = 1_000_000_000  # validation pairs (as many points as a file in memory holds)
MAX_CACHE_BLOCKS = 1000  # streaming: blocks held in memory (10-15 MB each)
MAX_BLOCK_TRAJECTORIES = 1_000_000  # streaming: trajectories per block (1-1.5 GB)
DATA_RANGES = {"split_seed": (0, MAX_SEED), "cache_blocks": (1, MAX_CACHE_BLOCKS),
               "round_iterations": (1, MAX_ITERATIONS),
               "block_trajectories": (1, MAX_BLOCK_TRAJECTORIES)}
TRAIN_RANGES = {"iterations": (1, MAX_ITERATIONS), "batch_size": (1, MAX_BATCH),
                "seed": (0, MAX_SEED), "eval_every": (1, MAX_ITERATIONS),
                "log_every": (1, MAX_ITERATIONS), "val_size": (1, MAX_VAL_SIZE),
                "warmup": (0, MAX_ITERATIONS), "patience": (0, MAX_ITERATIONS),
                "max_skips": (0, MAX_ITERATIONS)}
CHECKSUM_LINE = "# flowbelief run configuration; sha256 of the lines below: "


@dataclass(frozen=True)
class DataConfig:
    """Where the trajectories come from and how they are split (by trajectory).

    Args:
        path: the HDF5 trajectory file.
        split: train / validation / test fractions.
        split_seed: seeds the split.
        streaming: read the training data from the file block by block instead of loading
            it (files larger than memory; see ``flowbelief.data.blocks``). The split is then
            made within each block of 10,000 trajectories, so it differs from the
            in-memory split of the same file.
        cache_blocks: streaming: blocks held in memory (each about 10-15 MB per 10,000
            trajectories on the history task); batches are drawn from this many blocks.
        round_iterations: streaming: training steps before the sampled blocks change.
        block_trajectories: streaming: trajectories per block (the unit of reading,
            caching and splitting).
        prefetch: streaming: read the next block on a background thread.
        val_path: a separate validation file (a benchmark's own split): with it (or
            ``test_path``) the whole of ``path`` is training data and ``split`` is unused.
        test_path: a separate test file (what ``evaluate`` scores by default).

    Integers have stated ranges (``RANGES``): ``split_seed`` 0 to 2**63 - 1,
    ``cache_blocks`` 1 to 1,000, ``round_iterations`` 1 to 10,000,000,
    ``block_trajectories`` 1 to 1,000,000.
    """

    path: str = ""
    split: tuple[float, ...] = (0.8, 0.1, 0.1)
    split_seed: int = 0
    streaming: bool = False
    cache_blocks: int = 8
    round_iterations: int = 50
    block_trajectories: int = BLOCK_TRAJECTORIES
    prefetch: bool = False
    val_path: str = ""
    test_path: str = ""
    RANGES: ClassVar[dict] = DATA_RANGES

    def __post_init__(self) -> None:
        if (self.val_path or self.test_path) and self.streaming:
            raise ConfigError("data.val_path / data.test_path (separate split files) work in "
                              "memory only; drop data.streaming")
        check_ranges(self, "data", self.RANGES)
        object.__setattr__(self, "split", tuple(float(s) for s in self.split))
        if len(self.split) != 3 or any(s < 0 for s in self.split) or \
                not math.isclose(sum(self.split), 1.0):
            raise ConfigError(f"data.split must be three non-negative fractions summing to 1 "
                              f"(train, validation, test), got {list(self.split)}")
        if self.split[0] == 0:
            raise ConfigError("data.split: the training fraction must be positive")


@dataclass(frozen=True)
class TrainConfig:
    """How to train: Adam on random mini-batches, counted in iterations (as the paper).

    Args:
        iterations: optimizer steps.
        batch_size: pairs per step (drawn at random, with replacement across steps).
        lr: Adam learning rate (default 3e-3; the paper's 1e-3).
        seed: fixes initialization, batches and dropout.
        schedule: ``cosine`` (decay to ``lr * min_lr_ratio``; the default) or ``constant``
            (the paper's).
        warmup: linear warm-up iterations.
        clip_grad: clip the gradient norm to this (0: off).
        eval_every: validation log-likelihood every this many iterations (and checkpoint).
        log_every: a row of ``loss.csv`` (the training loss averaged since the last row,
            the learning rate, iterations per second) every this many iterations, and at
            every validation.
        tensorboard: also log to ``RUN_DIR/tensorboard`` (``torch.utils.tensorboard``;
            needs the ``tensorboard`` package: ``pip install flowbelief[tensorboard]``).
        val_size: at most this many validation pairs (a fixed random subset).
        patience: stop after this many evaluations without improvement (0: off).
        on_nonfinite: ``stop`` (keep the last good checkpoint) or ``skip`` the batch.
        max_skips: with ``skip``, stop after this many skipped batches.
        device: ``cpu`` or ``cuda``.

    Integers have stated ranges (``RANGES``): ``iterations``, ``eval_every`` and
    ``log_every`` 1 to 10,000,000, ``warmup``, ``patience`` and ``max_skips`` 0 to
    10,000,000, ``batch_size`` 1 to 1,000,000, ``val_size`` 1 to 10^9, ``seed`` 0 to
    2**63 - 1.
    """

    iterations: int = 3000
    batch_size: int = 2048
    lr: float = 3e-3
    seed: int = 0
    schedule: str = "cosine"
    min_lr_ratio: float = 0.01
    warmup: int = 0
    clip_grad: float = 0.0
    eval_every: int = 250
    log_every: int = 25
    tensorboard: bool = False
    val_size: int = 20_000
    patience: int = 0
    on_nonfinite: str = "stop"
    max_skips: int = 100
    device: str = "cpu"
    RANGES: ClassVar[dict] = TRAIN_RANGES

    def __post_init__(self) -> None:
        check_ranges(self, "train", self.RANGES)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"train.lr must be positive and finite, got {self.lr}")
        if not (self.clip_grad >= 0 and math.isfinite(self.clip_grad)):
            raise ConfigError(f"train.clip_grad must be >= 0, got {self.clip_grad}")
        if self.schedule not in ("constant", "cosine"):
            raise ConfigError(f"train.schedule must be 'constant' or 'cosine', got "
                              f"{self.schedule!r}")
        if self.on_nonfinite not in ("stop", "skip"):
            raise ConfigError(f"train.on_nonfinite must be 'stop' or 'skip', got "
                              f"{self.on_nonfinite!r}")
        if not 0 < self.min_lr_ratio <= 1:
            raise ConfigError(f"train.min_lr_ratio must lie in (0, 1], got {self.min_lr_ratio}")
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"train.device must be 'cpu' or 'cuda', got {self.device!r}")


@dataclass(frozen=True)
class RunConfig:
    """A whole run: data, task, model and training."""

    data: DataConfig = field(default_factory=DataConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    model: ModelSpec = field(default_factory=ModelSpec)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, values: dict) -> RunConfig:
        """The inverse of ``to_dict`` (checked; the ``[task]`` table is read by its kind's
        class, so that a registered kind's own options are read too)."""
        if not (isinstance(values, dict) and isinstance(values.get("task"), dict)):
            return from_dict(cls, values, "")
        task = TaskConfig.from_dict(values["task"], "task")
        rest = from_dict(cls, {k: v for k, v in values.items() if k != "task"}, "")
        return dataclasses.replace(rest, task=task)


def _plain(value: object) -> object:
    """TOML-ready data: tuples to lists, ``None`` dropped (TOML has no null)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def read_values(path: str | Path) -> dict:
    """The table of a TOML configuration file, its checksum line verified when it has one.

    Raises:
        ConfigError: the file is missing, not UTF-8 TOML, or does not match its checksum;
            the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such configuration file")
    raw = path.read_bytes()
    first, _, rest = raw.partition(b"\n")
    prefix = CHECKSUM_LINE.encode()
    edited = first.startswith(prefix) and first[len(prefix):].strip() != \
        hashlib.sha256(rest).hexdigest().encode()
    try:
        values = tomllib.loads(raw.decode())
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path}: not UTF-8 text ({error.reason} at byte {error.start})"
                          ) from None
    except tomllib.TOMLDecodeError as error:
        hint = " (it was changed since flowbelief wrote it: its checksum does not match)" \
            if edited else ""
        raise ConfigError(f"{path}: not valid TOML ({error}){hint}") from None
    if not values:
        raise ConfigError(f"{path}: holds no settings (empty, or only comments)"
                          + (" and was changed since flowbelief wrote it" if edited else ""))
    if edited:
        warnings.warn(EditedConfigWarning(
            f"{path}: changed since flowbelief wrote it (its checksum line does not match); "
            "using it as it reads now (delete its first line to silence this)"), stacklevel=2)
    return values


class EditedConfigWarning(UserWarning):
    """A run's ``config.toml`` was changed after flowbelief wrote it; it is used as edited."""


def load_config(path: str | Path) -> RunConfig:
    """Read and check a TOML run configuration (an edited one with an
    ``EditedConfigWarning``)."""
    values = read_values(path)
    try:
        return RunConfig.from_dict(values)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def relevant(config: RunConfig) -> dict:
    """``config.to_dict()`` without the keys its model kind and task kind do not use, where
    they hold their defaults (a value set on purpose is kept, so the file reads back
    equal)."""
    values = config.to_dict()
    defaults = RunConfig(model=ModelSpec(kind=config.model.kind)).to_dict()["model"]
    model = values["model"]

    def prune(section: str, keep: set[str] | None) -> None:
        table = model.get(section)
        if not isinstance(table, dict):
            return
        for key in list(table):
            if (keep is None or key not in keep) and table[key] == defaults[section].get(key):
                del table[key]
        if not table:
            del model[section]

    kind = registry.kind(config.model.kind)
    if not kind.learned:
        for section in ("conditioner", "flow", "inputs"):
            prune(section, None)
    else:
        prune("conditioner", set(CONDITIONER_OPTIONS[config.model.conditioner.kind]))
        if config.model.kind not in ("flow", "gap-flow"):
            prune("flow", None)
        else:
            unused = {"maf": {"bins", "signal", "signal_hidden"},
                      "nsf": {"signal", "signal_hidden"},
                      "unaf": {"bins"}}.get(config.model.flow.family, set())
            prune("flow", set(defaults["flow"]) - unused)
    if not model.get("options"):
        model.pop("options", None)
    task, task_defaults = values["task"], TaskConfig(kind=config.task.kind).to_dict()
    unused = set(task) - {"kind", *type(config.task).options()}
    for key in unused:
        if task[key] == task_defaults.get(key):
            del task[key]
    return values


def save_config(config: RunConfig, path: str | Path) -> Path:
    """Write ``config`` as TOML under a checksum line, atomically (``relevant`` keys)."""
    path = Path(path)
    body = tomli_w.dumps(relevant(config)).encode()
    with atomic_path(path) as tmp:
        tmp.write_bytes(CHECKSUM_LINE.encode() + hashlib.sha256(body).hexdigest().encode()
                        + b"\n" + body)
    return path


def merge(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` applied recursively (tables merge, values replace)."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out
