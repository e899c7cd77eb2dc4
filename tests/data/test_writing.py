"""What the HDF5 writers do when a write fails: the installed handler hears of it first."""

import errno

import pytest

from flowbelief.data import writing
from flowbelief.data.trajectories import DatasetError
from flowbelief.errors import OutputError


@pytest.fixture
def heard():
    """The errors a handler installed with ``on_failed_write`` is called with."""
    errors = []
    writing.on_failed_write(errors.append)
    yield errors
    writing.on_failed_write(None)


def test_a_failed_write_reaches_the_handler_with_its_cause(tmp_path, heard):
    tmp = tmp_path / "out.h5.tmp"
    tmp.write_bytes(b"partial")
    writing.failed_write(tmp, tmp_path / "out.h5", OSError(errno.ENOSPC, "full"))
    assert not tmp.exists()
    [error] = heard
    assert isinstance(error, OutputError) and error.errno == errno.ENOSPC
    assert str(error) == f"{tmp_path / 'out.h5'}: cannot be written (no space left on the device)"


def test_bad_data_and_no_handler_are_not_write_failures(tmp_path, heard):
    tmp = tmp_path / "out.h5.tmp"
    tmp.write_bytes(b"partial")
    writing.failed_write(tmp, tmp_path / "out.h5", DatasetError("bad offsets"))
    assert heard == [] and tmp.exists()
    writing.on_failed_write(None)
    writing.failed_write(tmp, tmp_path / "out.h5", OSError(errno.ENOSPC, "full"))
    assert heard == [] and tmp.exists()


def test_a_file_that_cannot_be_closed_is_kept_alive(monkeypatch):
    class Unclosable:
        def close(self):
            raise RuntimeError("libhdf5 says no")

    kept = []
    monkeypatch.setattr(writing, "_UNCLOSABLE", kept)
    f = Unclosable()
    writing.discard(f)  # after a failure: quietly
    with pytest.raises(RuntimeError, match="says no"):
        writing.close_written(f)  # the error of a write's own close is raised
    assert kept == [f, f]
