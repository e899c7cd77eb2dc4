"""The kinematic bicycle model of the paper and its noisy position observations.

State per trajectory: ``(x, y, theta, v, phi, psi)`` with time ``t`` kept alongside. One step
(``dt`` seconds), as in the published code::

    x'     = x + dt * v * cos(theta)
    y'     = y + dt * v * sin(theta)
    theta' = theta + dt * v * tan(phi) / L          (paper text: theta + dt * v * phi)
    v'     = v + N(0, sigma_v^2)
    phi'   = phi + s * dt * c1 * cos(c2 * t) + N(0, sigma_phi^2)
    t'     = t + dt

``s`` is +1 for the unimodal scenario. For the bimodal scenario, while ``t < switch_time``
(``t`` accumulated by repeated ``+ dt``) ``s = +1`` and ``psi`` is redrawn from {-1, +1} at
every step; afterwards ``s = psi``, frozen at its last draw. The paper-text variant draws a
continuous ``psi ~ U[-1, 1]`` once at the switch and uses ``theta' = theta + dt * v * phi``.

Each state (the initial one included) is kept independently with probability ``keep_prob``;
kept points get an observation ``(x, y) + N(0, obs_sigma^2 I)``.

References:
    Delecki, Kruse, Schlichting, Kochenderfer. Deep Normalizing Flows for State Estimation.
"""

from __future__ import annotations

__all__ = [
    "STATE_NAMES",
    "block_size",
    "merge_parts",
    "nominal_trajectory",
    "num_blocks",
    "part_blocks",
    "simulate",
    "simulate_blocks",
    "simulate_file",
    "simulate_states",
]

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from flowbelief.data.simulated import in_processes, write_blocks
from flowbelief.data.trajectories import BLOCK_TRAJECTORIES, TrajectoryDataset, concatenate
from flowbelief.vehicle.model import VehicleConfig, VehicleModel

STATE_NAMES = ("x", "y", "theta", "v", "phi", "psi")
CHUNK = BLOCK_TRAJECTORIES  # trajectories per independent random stream (results do not
# depend on batching)
BLOCK_STATES = 2_000_000  # at most this many states per block (long trajectories: fewer per block)
MAX_POINTS = 1_000_000_000  # expected kept points of one simulation (about 70 GB of arrays)
MAX_FILE_POINTS = 100_000_000_000  # ... of one simulation written block by block to a file
GENERATOR = "flowbelief.vehicle.simulator.simulate"  # metadata["generator"] of simulated files
OLD_GENERATOR = "flowbelief.dynamics.simulate"  # ... of files of earlier versions (still read)


