"""What every simulator shares: its blocks made in worker processes (in block order, a
bounded number in flight) and written to a file one at a time."""

from __future__ import annotations

__all__ = ["in_processes", "write_blocks"]

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from flowbelief.data.trajectories import TrajectoryDataset


def in_processes(make: Callable[..., TrajectoryDataset], calls: Iterable[tuple],
                 workers: int) -> Iterator[TrajectoryDataset]:
    """``make(*call)`` for each of ``calls`` on a pool of ``workers`` processes, yielded in
    order, at most ``2 * workers`` in flight (``make`` must be importable by name)."""
    with ProcessPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        for call in calls:
            pending.append(pool.submit(make, *call))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def write_blocks(path: str | Path, metadata: dict, blocks: Iterable[TrajectoryDataset],
                 progress: Callable[[int], None] | None = None) -> Path:
    """Write ``blocks`` to the HDF5 file ``path`` one at a time (atomic, sealed and
    checksummed), calling ``progress`` with each block's number of trajectories."""
    from flowbelief.data.hdf5 import TrajectoryWriter  # here: hdf5 imports torch via files

    with TrajectoryWriter(path, metadata) as writer:
        for block in blocks:
            writer.append(block)
            if progress is not None:
                progress(len(block))
    return Path(path)
