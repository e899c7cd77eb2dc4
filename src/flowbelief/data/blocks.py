"""Task data streamed from an HDF5 file larger than memory, with a bounded block cache.

The file is read in *blocks* of ``block_trajectories`` consecutive trajectories (10,000 by
default, the simulator's blocks). Each block is split by trajectory on its own (a seeded
permutation of the block, ``block_split``), so the split needs no index over the whole
file; a block's part becomes an ordinary ``TaskData`` when it is needed, and at most
``cache_blocks`` of them are held (least recently used first out). Pair ``p`` of the
streamed data is pair ``p`` of ``build_task`` on the concatenated parts, so
``BlockTaskData.batch(index)`` equals ``TaskData.batch(index)`` for every index.

Sampling. Uniform pairs over the whole file would touch almost every block at every step.
``draw`` therefore draws batches from a *window* of ``cache_blocks`` blocks that slides
by one block every ``round_iterations`` steps along a seeded random stream of blocks (a
function of ``(seed, round)``: resuming needs no extra state; one block is read per round),
and the pairs within it come uniformly from the training generator. Every pair is equally
likely over a pass, but consecutive batches share blocks: with many blocks, raise
``cache_blocks`` for better mixing. When the whole file fits in the cache the window is
the whole file and ``draw`` draws exactly what in-memory training draws.

Memory: the cache (``cache_blocks`` block parts, about 10-15 MB per 10,000 history-task
trajectories) plus the block being read ahead (``prefetch``), plus the per-block pair
counts; it does not grow with the file.
"""

from __future__ import annotations

__all__ = ["PARTS", "BlockTaskData", "block_split", "part_sizes", "read_part"]

import dataclasses
import math
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from flowbelief.data.hdf5 import TrajectoryFile
from flowbelief.data.inputs import InputConfig
from flowbelief.data.tasks import (
    Batch,
    NoPairsError,
    Standardizer,
    TaskConfig,
    TaskData,
    build_task,
    fit_inputs,
    standardizer_from_moments,
)
from flowbelief.data.trajectories import (
    BLOCK_TRAJECTORIES,
    TrajectoryDataset,
    concatenate,
    split_cuts,
)

PARTS = ("train", "val", "test")


def block_split(count: int, fractions: Sequence[float], seed: int, block: int,
                part: int) -> np.ndarray:
    """Sorted local indices of the trajectories of ``part`` in block ``block`` of ``count``.

    A seeded permutation of the block (seed ``[seed, block]``) cut at the fractions, like
    ``TrajectoryDataset.split`` does for a whole dataset.
    """
    order = np.random.default_rng([int(seed), int(block)]).permutation(count)
    return np.sort(np.split(order, split_cuts(count, fractions))[part])


def part_sizes(count: int, fractions: Sequence[float],
               block: int = BLOCK_TRAJECTORIES) -> tuple[int, ...]:
    """How many of ``count`` trajectories each part of the per-block split holds (no read)."""
    def sizes(n: int) -> np.ndarray:
        return np.diff(np.concatenate([[0], split_cuts(n, fractions), [n]]))

    full, rest = divmod(int(count), int(block))
    total = full * sizes(block) + (sizes(rest) if rest else 0)
    return tuple(int(t) for t in total)


def _part_index(part: str) -> int:
    if part not in PARTS:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")
    return PARTS.index(part)


def read_part(path: str | Path | TrajectoryFile, fractions: Sequence[float], seed: int,
              part: str, task: TaskConfig | None = None, max_pairs: int | None = None,
              block_trajectories: int = BLOCK_TRAJECTORIES) -> TrajectoryDataset:
    """The trajectories of the streamed split's ``part``, in memory (validation, test).

    Args:
        path: the file, or an open ``TrajectoryFile`` (left open).
        task, max_pairs: stop reading blocks (in file order) once the part's trajectories
            so far yield at least ``max_pairs`` pairs of ``task``.
    """
    index = _part_index(part)
    out, pairs = [], 0
    opened = isinstance(path, TrajectoryFile)
    with nullcontext(path) if opened else TrajectoryFile(path) as f:
        for b, start in enumerate(range(0, len(f), block_trajectories)):
            keep = block_split(min(block_trajectories, len(f) - start), fractions, seed, b,
                               index)
            if not len(keep):
                continue
            out.append(f.read(start, start + block_trajectories).subset(keep))
            if max_pairs is not None and task is not None:
                try:
                    pairs += len(build_task(out[-1], task))
                except NoPairsError:
                    pass
                if pairs >= max_pairs:
                    break
    if not out:
        raise NoPairsError(f"{f.path}: the {part} part of the split {list(fractions)} is "
                           "empty")
    return concatenate(out)