def simulate_states(
    config: VehicleConfig, n: int, rng: np.random.Generator, branch: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Roll out ``n`` trajectories, every state kept.

    ``branch`` (bimodal only) fixes ``psi`` after the switch instead of drawing it.

    Returns:
        times ``(steps + 1,)`` and states ``(n, steps + 1, 6)`` in the order of ``STATE_NAMES``.
    """
    steps = config.steps
    states = np.empty((n, steps + 1, len(STATE_NAMES)))
    x = np.full(n, config.x0)
    y = np.full(n, config.y0)
    theta = np.full(n, config.theta0)
    v = np.full(n, config.v0)
    phi = np.full(n, config.phi0)
    psi = np.ones(n)
    bimodal = config.scenario == "bimodal"
    paper = config.variant == "paper-text"
    model = VehicleModel(config)
    switched = False
    for k in range(steps + 1):
        states[:, k] = np.stack([x, y, theta, v, phi, psi], axis=1)
        if k == steps:
            break
        t = model.times[k]
        if bimodal and paper and not switched and t >= config.switch_time:
            psi = np.full(n, float(branch)) if branch is not None else rng.uniform(-1, 1, n)
            switched = True
        elif bimodal and not paper and t < config.switch_time:
            psi = np.full(n, float(branch)) if branch is not None else \
                rng.choice(np.array([-1.0, 1.0]), n)
        x, y, theta, v, phi = np.moveaxis(
            model.transition(np.stack([x, y, theta, v, phi], axis=-1), k, psi), -1, 0)
        phi = phi + (rng.normal(0.0, config.sigma_phi, n) if config.sigma_phi else 0)
        v = v + (rng.normal(0.0, config.sigma_v, n) if config.sigma_v else 0.0)
    return model.times.copy(), states


def _check_counts(n: object, seed: object) -> None:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"the number of trajectories must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


def _check_points(config: VehicleConfig, n: int, limit: float, what: str) -> None:
    expected = n * (config.steps + 1) * config.keep_prob
    if expected > limit:
        raise ValueError(f"{n:,} trajectories would keep about {expected:.3g} points; at most "
                         f"{limit:.0e} {what}")


def block_size(config: VehicleConfig | None = None) -> int:
    """Trajectories per independent block: ``CHUNK`` (10,000), fewer for trajectories of
    more than 199 steps (at most ``BLOCK_STATES`` states per block)."""
    if config is None:
        return CHUNK
    return max(1, min(CHUNK, BLOCK_STATES // (config.steps + 1)))


def num_blocks(n: int, config: VehicleConfig | None = None) -> int:
    """How many independent blocks of ``block_size(config)`` trajectories ``n`` make."""
    return -(-int(n) // block_size(config))


def part_blocks(n: int, part: int, parts: int, config: VehicleConfig | None = None) -> range:
    """The blocks of part ``part`` (0-based) of ``parts``: contiguous, as even as can be."""
    if not (isinstance(parts, int) and parts >= 1 and isinstance(part, int)
            and 0 <= part < parts):
        raise ValueError(f"part must satisfy 0 <= part < parts, got part {part} of {parts}")
    blocks = num_blocks(n, config)
    return range(part * blocks // parts, (part + 1) * blocks // parts)


def simulation_metadata(config: VehicleConfig, n: int, seed: int) -> dict:
    """The metadata a simulated dataset carries (the whole dataset, not one block)."""
    return {"generator": GENERATOR, "seed": int(seed), "n": int(n),
            "vehicle": config.to_dict()}


def simulate_blocks(
    config: VehicleConfig, n: int, seed: int = 0, blocks: range | None = None
) -> Iterator[TrajectoryDataset]:
    """Simulate ``n`` trajectories block by block (``block_size(config)`` each, the last one
    shorter).

    Block ``b`` comes from child ``b`` of ``np.random.SeedSequence(seed)``, so any block
    can be made alone, in any process, with the same bits: concatenating all blocks gives
    ``simulate(config, n, seed)``.

    Args:
        blocks: which blocks to make (default all ``num_blocks(n, config)``), e.g.
            ``part_blocks``.

    Yields:
        One ``TrajectoryDataset`` per block, in block order.

    Raises:
        ValueError: bad counts, or states that overflow (too extreme vehicle parameters).
    """
    _check_counts(n, seed)
    chunk = block_size(config)
    total = num_blocks(n, config)
    blocks = range(total) if blocks is None else blocks
    if len(blocks) and (blocks[0] < 0 or blocks[-1] >= total):
        raise ValueError(f"blocks {blocks} out of range for {total} blocks")
    metadata = simulation_metadata(config, n, seed)
    for b in blocks:
        count = min(chunk, n - b * chunk)
        # child b of SeedSequence(seed), made alone (what ``spawn`` gives as its b-th child)
        child = np.random.SeedSequence(int(seed), spawn_key=(b,))
        rng = np.random.Generator(np.random.PCG64(child))
        with np.errstate(over="ignore", invalid="ignore"):
            times, states = simulate_states(config, count, rng)
        if not np.isfinite(states).all():
            raise ValueError("the simulated states overflowed to infinity or NaN: the vehicle "
                             f"parameters are too extreme ({_extremes(config)})")
        kept = rng.random(states.shape[:2]) < config.keep_prob
        rows, cols = np.nonzero(kept)  # row-major: trajectory by trajectory, time increasing
        kept_states = states[rows, cols]
        obs = kept_states[:, :2] + (
            rng.normal(0.0, config.obs_sigma, (len(rows), 2)) if config.obs_sigma else 0.0
        )
        offsets = np.concatenate([[0], np.cumsum(kept.sum(axis=1))]).astype(np.int64)
        yield TrajectoryDataset(times=times[cols], states=kept_states, observations=obs,
                                offsets=offsets, state_names=STATE_NAMES,
                                observation_names=("obs_x", "obs_y"), metadata=metadata)


def simulate(
    config: VehicleConfig,
    n: int,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> TrajectoryDataset:
    """Simulate ``n`` trajectories with random keeping and noisy observations.

    Trajectories are generated in blocks of 10,000 (fewer for trajectories of more than 199
    steps), each from its own child of ``np.random.SeedSequence(seed)``, so the result
    depends only on ``(config, n, seed)`` (see ``simulate_blocks``; ``simulate_file``
    writes large datasets block by block). In memory at most ``MAX_POINTS`` kept points.

    Args:
        config: the vehicle and observation parameters.
        n: number of trajectories (>= 1).
        seed: the random seed.
        progress: called with the number of trajectories finished after each block.

    Returns:
        A ``TrajectoryDataset`` with states ``(N, 6)`` and observations ``(N, 2)`` at the
        ``N`` kept points.
    """
    _check_counts(n, seed)
    _check_points(config, n, MAX_POINTS, "in one simulation in memory")
    parts = []
    for block in simulate_blocks(config, n, seed):
        parts.append(block)
        if progress is not None:
            progress(len(block))
    return concatenate(parts, metadata=simulation_metadata(config, n, seed))


def simulate_file(
    config: VehicleConfig,
    n: int,
    path: str | Path,
    seed: int = 0,
    part: tuple[int, int] = (0, 1),
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> Path:
    """Simulate straight into an HDF5 file, a few blocks in memory at a time (atomic write,
    sealed and checksummed like ``datasets.save``).

    With ``part = (i, k)`` only the ``i``-th of ``k`` contiguous groups of blocks is made
    (``part_blocks``), so ``k`` processes or machines can share the work;
    ``merge_parts`` joins their files into the file one process writes. At most
    ``MAX_FILE_POINTS`` kept points in the whole simulation.

    Args:
        workers: simulate blocks in this many processes (the file is the same bits); at
            most ``2 * workers`` blocks are in memory.

    Returns:
        ``path``.
    """
    _check_counts(n, seed)
    _check_points(config, n, MAX_FILE_POINTS, "in one simulation written to a file")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    index, parts = part
    blocks = part_blocks(n, index, parts, config)
    metadata = simulation_metadata(config, n, seed)
    if parts > 1:
        metadata["part"] = [index, parts]
        metadata["blocks"] = [blocks.start, blocks.stop]
    if not len(blocks):
        raise ValueError(f"part {index} of {parts} has no block: {n} trajectories make only "
                         f"{num_blocks(n, config)} blocks of {block_size(config)}; use fewer "
                         "parts")
    if workers == 1:
        made = simulate_blocks(config, n, seed, blocks)
    else:
        made = in_processes(_one_block, ((config, n, seed, b) for b in blocks), workers)
    return write_blocks(path, metadata, made, progress)


def _one_block(config: VehicleConfig, n: int, seed: int, block: int) -> TrajectoryDataset:
    return next(simulate_blocks(config, n, seed, range(block, block + 1)))


def merge_parts(paths: list[str | Path], out: str | Path) -> Path:
    """Join the part files of ``simulate_file`` (any order) into the one-process file.

    Every part is verified when it is opened (``TrajectoryFile``), and the output is sealed
    and checksummed like any flowbelief file.

    Raises:
        ValueError: parts of different simulations, missing or duplicate parts.
    """
    # here: data.hdf5 imports torch (via files), and --help's vehicle options import this module
    from flowbelief.data.hdf5 import TrajectoryFile, TrajectoryWriter

    infos = []
    for path in paths:
        with TrajectoryFile(path) as f:
            meta = f.metadata
        if "part" not in meta or "blocks" not in meta:
            raise ValueError(f"{path}: not a part file of flowbelief simulate --part")
        infos.append((meta["part"], meta, Path(path)))
    infos.sort(key=lambda item: item[0][0])
    first = _simulation_of(infos[0][1])
    parts = infos[0][0][1]
    for (_, count), meta, path in infos:
        if count != parts or _simulation_of(meta) != first:
            raise ValueError(f"{path}: a part of another simulation than {infos[0][2]}")
    found = [index for (index, _), _, _ in infos]
    if found != list(range(parts)):
        missing = sorted(set(range(parts)) - set(found))
        raise ValueError(f"need parts 0..{parts - 1} exactly once; got {found}"
                         + (f" (missing {missing})" if missing else ""))
    try:  # read as many trajectories at a time as the simulation made per block
        step = block_size(VehicleConfig.from_dict(first["vehicle"]))
    except (KeyError, TypeError, ValueError):
        step = CHUNK
    with TrajectoryWriter(out, first) as writer:
        for _, _, path in infos:
            with TrajectoryFile(path) as f:
                for start in range(0, len(f), step):
                    writer.append(f.read(start, start + step))
    return Path(out)


def _simulation_of(part_metadata: dict) -> dict:
    """A part file's metadata less its part and blocks: the whole simulation's (the
    generator's name of earlier versions read as the current one)."""
    meta = {k: v for k, v in part_metadata.items() if k not in ("part", "blocks")}
    if meta.get("generator") == OLD_GENERATOR:
        meta["generator"] = GENERATOR
    return meta


def _extremes(config: VehicleConfig) -> str:
    """The three parameters of largest magnitude, for an overflow message."""
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
              if isinstance(getattr(config, f.name), float)}
    worst = sorted(values, key=lambda k: -abs(values[k]))[:3]
    return ", ".join(f"{k} = {values[k]:g}" for k in worst)


def nominal_trajectory(
    config: VehicleConfig | None = None, branch: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The noise-free trajectory of ``config`` (bimodal: the branch with ``psi = branch``).

    Returns:
        times ``(steps + 1,)`` and states ``(steps + 1, 6)``.
    """
    config = (config or VehicleConfig()).noise_free()
    times, states = simulate_states(config, 1, np.random.default_rng(0), branch=branch)
    return times, states[0]
