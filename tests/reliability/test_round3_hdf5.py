"""Round three of the reliability attempts on HDF5 inputs (issue #39, items 9 and 10): the
second round of the same attempts, on files flowbelief did not write (the published
``position``/``time`` layout) and on its own format, through the loader, the streaming reader
and the command line (``train --data F``, ``evaluate RUN --data F``)."""

from __future__ import annotations

import hashlib
import json
import os
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets
from flowbelief.data.seal import USERBLOCK, seal
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset

from .helpers import assert_clean_cli_failure, time_limit

POINTS = 50
TIMES = np.tile(np.arange(10.0), POINTS // 10)  # five trajectories of ten steps
SECRET = np.arange(2 * POINTS, dtype=np.float64)  # plausible positions, in a file outside


def _train(data: Path, out: Path):  # noqa: ANN202 - a click Result
    with time_limit(60):
        return CliRunner().invoke(main, [
            "train", "--data", str(data), "--task", "history", "--conditioner", "gru",
            "--iterations", "2", "--batch-size", "8", "--threads", "1", "--out", str(out)])


def _evaluate(run: Path, data: Path):  # noqa: ANN202 - a click Result
    with time_limit(60):
        return CliRunner().invoke(main, ["evaluate", str(run), "--data", str(data),
                                         "--threads", "1"])


# --- foreign datasets as ``position`` ------------------------------------------------------
def _outside(root: Path) -> Path:
    """A file outside the HDF5 file, holding float64 bytes (what external storage reads)."""
    secret = root / "secret.bin"
    secret.write_bytes(SECRET.tobytes())
    return secret


def _virtual(f: h5py.File, name: str, root: Path, shape: tuple[int, ...]) -> None:
    """A virtual dataset ``name`` mapping a dataset of another file."""
    source = root / "source.h5"
    with h5py.File(source, "w") as other:
        other["data"] = SECRET.reshape(shape)
    layout = h5py.VirtualLayout(shape=shape, dtype=np.float64)
    layout[...] = h5py.VirtualSource(str(source), "data", shape=shape)
    f.create_virtual_dataset(name, layout)


def _bad_dataset(kind: str, root: Path) -> Callable[[h5py.File, str, tuple[int, ...]], None]:
    """A writer of dataset ``name`` of ``shape`` in one of the forms the loaders must refuse."""
    def write(f: h5py.File, name: str, shape: tuple[int, ...]) -> None:
        if kind == "compound":
            f.create_dataset(name, data=np.zeros(shape, [("a", "f8"), ("b", "f8")]))
        elif kind == "group":
            f.create_group(name)
        elif kind == "string":
            f.create_dataset(name, data=np.full(shape, b"abc"))
        elif kind == "complex":
            f.create_dataset(name, data=np.zeros(shape, complex))
        elif kind == "external":
            size = int(np.prod(shape)) * 8
            f.create_dataset(name, shape=shape, dtype=np.float64,
                             external=[(str(_outside(root)), 0, size)])
        elif kind == "virtual":
            _virtual(f, name, root, shape)
        elif kind == "link":
            with h5py.File(root / "linked.h5", "w") as other:
                other["data"] = SECRET.reshape(shape)
            f[name] = h5py.ExternalLink(str(root / "linked.h5"), "/data")
        elif kind == "shape":
            f.create_dataset(name, data=np.zeros((shape[-1], 3)))
    return write


REASONS = {"compound": "compound|numeric", "group": "group|not a dataset",
           "string": "string|numeric", "complex": "complex|numeric",
           "external": "external", "virtual": "virtual", "link": "external link|link",
           "shape": "shape"}


def _published(root: Path, kind: str) -> Path:
    path = root / f"published-{kind}.h5"
    with h5py.File(path, "w") as f:
        _bad_dataset(kind, root)(f, "position", (2, POINTS))
        f["time"] = TIMES
    return path


def _check_refusal(error: DatasetError | str, path: Path, name: str, kind: str) -> None:
    text = str(error)
    assert str(path) in text and f"'{name}'" in text, text
    assert any(word in text.lower() for word in REASONS[kind].split("|")), text


@pytest.mark.parametrize("kind", sorted(REASONS))
def test_item09_published_position_not_a_plain_numeric_dataset(tmp_path, kind):
    """"Foreign HDF5 in the published position/time layout skips round two's checks: a
    compound dtype or a group as `position` gives a TypeError traceback (...); external
    storage is followed (/etc/passwd was read as positions)." The loader refuses every
    `position` that is not a numeric dataset of the right shape stored inside the file."""
    path = _published(tmp_path, kind)
    with pytest.raises(DatasetError) as error:
        datasets.load(path)
    _check_refusal(error.value, path, "position", kind)


@pytest.mark.parametrize("kind", ["compound", "group", "external", "virtual"])
def test_item09_cli_refuses_published_position(tmp_path, tiny_runs, kind):
    """"(...) gives a TypeError traceback in `train` and `evaluate --data`; external storage
    is followed." Both commands end with one `Error:` line naming the file and dataset."""
    path = _published(tmp_path, kind)
    trained = _train(path, tmp_path / "run")
    assert_clean_cli_failure(trained, "position")
    _check_refusal(trained.output.replace("\n", " "), path, "position", kind)
    assert not (tmp_path / "run").exists()
    scored = _evaluate(tiny_runs["history"], path)
    assert_clean_cli_failure(scored, "position")
    _check_refusal(scored.output.replace("\n", " "), path, "position", kind)


# --- flowbelief's own format ----------------------------------------------------------------
def _own(root: Path, replace: str, kind: str) -> Path:
    """A sealed file in flowbelief's format whose dataset ``replace`` is a ``kind`` dataset
    with a checksum that matches what it reads (so only the new checks can stop it)."""
    dataset = TrajectoryDataset(times=TIMES, states=SECRET.reshape(POINTS, 2),
                                observations=SECRET.reshape(POINTS, 2),
                                offsets=np.arange(0, POINTS + 1, 10),
                                state_names=("x", "y"), observation_names=("ox", "oy"))
    path = datasets.save(dataset, root / f"own-{replace}-{kind}.h5")
    with h5py.File(path, "r+") as f:
        shape = f[replace].shape
        del f[replace]
        _bad_dataset(kind, root)(f, replace, shape)
        if isinstance(f[replace], h5py.Dataset):
            try:
                values = f[replace][()]
            except (OSError, TypeError):
                values = None
            if values is not None:
                f.attrs[f"sha256_{replace}"] = hashlib.sha256(
                    np.ascontiguousarray(values).tobytes()).hexdigest()
    seal(path)
    return path


OWN_KINDS = ["compound", "group", "external", "virtual", "link", "complex"]


@pytest.mark.parametrize("kind", OWN_KINDS)
def test_item09_own_format_gets_the_same_checks(tmp_path, kind):
    """"Apply the same checks to flowbelief's own format datasets": a sealed own-format
    file whose `states` is stored outside the file, virtual, a group or not real numbers is
    refused by the loader and by the streaming reader, naming the file and `states`."""
    path = _own(tmp_path, "states", kind)
    with pytest.raises(DatasetError) as error:
        datasets.load(path)
    _check_refusal(error.value, path, "states", kind)
    with pytest.raises(DatasetError) as error, datasets.TrajectoryFile(path):
        pass
    _check_refusal(error.value, path, "states", kind)


def test_item09_good_files_still_load(tmp_path, tiny_data):
    """The checks refuse only what they name: flowbelief's own files (compressed, chunked,
    sealed), published-layout files of either storage, and integer positions load."""
    assert len(datasets.load(tiny_data["bimodal"])) == 120
    with datasets.TrajectoryFile(tiny_data["bimodal"]) as f:
        assert len(f) == 120
    for options in ({}, {"chunks": True, "compression": "gzip"}):
        path = tmp_path / f"published-{len(options)}.h5"
        with h5py.File(path, "w") as f:
            f.create_dataset("position", data=np.arange(2 * POINTS).reshape(2, POINTS),
                             **options)
            f.create_dataset("time", data=TIMES, **options)
        assert datasets.load(path).num_points == POINTS


# --- declared sizes ------------------------------------------------------------------------
def _declared(root: Path, layout: str, rows: int) -> Path:
    """A small file whose datasets declare ``rows`` rows (chunked, never written)."""
    path = root / f"declared-{layout}-{rows}.h5"
    chunked = {"chunks": True, "compression": "gzip", "maxshape": None}
    with h5py.File(path, "w", userblock_size=USERBLOCK) as f:
        if layout == "published":
            f.create_dataset("position", shape=(2, rows), dtype=np.float64, chunks=(2, 4096),
                             compression="gzip")
            f.create_dataset("time", shape=(rows,), dtype=np.float64, chunks=(8192,),
                             compression="gzip")
        elif layout == "contiguous":  # no filter, storage allocated late: never written
            f.create_dataset("position", shape=(2, rows), dtype=np.float64)
            f.create_dataset("time", shape=(rows,), dtype=np.float64)
        else:
            chunked.pop("maxshape")
            f.create_dataset("times", shape=(rows,), dtype=np.float64, **chunked)
            f.create_dataset("states", shape=(rows, 4), dtype=np.float64, **chunked)
            f.create_dataset("observations", shape=(rows, 2), dtype=np.float64, **chunked)
            f["offsets"] = np.array([0, rows], np.int64)
            f.attrs.update({"format": "flowbelief-trajectories", "format_version": 1,
                            "state_names": json.dumps(["x", "y", "h", "v"]),
                            "observation_names": json.dumps(["ox", "oy"]),
                            "metadata": "{}", "trajectory_names": "[]"})
            if layout == "own-checksums":  # present, but never matching: nothing should read
                for name in datasets.ARRAYS:
                    f.attrs[f"sha256_{name}"] = "0" * 64
    seal(path)
    assert os.path.getsize(path) < 64 * 1024
    return path


DECLARED = [("own", 10**8), ("own", 10**11), ("own-checksums", 10**8),
            ("own-checksums", 10**11), ("published", 10**8), ("published", 10**11),
            ("contiguous", 10**8)]


def _peak(call: Callable[[], object]) -> tuple[object, int]:
    """What ``call`` returned or raised, and the peak of memory it allocated (bytes)."""
    tracemalloc.start()
    try:
        with time_limit(20):
            try:
                result = call()
            except DatasetError as error:
                result = error
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize(("layout", "rows"), DECLARED)
def test_item10_declared_sizes_checked_before_reading(tmp_path, layout, rows):
    """"Declared sizes are trusted: an 8 KB file declaring 10^8 rows costs 1.1 GB before it
    is refused for a missing checksum (a check that could come first); at 10^11 rows the
    error is 'out of memory' without the file's name." The loader and the streaming reader
    refuse it at once, naming the file and a dataset, with a few MB allocated."""
    path = _declared(tmp_path, layout, rows)
    for reader in (datasets.load, datasets.TrajectoryFile):
        if reader is datasets.TrajectoryFile and layout in ("published", "contiguous"):
            continue  # streaming reads flowbelief's format only (already refused by name)
        error, peak = _peak(lambda reader=reader: reader(path))
        assert isinstance(error, DatasetError), error
        text = str(error)
        assert str(path) in text, text
        assert any(f"'{name}'" in text for name in ("times", "states", "observations",
                                                    "offsets", "position", "time")), text
        assert peak < 16 * 2**20, (peak, text)
        if layout == "own":  # the cheap check first
            assert "checksum missing" in text, text


@pytest.mark.parametrize("layout", ["own", "published"])
def test_item10_cli_refuses_declared_sizes(tmp_path, tiny_runs, layout):
    """"An 8 KB file declaring 10^8 rows costs 1.1 GB (...); at 10^11 rows the error is
    'out of memory' without the file's name": `train --data F` and `evaluate RUN --data F`
    refuse it with one `Error:` line naming the file, before committing memory."""
    for rows in (10**8, 10**11):
        path = _declared(tmp_path, layout, rows)
        trained, peak = _peak(lambda path=path: _train(path, tmp_path / "run"))
        assert_clean_cli_failure(trained, path.name)
        assert "out of memory" not in trained.output, trained.output
        assert peak < 64 * 2**20, peak
        scored, peak = _peak(lambda path=path: _evaluate(tiny_runs["history"], path))
        assert_clean_cli_failure(scored, path.name)
        assert "out of memory" not in scored.output, scored.output
        assert peak < 64 * 2**20, peak


def test_item10_compressible_data_within_the_ratio_loads(tmp_path):
    """The size check is honest about compression: constant positions compressed by gzip at
    its highest level (about 1,000 : 1, deflate's limit) still load."""
    points = 1 << 17
    path = tmp_path / "constant.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("position", data=np.zeros((2, points)), chunks=(2, points),
                         compression="gzip", compression_opts=9, shuffle=True)
        f.create_dataset("time", data=np.arange(points, dtype=float), chunks=True,
                         compression="gzip", compression_opts=9)
        ratio = f["position"].nbytes / f["position"].id.get_storage_size()
    assert ratio > 500
    assert datasets.load(path).num_points == points
