"""Per-pair log-likelihoods of a reference run, kept in its directory for reuse.

``evaluate --against RUN`` scores the reference run (typically the particle filter, which
costs minutes on 100,000 pairs) on the same pairs as the evaluated run. The scores depend
only on the reference's weights and configuration and on the pairs (their contexts, targets
and order: the particle filter's random stream follows the batches), so they are stored as
``RUN/pair-scores/<key>.npz``, ``<key>`` a digest of all of those, and read back by the
next comparison on the same pairs. A cache file that is missing, unreadable, foreign or
of other pairs is ignored (and rewritten); a directory that cannot be written (read-only,
disk full) costs the reuse, never the comparison.
"""

from __future__ import annotations

__all__ = ["CACHE_DIR", "cache_key", "reference_log_prob"]

import hashlib
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from flowbelief.data.tasks import TaskData
from flowbelief.errors import OutputError
from flowbelief.evaluation.scoring import target_log_prob
from flowbelief.files import atomic_path, content_digest
from flowbelief.runs.estimator import TrainedEstimator

CACHE_DIR = "pair-scores"
RUN_FILES = ("config.toml", "model.pt", "standardizer.json")  # what a run's scores depend on


def cache_key(run_dir: str | Path, data: TaskData, device: torch.device | str,
              batch_size: int) -> str:
    """A digest of the run's files, the pairs ``data`` (features, contexts, targets, queries,
    times, order), the device and the scoring batch size."""
    digest = hashlib.sha256()
    for name in RUN_FILES:
        path = Path(run_dir) / name
        digest.update(name.encode() + (path.read_bytes() if path.exists() else b"-"))
    pairs = {"features": data.features, "starts": data.starts, "lengths": data.lengths,
             "targets": data.targets, "query": data.query,
             "target_time": torch.from_numpy(np.ascontiguousarray(data.target_time)),
             "target_index": torch.from_numpy(np.ascontiguousarray(data.target_index)),
             "task": repr(data.config), "device": str(device), "batch_size": batch_size}
    digest.update(content_digest(pairs).encode())
    return digest.hexdigest()[:32]


def _read(path: Path, key: str, count: int) -> np.ndarray | None:
    """The cached scores at ``path`` if it was written for ``key`` and holds ``count`` of them;
    else None (missing, unreadable, foreign or of other pairs)."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            if str(stored["key"]) != key or stored["log_prob"].shape != (count,):
                return None
            return np.array(stored["log_prob"], dtype=np.float64)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def reference_log_prob(estimator: TrainedEstimator, run_dir: str | Path, data: TaskData,
                       device: torch.device | str | None = None,
                       batch_size: int = 8192) -> np.ndarray:
    """``(P,)`` log-likelihoods of the pairs ``data`` under the run in ``run_dir`` (loaded as
    ``estimator``), from its ``pair-scores`` cache where it holds these pairs, else computed
    (``scoring.target_log_prob``) and stored there."""
    device = estimator.device if device is None else device
    key = cache_key(run_dir, data, device, batch_size)
    path = Path(run_dir) / CACHE_DIR / f"{key}.npz"
    cached = _read(path, key, len(data))
    if cached is not None:
        return cached
    scores = target_log_prob(estimator.predict, data, batch_size=batch_size, device=device)
    try:
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, key=np.array(key), log_prob=scores)
    except (OSError, OutputError) as error:
        warnings.warn(f"{run_dir}: its scores on these pairs are not kept for reuse ({error})",
                      stacklevel=2)
    return scores
