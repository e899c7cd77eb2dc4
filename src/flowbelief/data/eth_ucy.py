r"""The ETH/UCY pedestrian benchmark's files in, ``TrajectoryDataset``\ s out.

The standard trajectory-forecasting release has one folder per leave-one-scene-out scene
(``eth``, ``hotel``, ``univ``, ``zara1``, ``zara2``; a user may have only some), each with
the three splits::

    ROOT/eth/train/*.txt
    ROOT/eth/val/*.txt
    ROOT/eth/test/*.txt
    ROOT/hotel/...

Each ``.txt`` file is one recording: whitespace-separated rows ``frame ped_id x y``
(numbers, floats allowed: ``780.0 1.0 8.46 3.59``; ``x`` and ``y`` in metres), sorted by
frame (not necessarily by pedestrian), with frames every 10 (the video's 25 frames per
second annotated at 2.5 Hz: a step of 0.4 s; time = frame / 25 s). The frames are
multiples of 10 and may start at any one.

``read_split(scene_dir, split)`` reads every file of one split into one dataset: one
trajectory per pedestrian per file, observations ``("px", "py")`` (metres), no states,
times in seconds. A pedestrian missing from a frame between two of its own (a gap) is
split there into separate trajectories, so that consecutive points of a trajectory are
always exactly one step (0.4 s) apart, as the protocol's cases (windows of 20 consecutive
steps) assume. Trajectories are named ``FILE:PED`` (``FILE`` the file's name, ``PED`` the
pedestrian's id, ``1.0`` written ``1``), and ``FILE:PED#1``, ``FILE:PED#2``, ... for the
pieces of a track split at gaps. ``read_scene(root, scene)`` reads a scene's three splits,
``available_scenes(root)`` lists the scenes a root has. ``read_release(path, out)`` reads
what ``flowbelief import --format eth-ucy`` writes: every split of the chosen scenes
(``release_folders``: of a root, or one scene folder), keyed by its file
``out/SCENE-SPLIT.h5``.

Pedestrian ids are kept exactly (as decimal numbers: ``1`` and ``1.0`` are one pedestrian,
``99999999999999999999999`` and ``99999999999999999999998`` two); values are plain ASCII
numbers (``1_000`` and other scripts' digits are refused). A recording is a regular file
of at most ``MAX_FILE_BYTES`` (256 MiB; the release's largest is under 1 MB), checked
before it is read.

Everything that cannot be used is refused with an ``EthUcyError`` (a ``DatasetError``, so a
``ValueError``) naming the file, the line and the problem: a row without exactly four
values, a value that is not a finite number, a frame that is not a multiple of 10, a
pedestrian twice in one frame, frames going backwards, an empty file, a split with no
``.txt`` files and a scene folder without one of its splits.

Example:
    >>> import tempfile, pathlib
    >>> scene = pathlib.Path(tempfile.mkdtemp()) / "eth"
    >>> (scene / "train").mkdir(parents=True)
    >>> _ = (scene / "train" / "walk.txt").write_text(
    ...     "780.0 1.0 8.46 3.59\n780.0 2.0 1.00 1.00\n790.0 1.0 8.90 3.61\n"
    ...     "810.0 1.0 9.70 3.70\n")
    >>> data = read_split(scene, "train")
    >>> data.trajectory_names, data.lengths.tolist()
    (('walk.txt:1#1', 'walk.txt:1#2', 'walk.txt:2'), [2, 1, 1])
    >>> data[0].times.tolist(), data.metadata["split_at_gaps"]["tracks"]
    ([31.2, 31.6], 1)
"""

from __future__ import annotations

__all__ = [
    "DT",
    "FRAME_RATE",
    "FRAME_STEP",
    "OBSERVATION_NAMES",
    "SCENES",
    "SPLITS",
    "EthUcyError",
    "available_scenes",
    "read_file",
    "read_release",
    "read_scene",
    "read_split",
    "release_folders",
]

import decimal
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowbelief.data.tables import TrajectoryImportError, check_regular, is_plain_number
from flowbelief.data.trajectories import TrajectoryDataset, concatenate

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
FRAME_STEP = 10  # frames between two annotations
FRAME_RATE = 25.0  # video frames per second: time = frame / 25 s
DT = FRAME_STEP / FRAME_RATE  # 0.4 s between two annotations (2.5 Hz)
OBSERVATION_NAMES = ("px", "py")
COLUMNS = ("frame", "pedestrian id", "x", "y")
FORMAT = "eth-ucy"
MAX_FILE_BYTES = 256 * 2**20  # one recording (the release's largest is under 1 MB)
INTEGER_DIGITS = 40  # integral ids up to this many digits are written out (1E+40 beyond)