class _Moments:
    """Running count, mean and sum of squared deviations (Chan et al.'s pairwise update)."""

    def __init__(self, width: int) -> None:
        self.n, self.mean, self.m2 = 0, np.zeros(width), np.zeros(width)

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, np.float64).reshape(len(values), -1)
        k = len(values)
        if k == 0:
            return
        mean = values.mean(axis=0)
        m2 = ((values - mean) ** 2).sum(axis=0)
        n = self.n + k
        delta = mean - self.mean
        self.mean = self.mean + delta * k / n
        self.m2 = self.m2 + m2 + delta**2 * self.n * k / n
        self.n = n

    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


class BlockTaskData:
    """The pairs of a task on (a split part of) an HDF5 file, read block by block.

    Args:
        path: a flowbelief trajectory file (``datasets.save``, ``simulate --chunked``).
        config: the task (resolved for the file's columns when opening: an empty target
            becomes the file's default target, as ``build_task`` does in memory).
        fractions, split_seed, part: the per-block split and which part (``train``,
            ``val``, ``test``); ``fractions = None`` takes every trajectory.
        cache_blocks: at most this many block parts in memory (>= 1).
        block_trajectories: trajectories per block.
        round_iterations: training steps per sampling window (see the module docstring).
        prefetch: read the block that enters the next window in a background thread
            while this round trains (one block beyond ``cache_blocks`` in memory, and a
            second malloc arena: measured here +15-50 MB of peak memory and no gain when
            the model, not the data, sets the pace; it helps when block reads show up).

    Opening verifies the file (``TrajectoryFile``: its seal, one pass over the file) and
    reads it once, block by block, to count the pairs of every block and to collect the
    moments ``fit_standardizer`` needs. ``trajectories`` and ``skipped`` count the part's
    trajectories and those that give no pair (as ``TaskData.skipped``); ``circular`` holds
    the target's circular dimensions (as ``TaskData.circular``, from the file's metadata).

    Raises:
        DatasetError: the file cannot be used, the target names a column it lacks, a block
            has values beyond float32's range, or the part yields no pair.
    """

    def __init__(self, path: str | Path, config: TaskConfig,
                 fractions: Sequence[float] | None = None, split_seed: int = 0,
                 part: str = "train", cache_blocks: int = 8,
                 block_trajectories: int = BLOCK_TRAJECTORIES, round_iterations: int = 50,
                 prefetch: bool = False) -> None:
        if cache_blocks < 1 or block_trajectories < 1 or round_iterations < 1:
            raise ValueError("cache_blocks, block_trajectories and round_iterations must be "
                             f"positive, got {cache_blocks}, {block_trajectories}, "
                             f"{round_iterations}")
        self.path = Path(path)
        self.fractions = None if fractions is None else tuple(float(f) for f in fractions)
        self.split_seed = int(split_seed)
        self.part = _part_index(part)
        self.cache_blocks = int(cache_blocks)
        self.block_trajectories = int(block_trajectories)
        self.round_iterations = int(round_iterations)
        self._file = TrajectoryFile(self.path)
        try:
            template = self._file.template()
            self.config = config.resolved(template)
            self.circular = self.config.circular_dims(template.angles)
        except BaseException:
            self._file.close()
            raise
        self._cache: OrderedDict[int, TaskData] = OrderedDict()
        self.loads = 0  # blocks read since opening (for benchmarks and tests)
        self._windows: dict[tuple[int, int], np.ndarray] = {}
        self.prefetch = bool(prefetch)
        self._pending: dict = {}
        self._executor = None
        try:
            self._scan()
        except BaseException:
            self._file.close()
            raise

    # --- opening ----------------------------------------------------------------------
    def _scan(self) -> None:
        counts = []
        obs = targets = times = None
        clock = _Moments(1)  # the times of every point (imported data's time feature)
        template = None
        self.trajectories = self.skipped = 0
        for b in range(self.num_blocks):
            dataset = self._block_dataset(b)
            if dataset is None:
                counts.append(0)
                continue
            self.trajectories += len(dataset)
            if obs is None:
                obs = _Moments(dataset.observations.shape[1])
            # every point of the part, as ``TaskData.fit_standardizer`` takes them in memory
            obs.add(dataset.observations)
            clock.add(dataset.times)
            try:
                data = build_task(dataset, self.config)
            except NoPairsError:  # other errors (float32 range, say) are the file's problem
                counts.append(0)
                self.skipped += len(dataset)
                continue
            if template is None:
                template = data
                targets, times = _Moments(data.target_dim), _Moments(1)
                derived: dict[str, _Moments] = {}
            targets.add(data.targets.double().numpy())
            times.add(data.target_time)
            if data.config.sequence:  # the derived inputs' values (flowbelief.data.inputs)
                first = np.zeros(dataset.num_points, bool)
                first[dataset.offsets[:-1][dataset.lengths > 0]] = True
                for name, values in data.input_values(first,
                                                      dataset.observation_names).items():
                    derived.setdefault(name, _Moments(values.shape[1])).add(values)
            self.skipped += data.skipped
            counts.append(len(data))
            if len(self._cache) < self.cache_blocks:
                self._cache[b] = data
        if template is None:
            raise NoPairsError(f"{self.path}: the {PARTS[self.part]} part yields no "
                               f"{self.config.kind} pair")
        self.block_pairs = np.asarray(counts, np.int64)
        self.cumulative = np.concatenate([[0], np.cumsum(self.block_pairs)])
        # the shapes only: holding the first block would put one block beyond the cache bound
        self._shape = (template.target_dim, template.feature_dim, template.query_dim,
                       template.observation_dim, template.feature_names)
        self._moments = (obs, targets, times, clock)
        self._derived = derived

    @property
    def file(self) -> TrajectoryFile:
        """The open (verified) file the pairs are read from."""
        return self._file

    @property
    def num_blocks(self) -> int:
        """The number of blocks in the file."""
        return math.ceil(len(self._file) / self.block_trajectories)

    def _block_dataset(self, b: int) -> TrajectoryDataset | None:
        start = b * self.block_trajectories
        block = self._file.read(start, start + self.block_trajectories)
        if self.fractions is None:
            return block
        keep = block_split(len(block), self.fractions, self.split_seed, b, self.part)
        return block.subset(keep) if len(keep) else None

    # --- the TaskData interface -------------------------------------------------------
    def __len__(self) -> int:
        return int(self.cumulative[-1])

    @property
    def target_dim(self) -> int:
        """``D``, the target's length."""
        return self._shape[0]

    @property
    def feature_dim(self) -> int:
        """``F``, the features per context point."""
        return self._shape[1]

    @property
    def query_dim(self) -> int:
        """``Q``, the query's length (0: none)."""
        return self._shape[2]

    @property
    def observation_dim(self) -> int:
        """The observation's length (0 for the temporal task)."""
        return self._shape[3]

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The names of the ``F`` context features."""
        return self._shape[4]

    def fit_standardizer(self, *, inputs: InputConfig | None = None) -> Standardizer:
        """The published standardization from the moments gathered while opening; with
        ``inputs``, also the maps of the inputs a model derives (as
        ``TaskData.fit_standardizer``)."""
        obs, targets, times, clock = self._moments
        imported = self._file.metadata.get("layout") == "imported"
        clock_moments = (float(clock.mean[0]), float(clock.std()[0]))
        base = standardizer_from_moments(
            self.config, self.feature_dim, self.query_dim, self._file.observation_names,
            observations=(obs.mean, obs.std()), targets=(targets.mean, targets.std()),
            target_time=(float(times.mean[0]), float(times.std()[0])),
            times=clock_moments if imported else None, circular=self.circular)
        if inputs is None or not self.config.sequence:
            return base
        return fit_inputs(base, inputs, {k: (m.mean, m.std()) for k, m in self._derived.items()},
                          clock_moments)

    def _load(self, b: int) -> TaskData:
        # the cache holds the pairs only, not the block's trajectories
        return dataclasses.replace(build_task(self._block_dataset(b), self.config), dataset=None)

    def block(self, b: int) -> TaskData:
        """Block ``b``'s pairs (from the cache, a finished prefetch, or read and cached)."""
        if b in self._cache:
            self._cache.move_to_end(b)
            return self._cache[b]
        if self.block_pairs[b] == 0:
            raise IndexError(f"block {b} has no pair")
        pending = self._pending.pop(b, None)
        data = pending.result() if pending is not None else self._load(b)
        self.loads += 1
        self._cache[b] = data
        while len(self._cache) > self.cache_blocks:
            self._cache.popitem(last=False)
        return data

    def batch(self, index: torch.Tensor | np.ndarray | None = None) -> Batch:
        """Gather pairs ``index`` into a padded ``Batch``, as ``TaskData.batch`` does."""
        if index is None:
            index = torch.arange(len(self))
        index = torch.as_tensor(index, dtype=torch.long)
        flat = index.numpy()
        if flat.size and (flat.min() < 0 or flat.max() >= len(self)):
            raise IndexError(f"pair indices out of range for {len(self)} pairs")
        blocks = np.searchsorted(self.cumulative, flat, side="right") - 1
        pieces = []
        for b in np.unique(blocks):
            where = np.nonzero(blocks == b)[0]
            pieces.append((int(b), where,
                           self.block(int(b)).batch(flat[where] - self.cumulative[b])))
        if len(pieces) == 1:
            return pieces[0][2]  # one block: its batch is the batch
        width = max((p.context.shape[1] for _, _, p in pieces), default=1)
        n = len(flat)
        context = torch.zeros(n, width, self.feature_dim)
        lengths = torch.zeros(n, dtype=torch.long)
        target = torch.zeros(n, self.target_dim)
        query = None if self.query_dim == 0 else torch.zeros(n, self.query_dim)
        sequence = torch.zeros(n, dtype=torch.long)
        target_time = torch.zeros(n, dtype=torch.float64)
        blocks_total = len(self.block_pairs)
        for b, where, piece in pieces:
            at = torch.as_tensor(where)
            context[at, : piece.context.shape[1]] = piece.context
            lengths[at] = piece.lengths
            target[at] = piece.target
            if query is not None:
                query[at] = piece.query
            # a block's sequence ids are its own start rows: make them unique across blocks
            sequence[at] = piece.sequence * blocks_total + b
            target_time[at] = piece.target_time
        return Batch(context, lengths, query, target, sequence, target_time)

    def window(self, iteration: int, seed: int) -> np.ndarray:
        """The blocks batches are drawn from at ``iteration`` (sorted, at most
        ``cache_blocks``).

        A seeded endless stream of blocks (successive random permutations of the blocks
        that have pairs) is read through a sliding window of ``cache_blocks`` entries that
        moves one entry every ``round_iterations`` steps: one block is read per round, and
        every block spends about ``cache_blocks`` rounds in the window per pass.
        """
        filled = np.nonzero(self.block_pairs)[0]
        if len(filled) <= self.cache_blocks:
            return filled
        r = iteration // self.round_iterations
        key = (r, int(seed))
        if key in self._windows:
            return self._windows[key]
        entries = np.arange(r, r + self.cache_blocks)
        count = len(filled)
        perms = {p: np.random.default_rng([int(seed), 7919, int(p)]).permutation(filled)
                 for p in np.unique(entries // count)}
        blocks = np.unique([perms[p][i] for p, i in zip(entries // count, entries % count,
                                                         strict=True)])
        if len(self._windows) >= 4:
            self._windows.clear()
        self._windows[key] = blocks
        return blocks

    def draw(self, batch_size: int, iteration: int, generator: torch.Generator,
               seed: int = 0) -> torch.Tensor:
        """``[batch_size]`` random pair indices for training step ``iteration``.

        Uniform over the window's pairs (``window``); with the whole file in the window,
        exactly ``torch.randint(len(self), (batch_size,), generator=generator)``.
        """
        blocks = self.window(iteration, seed)
        if len(blocks) == np.count_nonzero(self.block_pairs):
            return torch.randint(len(self), (batch_size,), generator=generator)
        if self.prefetch and iteration % self.round_iterations == 0:
            self._prefetch(self.window(iteration + self.round_iterations, seed), blocks)
        sizes = self.block_pairs[blocks]
        local = torch.randint(int(sizes.sum()), (batch_size,), generator=generator).numpy()
        starts = np.concatenate([[0], np.cumsum(sizes)])
        which = np.searchsorted(starts, local, side="right") - 1
        return torch.as_tensor(self.cumulative[blocks[which]] + local - starts[which])

    def sample(self, batch_size: int, iteration: int, generator: torch.Generator,
               seed: int = 0) -> torch.Tensor:
        """Deprecated: the name of ``draw`` before 0.2."""
        warnings.warn("BlockTaskData.sample is deprecated and will be removed in flowbelief "
                      "0.3; use draw", DeprecationWarning, stacklevel=2)
        return self.draw(batch_size, iteration, generator, seed=seed)

    def _prefetch(self, blocks: np.ndarray, current: np.ndarray) -> None:
        """Start reading the blocks of the next window that are not in memory (a
        background thread: the read overlaps the training steps of this round); drop
        reads that neither window needs."""
        now = set(current.tolist())
        wanted = set(blocks.tolist()) - now  # the current window's blocks load anyway
        for b in [b for b in self._pending if b not in wanted | now]:
            self._pending.pop(b).cancel()

        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1,
                                                thread_name_prefix="flowbelief-prefetch")
        for b in sorted(wanted):
            if b not in self._cache and b not in self._pending:
                self._pending[b] = self._executor.submit(self._load, b)

    def close(self) -> None:
        """Stop prefetching, close the file and drop the cache."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        self._pending.clear()
        self._file.close()
        self._cache.clear()
