"""ETH/UCY release files for the tests: a synthetic release and a tiny hand-written file.

``make_release(root)`` writes ``ROOT/SCENE/{train,val,test}/*.txt`` in the release's own
format (tab-separated ``frame ped_id x y`` rows, floats such as ``780.0 1.0 8.46 3.59``,
sorted by frame but not by pedestrian, frames every 10 from a random multiple of 10).
``release_tracks`` gives the tracks it writes, so that a test knows what must be read.

``HAND_WRITTEN`` is a file small enough to check point by point (``HAND_WRITTEN_TRAJECTORIES``
is what it holds).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

STEP = 10  # frames between annotations
DT = 0.4  # seconds between annotations


@dataclass
class Track:
    """One pedestrian of one file: its id, frames and rounded positions (as written)."""

    ped: int
    frames: np.ndarray  # (L,) increasing multiples of 10 (a gap skips one step)
    xy: np.ndarray  # (L, 2) metres, rounded to the 2 decimals written

    @property
    def gap(self) -> bool:
        return bool(np.any(np.diff(self.frames) > STEP))


def _walk(rng: np.random.Generator, steps: int) -> np.ndarray:
    """``(steps, 2)`` positions of a pedestrian walking at 1.1-1.5 m/s who turns once by
    30-90 degrees (either way), observed with 2 cm noise."""
    speed = rng.uniform(1.1, 1.5)
    heading = rng.uniform(-np.pi, np.pi)
    turn_at = int(rng.integers(1, max(2, steps - 1)))
    turn = np.deg2rad(rng.uniform(30, 90)) * rng.choice([-1.0, 1.0])
    headings = np.where(np.arange(steps - 1) < turn_at, heading, heading + turn)
    moves = speed * DT * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    start = rng.uniform(0, 15, size=2)
    path = np.concatenate([start[None], start + np.cumsum(moves, axis=0)])
    return path + rng.normal(scale=0.02, size=path.shape)


def _recording(rng: np.random.Generator, pedestrians: int) -> list[Track]:
    """The tracks of one file: lengths of 4 to 40 steps (every fourth shorter than 20),
    every fifth with a one-step gap, overlapping in time (several pedestrians per frame)."""
    base = STEP * int(rng.integers(0, 200))  # the first frame: any multiple of 10
    span = max(1, pedestrians * 4)  # start steps: about 6 pedestrians in a frame
    tracks = []
    for k in range(pedestrians):
        steps = int(rng.integers(4, 20) if k % 4 == 1 else rng.integers(20, 41))
        start = int(rng.integers(0, span))
        frames = base + STEP * (start + np.arange(steps))
        xy = np.round(_walk(rng, steps), 2)
        if k % 5 == 2 and steps >= 5:  # one missing step, not at either end
            drop = int(rng.integers(2, steps - 2))
            frames, xy = np.delete(frames, drop), np.delete(xy, drop, axis=0)
        tracks.append(Track(ped=k + 1, frames=frames, xy=xy))
    return tracks


def release_tracks(scenes: tuple[str, ...] = ("eth", "hotel"), pedestrians: int = 40,
                   seed: int = 0) -> dict[tuple[str, str, str], list[Track]]:
    """What ``make_release`` writes: ``{(scene, split, file name): tracks}``, 2 or 3 files
    per split, ``pedestrians`` pedestrians per file."""
    rng = np.random.default_rng(seed)
    out = {}
    for scene in scenes:
        for split in ("train", "val", "test"):
            for j in range(int(rng.integers(2, 4))):
                out[(scene, split, f"{scene}_{split}_{j}.txt")] = _recording(rng, pedestrians)
    return out


def write_recording(path: Path, tracks: list[Track], seed: int = 0) -> Path:
    """Write ``tracks`` as the release does: rows sorted by frame, the pedestrians of a
    frame in a random order, floats everywhere, tab-separated."""
    rows = [(f, t.ped, x, y) for t in tracks for f, (x, y) in zip(t.frames, t.xy, strict=True)]
    rng = np.random.default_rng(seed)
    shuffled = [rows[i] for i in rng.permutation(len(rows))]
    shuffled.sort(key=lambda row: row[0])  # stable: by frame, pedestrians in random order
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.2f}\t{y:.2f}\n"
                            for f, p, x, y in shuffled))
    return path


def make_release(root: str | Path, scenes: tuple[str, ...] = ("eth", "hotel"),
                 pedestrians: int = 40, seed: int = 0) -> Path:
    """Write a synthetic release under ``root`` (``ROOT/SCENE/{train,val,test}/*.txt``) and
    return ``root``; ``release_tracks`` with the same arguments says what it holds."""
    root = Path(root)
    for n, ((scene, split, name), tracks) in enumerate(
            release_tracks(scenes, pedestrians, seed).items()):
        write_recording(root / scene / split / name, tracks, seed=seed * 1000 + n)
    return root


# --- the hand-written file -------------------------------------------------------------------
# pedestrian 2 misses frame 800 (a gap: two trajectories), pedestrian 7 is seen once,
# pedestrian 1 walks 4 steps along x; rows by frame, not by pedestrian
HAND_WRITTEN = """\
780.0\t2.0\t5.00\t5.00
780.0\t1.0\t1.00\t2.00
790.0\t1.0\t1.40\t2.00
790.0\t2.0\t5.40\t5.10
800.0\t7.0\t0.50\t0.25
800.0\t1.0\t1.80\t2.00
810.0\t2.0\t6.20\t5.30
810.0\t1.0\t2.20\t2.00
820.0\t2.0\t6.60\t5.40
"""

# name: (times in seconds, positions)
HAND_WRITTEN_TRAJECTORIES = {
    "walk.txt:2#1": ([31.2, 31.6], [[5.0, 5.0], [5.4, 5.1]]),
    "walk.txt:2#2": ([32.4, 32.8], [[6.2, 5.3], [6.6, 5.4]]),
    "walk.txt:1": ([31.2, 31.6, 32.0, 32.4], [[1.0, 2.0], [1.4, 2.0], [1.8, 2.0], [2.2, 2.0]]),
    "walk.txt:7": ([32.0], [[0.5, 0.25]]),
}
