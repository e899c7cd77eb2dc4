"""The published layout: ``position`` (2, N) and ``time`` (N,) in an HDF5 file, a trajectory
starting wherever time does not increase (read and written sealed, as flowbelief's own)."""

from __future__ import annotations

__all__ = ["load_published", "save_published"]

import os
from pathlib import Path

import h5py
import numpy as np

from flowbelief.data.seal import (
    MAX_POINTS,
    USERBLOCK,
    check_points,
    check_stored,
    checked_dataset,
    open_checked,
    seal,
)
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.data.writing import close_written, discard, failed_write
from flowbelief.files import atomic_path


def load_published(
    path: str | os.PathLike, obs_sigma: float = 0.0, seed: int = 0
) -> TrajectoryDataset:
    """Read the published layout: ``position`` (2, N) and ``time`` (N,).

    A new trajectory starts wherever time does not increase. The positions become the
    states ``(x, y)``; observations are the positions plus ``N(0, obs_sigma^2)`` noise
    (``obs_sigma = 0``: the positions themselves).
    """
    path = Path(path)
    with open_checked(path) as f:
        for name in ("position", "time"):
            if name not in f:
                raise DatasetError(
                    f"{path}: published layout needs datasets 'position' and 'time'; "
                    f"found {sorted(f.keys())}"
                )
        position, time = _checked(path, f)
        try:
            position = np.asarray(position[()], dtype=np.float64)
            time = np.asarray(time[()], dtype=np.float64)
        except (OSError, RuntimeError) as error:
            raise DatasetError(f"{path}: cannot be read ({error})") from None
    starts = np.concatenate([[0], np.nonzero(np.diff(time) <= 0)[0] + 1, [time.shape[0]]])
    states = position.T.copy()
    obs = states + (np.random.default_rng(seed).normal(0, obs_sigma, states.shape)
                    if obs_sigma else 0.0)
    try:
        return TrajectoryDataset(
            times=time, states=states, observations=obs, offsets=starts,
            state_names=("x", "y"), observation_names=("obs_x", "obs_y"),
            metadata={"source": str(path), "layout": "published", "obs_sigma": obs_sigma},
        )
    except DatasetError as error:
        raise DatasetError(f"{path}: {error}") from None


def _checked(path: Path, f: h5py.File) -> tuple[h5py.Dataset, h5py.Dataset]:
    """``position`` and ``time`` of ``f``, checked before they are read: real numbers inside
    the file, of shapes (2, N) and (N,), ``N`` within ``MAX_POINTS``, stored in full."""
    position = checked_dataset(f, path, "position", (2, None))
    time = checked_dataset(f, path, "time", (None,))
    if time.shape != (position.shape[1],):
        raise DatasetError(f"{path}: expected 'position' (2, N) and 'time' (N,), got "
                           f"{position.shape} and {time.shape}")
    check_points(path, "time", time.shape[0], MAX_POINTS, "into memory")
    check_stored(path, "position", position)
    check_stored(path, "time", time)
    return position, time


def save_published(
    dataset: TrajectoryDataset, path: str | os.PathLike, positions: str = "true"
) -> Path:
    """Write the published layout (``position`` (2, N), ``time`` (N,)) atomically.

    The layout marks trajectories only by non-increasing time, so empty trajectories
    vanish and two adjacent trajectories whose times happen to keep increasing merge
    when read back; ``save`` keeps the exact structure.

    Args:
        positions: ``"true"`` for the true positions, ``"observed"`` for the observations.
    """
    if positions not in ("true", "observed"):
        raise ValueError(f"positions must be 'true' or 'observed', got {positions!r}")
    data = dataset.positions() if positions == "true" else dataset.observations[:, :2]
    path = Path(path)
    with atomic_path(path) as tmp:
        f = h5py.File(tmp, "w", userblock_size=USERBLOCK)
        kept = []  # open until the file closes (see flowbelief.data.writing.on_failed_write)
        try:
            kept.append(f.create_dataset("position", data=data.T, chunks=True,
                                         compression="gzip"))
            kept.append(f.create_dataset("time", data=dataset.times, chunks=True,
                                         compression="gzip"))
            f.flush()
        except BaseException as error:
            failed_write(tmp, path, error)
            discard(f)
            raise
        try:
            close_written(f)
        except BaseException as error:
            failed_write(tmp, path, error)
            raise
        seal(tmp)
    return path
