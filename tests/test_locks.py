"""Exclusive locks: a second writer of a run or a file is refused, naming the holder; two
concurrent commands never both write one output."""

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.locks import InUse, exclusive, holder


def test_a_held_lock_refuses_a_second_holder_and_is_released(tmp_path):
    target = tmp_path / "run"
    assert holder(target) is None
    with exclusive(target):
        lock = tmp_path / ".run.lock"
        assert lock.read_text().strip() == str(os.getpid())
        assert holder(target) == os.getpid()
        child = subprocess.run(
            [sys.executable, "-c", "import sys\nfrom flowbelief.locks import exclusive\n"
             f"with exclusive({str(target)!r}): pass"], capture_output=True, text=True)
        assert child.returncode != 0 and f"in use by process {os.getpid()}" in child.stderr
    assert not (tmp_path / ".run.lock").exists()
    with exclusive(target):  # free again
        pass


def test_a_lock_of_a_killed_process_locks_nothing(tmp_path):
    target = tmp_path / "out.h5"
    code = ("import os\nfrom flowbelief.locks import exclusive\n"
            f"exclusive({str(target)!r}).__enter__()\nos._exit(0)")  # dies holding it
    subprocess.run([sys.executable, "-c", code], check=True)
    assert (tmp_path / ".out.h5.lock").exists()  # stale file, no lock
    assert holder(target) is None  # its process is gone
    with exclusive(target):
        pass


def test_commands_refuse_outputs_in_use(tmp_path):
    runner = CliRunner()
    out = tmp_path / "b.h5"
    child = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom flowbelief.locks import exclusive\n"
         f"with exclusive({str(out)!r}):\n    print('held', flush=True)\n    time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        result = runner.invoke(main, ["simulate", "bimodal", "-n", "20", "--out", str(out)])
        assert result.exit_code == 1 and f"in use by process {child.pid}" in result.output
        assert not out.exists()
        result = runner.invoke(main, ["train", "--data", str(tmp_path / "x.h5"),
                                      "--out", str(out)])
        assert result.exit_code == 1 and "in use" in result.output
    finally:
        child.kill()
        child.wait()


def test_two_simulations_at_once_never_both_write(tmp_path):
    out = tmp_path / "same.h5"
    command = [sys.executable, "-m", "flowbelief", "simulate", "bimodal", "-n", "300",
               "--out", str(out)]
    for _trial in range(3):
        out.unlink(missing_ok=True)
        procs = [subprocess.Popen([*command[:-2], "--seed", str(seed), *command[-2:]],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for seed in (1, 2)]
        outputs = [p.communicate(timeout=120) for p in procs]
        wrote = [i for i, (o, _) in enumerate(outputs) if "wrote" in o]
        assert len(wrote) == 1, outputs  # the other one: in use, or exists (no --force)
        loser = 1 - wrote[0]
        assert procs[loser].returncode == 1
        assert "in use by process" in outputs[loser][1] or "exists" in outputs[loser][1]


def test_in_use_is_a_clean_error():
    assert issubclass(InUse, RuntimeError)
    with pytest.raises(InUse, match="in use by process"):
        with exclusive("/tmp/flowbelief-lock-test"), exclusive("/tmp/flowbelief-lock-test"):
            pass
