"""Full and read-only disks: every command ends in one ``Error:`` line naming the output and
the cause, prints what it computed before it fails to save it, never crashes (h5py can
segfault after a failed write) and leaves no temporary file.

The small filesystem is a tmpfs mounted for the test where that is allowed (root); else a
full disk is imitated by ``RLIMIT_FSIZE`` (a file-size limit) and the read-only cases are
skipped (a non-root user cannot make one)."""

import os
import resource
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

TIMEOUT = 300


def _mount(where: Path, size_kb: int) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs",
                           str(where)], capture_output=True)
    return done.returncode == 0


def _umount(where: Path) -> None:
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture(scope="module")
def sources(tmp_path_factory, tiny_runs, tiny_data):
    root = tmp_path_factory.mktemp("disks")
    history = root / "h.csv"
    history.write_text("time,obs_x,obs_y\n0,0,0\n0.1,1,0\n0.2,2,0\n")
    table = root / "t.csv"  # an import large enough not to fit in what is left
    table.write_text("time,obs_x,obs_y\n" + "".join(f"{0.1 * i:.1f},{i},{-i}\n"
                                                    for i in range(3000)))
    return {"run": tiny_runs["history"], "history": history, "data": tiny_data["bimodal"],
            "table": table}


def commands(out: Path, sources: dict) -> dict:
    """Each command, the output it writes under ``out``, and a line it prints before
    saving (or None)."""
    run, history, data = sources["run"], sources["history"], sources["data"]
    return {
        "simulate": (["simulate", "bimodal", "-n", "2000", "--out", out / "x.h5"],
                     out / "x.h5", None),
        "import": (["import", sources["table"], "--no-id", "--obs-cols", "obs_x,obs_y",
                    "--out", out / "i.h5"], out / "i.h5", "sampling:"),
        "train": (["train", "--data", data, "--conditioner", "gru", "--iterations", "4",
                   "--batch-size", "32", "-q", "--out", out / "run"], out / "run", None),
        "predict": (["predict", run, "--history", history, "--samples", "200000",
                     "--out", out / "s.csv"], out / "s.csv", "HPD region 0.95"),
        "export": (["export", run, "--out", out / "e"], out / "e.log_prob.pt2", None),
    }


def _run(args: list, limit: int | None = None) -> subprocess.CompletedProcess:
    def limited():
        if limit is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return subprocess.run([sys.executable, "-m", "flowbelief", *map(str, args)],
                          capture_output=True, text=True, timeout=TIMEOUT,
                          preexec_fn=limited)


def _check(result: subprocess.CompletedProcess, output: Path, cause: str,
           printed: str | None) -> None:
    text = result.stdout + result.stderr
    assert result.returncode == 1, (result.returncode, text)  # not a crash (-11, 134)
    errors = [line for line in text.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and str(output) in errors[0] and cause in errors[0], text
    assert "Traceback" not in text and "enforce fail" not in text, text
    if printed is not None:
        assert printed in result.stdout, text


def _leftovers(where: Path) -> list[str]:
    return sorted(str(p.relative_to(where)) for p in where.rglob("*")
                  if p.name.endswith(".tmp") or ".tmp." in p.name or p.name.endswith(".lock"))


@pytest.fixture()
def small_disk(tmp_path):
    where = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mounted = _mount(where, 320)
    yield where, mounted
    if mounted:
        _umount(where)


@pytest.mark.parametrize("name", ["simulate", "import", "train", "predict", "export"])
def test_a_full_disk_ends_in_one_error_line(name, small_disk, sources):
    where, mounted = small_disk
    args, output, printed = commands(where, sources)[name]
    if mounted:  # fill the disk, then free 16 kB
        filler = where / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096) == 4096:
                pass
        except OSError:
            pass
        finally:
            os.close(fd)
        os.truncate(filler, max(0, filler.stat().st_size - 16 * 1024))
        result, cause = _run(args), "no space left"
    else:
        result, cause = _run(args, limit=16 * 1024), "file-size limit"
    _check(result, output, cause, printed)
    assert _leftovers(where) == []


@pytest.mark.parametrize("name", ["simulate", "import", "train", "predict", "export",
                                  "evaluate"])
def test_a_read_only_disk_ends_in_one_error_line(name, small_disk, sources):
    where, mounted = small_disk
    if not mounted:
        pytest.skip("making a read-only filesystem needs root (mount)")
    shutil.copytree(sources["run"], where / "ro-run")
    (where / "ro-run" / "evaluation.json").unlink(missing_ok=True)
    subprocess.run(["mount", "-o", "remount,ro", str(where)], check=True)
    if name == "evaluate":
        args = ["evaluate", where / "ro-run", "--coverage-contexts", "20"]
        output, printed = where / "ro-run" / "evaluation.json", "log-likelihood"
    else:
        args, output, printed = commands(where, sources)[name]
    result = _run(args)
    _check(result, output, "read-only", printed)
    assert _leftovers(where) == []