class EthUcyError(TrajectoryImportError):
    """An ETH/UCY file or folder that cannot be read, naming the file, line and problem."""


@dataclass
class _Recording:
    """One file's trajectories (pedestrians split at gaps), point by point."""

    path: Path
    rows: int
    pedestrians: int
    split_tracks: list[str]  # the pedestrians whose tracks were split at gaps
    dataset: TrajectoryDataset


def available_scenes(root: str | Path) -> list[str]:
    """The scenes of ``SCENES`` that ``root`` has a folder for, in ``SCENES``' order.

    Raises:
        EthUcyError: ``root`` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise EthUcyError(f"{root}: no such folder" if not root.exists() else
                          f"{root}: not a folder (the release's root holds the scene "
                          f"folders {', '.join(SCENES)})")
    return [scene for scene in SCENES if (root / scene).is_dir()]


def read_scene(root: str | Path, scene: str) -> dict[str, TrajectoryDataset]:
    """A scene's three splits: ``{"train": ..., "val": ..., "test": ...}`` (see
    ``read_split``).

    Raises:
        EthUcyError: ``scene`` is not one of ``SCENES``, ``root`` has no folder for it, the
            folder lacks a split, or a file cannot be read.
    """
    root = Path(root)
    if scene not in SCENES:
        raise EthUcyError(f"unknown scene {scene!r}; the scenes are {', '.join(SCENES)}")
    available = available_scenes(root)
    if scene not in available:
        found = ", ".join(available) if available else "none"
        raise EthUcyError(f"{root}: no scene folder {scene!r} (scene folders there: {found})")
    return read_scene_folder(root / scene)


def read_scene_folder(scene_dir: str | Path) -> dict[str, TrajectoryDataset]:
    """The three splits of one scene folder (``scene_dir/{train,val,test}``), whatever the
    folder is called; the scene is the folder's name.

    Raises:
        EthUcyError: the folder lacks a split (every missing one is named), or a file cannot
            be read.
    """
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise EthUcyError(f"{scene_dir}: no such scene folder")
    missing = [s for s in SPLITS if not (scene_dir / s).is_dir()]
    if missing:
        raise EthUcyError(
            f"{scene_dir}: the scene folder has no {' or '.join(map(repr, missing))} split "
            f"folder (a scene folder holds {', '.join(SPLITS)})")
    return {split: read_split(scene_dir, split) for split in SPLITS}


def release_folders(path: str | Path, scenes: str | Sequence[str] | None = None
                    ) -> dict[str, Path]:
    """The scene folders to import: ``path`` is the release's root (every scene folder it
    has, or those of ``scenes``) or one scene folder (a folder with a split folder).

    ``scenes``: names, or their comma-separated text (``"eth,hotel"``, as ``import
    --scenes`` takes it).

    Raises:
        EthUcyError: ``path`` is not a folder, is neither a root nor a scene folder, or
            does not have a scene named (every problem named).
    """
    path = _release_path(path)
    text = scenes if isinstance(scenes, str) or scenes is None else ",".join(scenes)
    wanted = _scene_names(scenes)
    if any((path / split).is_dir() for split in SPLITS):  # one scene folder
        if wanted and wanted != (path.name,):
            raise EthUcyError(f"{path} is the scene folder of {path.name!r}; --scenes "
                              f"{text} names other scenes (give the release's root for "
                              "those)")
        return {path.name: path}
    unknown = [s for s in wanted if s not in SCENES]
    if unknown:
        raise EthUcyError(f"--scenes: unknown scene {', '.join(map(repr, unknown))}; the "
                          f"scenes are {', '.join(SCENES)}")
    available = available_scenes(path)
    missing = [s for s in wanted if s not in available]
    if missing:
        raise EthUcyError(
            f"{path}: no scene folder {', '.join(map(repr, missing))} (scene folders there: "
            f"{', '.join(available) if available else 'none'})")
    if not available:
        raise EthUcyError(
            f"{path}: neither the ETH/UCY release's root (no scene folder "
            f"{', '.join(SCENES)} in it) nor a scene folder (no {', '.join(SPLITS)} folder "
            "in it)")
    return {s: path / s for s in wanted or available}


def read_release(path: str | Path, out: str | Path,
                 scenes: str | Sequence[str] | None = None, *, force: bool = False
                 ) -> dict[Path, TrajectoryDataset]:
    """Every split of the chosen scenes (``release_folders``), read and checked, keyed by
    the file each goes to: ``out/SCENE-SPLIT.h5`` (e.g. ``out/eth-train.h5``), in scene
    then ``SPLITS`` order. Nothing is written (``flowbelief.data.hdf5.save`` writes them).

    Raises:
        FileExistsError: one of the files exists and ``force`` is false.
        EthUcyError: ``out`` is a file, or a folder or a file of the release cannot be
            used (see ``release_folders`` and ``read_scene_folder``).
    """
    path, out = _release_path(path), Path(out)
    if out.exists() and not out.is_dir():
        raise EthUcyError(f"--out {out} is a file; with --format eth-ucy it names a folder "
                          "(for SCENE-SPLIT.h5 files)")
    folders = release_folders(path, scenes)
    targets = {(scene, split): out / f"{scene}-{split}.h5" for scene in folders
               for split in SPLITS}
    existing = [t for t in targets.values() if t.exists()]
    if existing and not force:
        more = f" (and {len(existing) - 1} more of the outputs)" if len(existing) > 1 else ""
        raise FileExistsError(f"{existing[0]} exists{more}; pass --force to overwrite")
    read = {scene: read_scene_folder(folder) for scene, folder in folders.items()}
    return {target: read[scene][split] for (scene, split), target in targets.items()}


def _release_path(path: str | Path) -> Path:
    """``path`` as a ``Path``, refused unless it is a folder."""
    path = Path(path)
    if not path.is_dir():
        if not path.exists():
            raise EthUcyError(f"{path}: no such folder")
        raise EthUcyError(f"{path}: not a folder; --format eth-ucy takes the release's root "
                          "or one scene folder")
    return path


def _scene_names(scenes: str | Sequence[str] | None) -> tuple[str, ...]:
    """The scene names of ``scenes`` (text: comma-separated), each once and none empty."""
    if scenes is None:
        return ()
    text = scenes if isinstance(scenes, str) else ",".join(scenes)
    wanted = tuple(s.strip() for s in text.split(","))
    if not all(wanted):
        raise EthUcyError(f"--scenes takes comma-separated scene names, got {text!r}")
    twice = sorted({s for s in wanted if wanted.count(s) > 1})
    if twice:
        raise EthUcyError(f"--scenes names {', '.join(twice)} more than once")
    return wanted


def read_split(scene_dir: str | Path, split: str) -> TrajectoryDataset:
    """Every ``.txt`` file of ``scene_dir/split`` (in name order) as one dataset.

    Trajectories come file by file, in each file in the order of the pedestrians' first
    rows, the pieces of a track split at gaps one after the other in time order; see the
    module docstring for the names.
    The metadata records the files (rows, pedestrians, trajectories each), the scene, the
    split, the frame step (10), the frame rate (25), ``dt`` (0.4 s) and the tracks split
    at gaps (``split_at_gaps``: how many, into how many trajectories, which).

    Raises:
        EthUcyError: no such split folder, no ``.txt`` file in it, or a file that cannot be
            read (naming the file, line and problem).
    """
    scene_dir = Path(scene_dir)
    if split not in SPLITS:
        raise EthUcyError(f"unknown split {split!r}; the splits are {', '.join(SPLITS)}")
    folder = scene_dir / split
    if not folder.is_dir():
        if not scene_dir.is_dir():
            raise EthUcyError(f"{scene_dir}: no such scene folder")
        raise EthUcyError(f"{scene_dir}: the scene folder has no {split!r} split folder "
                          f"(a scene folder holds {', '.join(SPLITS)})")
    paths = sorted(p for p in folder.glob("*.txt") if not p.is_dir())  # a FIFO is refused
    if not paths:
        raise EthUcyError(f"{folder}: no .txt files in the {split!r} split")
    recordings = [_read_recording(p) for p in paths]
    split_tracks = [f"{r.path.name}:{ped}" for r in recordings for ped in r.split_tracks]
    total = sum(len(r.dataset) for r in recordings)
    pedestrians = sum(r.pedestrians for r in recordings)
    steps = sum(r.dataset.num_points - len(r.dataset) for r in recordings)
    metadata = {
        "layout": "imported",
        "source": str(folder),
        "format": FORMAT,
        "scene": scene_dir.name,
        "split": split,
        "files": [{"source": str(r.path), "rows": r.rows, "pedestrians": r.pedestrians,
                   "trajectories": len(r.dataset)} for r in recordings],
        "time_name": "time",
        "time_values": "frame numbers / 25 (seconds)",
        "relative_time": "no",
        "frame_step": FRAME_STEP,
        "frame_rate": FRAME_RATE,
        "dt": DT,
        "units": {"time": "s", "px": "m", "py": "m"},
        "rows": int(sum(r.rows for r in recordings)),
        "trajectories_read": int(pedestrians),
        "split_at_gaps": {"tracks": len(split_tracks), "trajectories": total - pedestrians
                          + len(split_tracks), "ids": split_tracks},
        "skipped_short": {"count": 0, "min_length": 1, "ids": []},
        "sampling": {"regular": True, "min_step": DT if steps else 0.0,
                     "median_step": DT if steps else 0.0, "max_step": DT if steps else 0.0},
        "default_target": list(OBSERVATION_NAMES),
        "ids": "FILE:PED (FILE:PED#K for the K-th piece of a track split at gaps)",
    }
    return concatenate([r.dataset for r in recordings], metadata=metadata)


def read_file(path: str | Path) -> TrajectoryDataset:
    """One recording (a ``.txt`` file of ``frame ped_id x y`` rows) as a dataset, its
    trajectories named ``FILE:PED`` as in ``read_split``; the metadata records the file
    and the tracks split at gaps.

    Raises:
        EthUcyError: see the module docstring.
    """
    recording = _read_recording(Path(path))
    names = [f"{recording.path.name}:{ped}" for ped in recording.split_tracks]
    data = recording.dataset
    data.metadata = {"layout": "imported", "source": str(recording.path), "format": FORMAT,
                     "time_name": "time", "frame_step": FRAME_STEP, "frame_rate": FRAME_RATE,
                     "dt": DT, "rows": recording.rows,
                     "trajectories_read": recording.pedestrians,
                     "split_at_gaps": {"tracks": len(names), "ids": names},
                     "default_target": list(OBSERVATION_NAMES)}
    return data


def _pedestrian(field: str) -> str:
    """A pedestrian id (a plain finite number) as exact text, equal for equal numbers:
    ``1``, ``1.0`` and ``1e0`` are ``1``, ``2.50`` is ``2.5``, ``99999999999999999999999``
    stays itself (no rounding to float)."""
    value = decimal.Decimal(field)
    if value.is_zero():
        return "0"
    with decimal.localcontext() as context:  # exact: as many digits as the id has
        context.prec = len(value.as_tuple().digits)
        context.Emax, context.Emin = decimal.MAX_EMAX, decimal.MIN_EMIN
        value = value.normalize()
    if value.as_tuple().exponent >= 0 and value.adjusted() < INTEGER_DIGITS:
        return str(int(value))
    return str(value)


def _number(value: float) -> str:
    """A frame as text: ``780.0`` is ``780``."""
    value = float(value)
    return str(int(value)) if value == math.floor(value) and abs(value) < 2**53 else repr(value)


def _read_text(path: Path) -> str:
    """A recording's text, after checking that it is a regular file of at most
    ``MAX_FILE_BYTES``."""
    try:
        check_regular(path)
    except TrajectoryImportError as error:
        raise EthUcyError(str(error)) from None
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise EthUcyError(f"{path}: {size:,} bytes; a recording has at most "
                          f"{MAX_FILE_BYTES:,} (the release's largest is under 1 MB)")
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data[:error.start].count(b"\n") + 1
        raise EthUcyError(f"{path}, line {line}: not text (byte {error.start} is not UTF-8); "
                          "expected rows of 'frame ped_id x y'") from None


def _parse(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows of a file: ``(R, 3)`` frames, x and y, ``(R,)`` the pedestrian ids as exact
    text (``_pedestrian``) and ``(R,)`` their line numbers (blank lines skipped)."""
    text = _read_text(path)
    values: list[list[float]] = []
    ids: list[str] = []
    numbers: list[int] = []
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 4:
            raise EthUcyError(
                f"{path}, line {number}: {len(fields)} value{'s' * (len(fields) != 1)}, "
                f"expected 4 (frame, pedestrian id, x, y): {line.strip()[:80]!r}")
        for column, field in zip(COLUMNS, fields, strict=True):
            if not is_plain_number(field):
                raise EthUcyError(f"{path}, line {number}: the {column} {field[:40]!r} is not "
                                  "a number")
        row = [float(f) for f in fields]
        if not all(math.isfinite(v) for v in row):
            column, field = next((c, f) for c, f, v in zip(COLUMNS, fields, row, strict=True)
                                 if not math.isfinite(v))
            raise EthUcyError(f"{path}, line {number}: the {column} is {field!r}, not a "
                              "finite number")
        values.append([row[0], row[2], row[3]])
        ids.append(_pedestrian(fields[1]))
        numbers.append(number)
    if not values:
        raise EthUcyError(f"{path}: empty file (no rows; expected rows of "
                          "'frame ped_id x y')")
    return (np.asarray(values, dtype=np.float64), np.asarray(ids, dtype=object),
            np.asarray(numbers, dtype=np.int64))


def _read_recording(path: Path) -> _Recording:
    """Read and check one file; split each pedestrian's track at its gaps."""
    values, ids, lines = _parse(path)
    frames, xy = values[:, 0], values[:, 1:]
    off = np.nonzero(np.mod(frames, FRAME_STEP) != 0)[0]
    if off.size:
        k = int(off[0])
        raise EthUcyError(
            f"{path}, line {lines[k]}: frame {_number(frames[k])} is not a multiple of "
            f"{FRAME_STEP} (the release annotates every {FRAME_STEP} frames, {DT:g} s)")
    back = np.nonzero(np.diff(frames) < 0)[0]
    if back.size:
        k = int(back[0]) + 1
        raise EthUcyError(
            f"{path}, line {lines[k]}: frame {_number(frames[k])} after frame "
            f"{_number(frames[k - 1])} (line {lines[k - 1]}): frames go backwards; the rows "
            "must be sorted by frame")
    names, first, group = np.unique(ids, return_index=True, return_inverse=True)
    rank = np.empty(len(names), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(names))  # order of first row
    group = rank[group.reshape(-1)]
    names = names[np.argsort(first, kind="stable")]
    order = np.lexsort((np.arange(len(frames)), frames, group))  # by pedestrian, then frame
    same = group[order][1:] == group[order][:-1]
    step = np.diff(frames[order])
    twice = np.nonzero(same & (step == 0))[0]
    if twice.size:
        a, b = sorted((int(order[twice[0]]), int(order[twice[0] + 1])))
        raise EthUcyError(
            f"{path}, line {lines[b]}: pedestrian {ids[b]} appears twice in frame "
            f"{_number(frames[b])} (first at line {lines[a]}); a pedestrian has one position "
            "per frame")
    # a new trajectory where the pedestrian changes or its frames skip a step (a gap)
    starts = np.ones(len(order), dtype=bool)
    starts[1:] = ~same | (step != FRAME_STEP)
    piece = np.cumsum(starts) - 1  # each ordered row's trajectory
    owner = group[order][starts]  # each trajectory's pedestrian
    pieces = np.bincount(owner, minlength=len(names))
    split = [str(names[g]) for g in range(len(names)) if pieces[g] > 1]
    counter = np.zeros(len(names), dtype=np.int64)
    trajectory_names = []
    for g in owner:
        counter[g] += 1
        label = f"{path.name}:{names[g]}"
        trajectory_names.append(label if pieces[g] == 1 else f"{label}#{counter[g]}")
    lengths = np.bincount(piece, minlength=len(owner))
    dataset = TrajectoryDataset(
        times=frames[order] / FRAME_RATE, states=np.zeros((len(order), 0)),
        observations=xy[order], offsets=np.concatenate([[0], np.cumsum(lengths)]),
        state_names=(), observation_names=OBSERVATION_NAMES,
        metadata={"layout": "imported", "source": str(path), "format": FORMAT},
        trajectory_names=trajectory_names)
    return _Recording(path, len(frames), len(names), split, dataset)
