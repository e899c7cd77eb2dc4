"""Reliability, round three (issue #39): the second round of the same attempts, distributed
training. Two ``flowbelief train`` processes are started with the environment ``torchrun``
gives its workers (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` on loopback,
``MASTER_PORT``); one of them is frozen with SIGSTOP once training runs."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flowbelief.runs import distributed
from flowbelief.schema import ConfigError

SRC = Path(__file__).resolve().parents[2] / "src"
TIMEOUT_S = 5  # FLOWBELIEF_DIST_TIMEOUT here: short, but longer than the ranks' start-up skew


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_ranks(data: Path, out: Path, world_size: int = 2) -> list[subprocess.Popen]:
    """``world_size`` ranks of a long tiny ``flowbelief train`` (stdout and stderr in files
    beside ``out``)."""
    port = free_port()
    ranks = []
    for rank in range(world_size):
        env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               "OMP_NUM_THREADS": "1", "RANK": str(rank), "LOCAL_RANK": str(rank),
               "WORLD_SIZE": str(world_size), "MASTER_ADDR": "127.0.0.1",
               "MASTER_PORT": str(port), "FLOWBELIEF_DIST_TIMEOUT": str(TIMEOUT_S)}
        command = [sys.executable, "-m", "flowbelief", "train", "--data", str(data),
                   "--task", "history", "--conditioner", "gru", "--iterations", "100000",
                   "--batch-size", "32", "--threads", "1", "--set", "train.eval_every=5",
                   "--set", "train.val_size=50", "--out", str(out), "--quiet"]
        log = out.parent / f"rank{rank}.log"
        with log.open("w") as sink:
            ranks.append(subprocess.Popen(command, env=env, stdout=sink,
                                          stderr=subprocess.STDOUT))
    return ranks


def wait_for(path: Path, ranks: list[subprocess.Popen], seconds: float) -> None:
    """Wait until ``path`` exists (training runs), failing early if a rank has ended."""
    deadline = time.monotonic() + seconds
    while not path.exists():
        ended = [(i, p.returncode) for i, p in enumerate(ranks) if p.poll() is not None]
        assert not ended, f"ranks ended before training ran: {ended}"
        assert time.monotonic() < deadline, f"no {path} after {seconds} s"
        time.sleep(0.05)


def exit_within(process: subprocess.Popen, seconds: float) -> tuple[int, float]:
    """``process``'s exit status and how long it took to end (fails after ``seconds``)."""
    start = time.monotonic()
    try:
        code = process.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still running {seconds} s later")
    return code, time.monotonic() - start


@pytest.mark.slow
def test_item06_a_frozen_rank_ends_the_job(tmp_path, tiny_data):
    """"A frozen torchrun rank hangs the job: `kill -STOP` of rank 1 leaves rank 0 silent at
    0% CPU for minutes; init_process_group sets no timeout, so torch's 30 minutes apply."

    With FLOWBELIEF_DIST_TIMEOUT=5 rank 0 ends within the stated time (the timeout, then a
    roll call of at most the timeout), non-zero, with one error line naming rank 1; rank 1,
    let go again, finds the job over and ends non-zero as well."""
    out = tmp_path / "run"
    ranks = start_ranks(tiny_data["bimodal"], out)
    try:
        wait_for(out / "checkpoint.pt", ranks, 30)  # the first evaluation's checkpoint
        ranks[1].send_signal(signal.SIGSTOP)
        code, took = exit_within(ranks[0], 2 * TIMEOUT_S + 10)
        log = (tmp_path / "rank0.log").read_text()
        assert code == 1, log
        assert took >= TIMEOUT_S - 0.5, (took, log)  # it did wait for the timeout
        assert "Traceback" not in log, log
        errors = [line for line in log.splitlines() if line.startswith("Error:")]
        assert len(errors) == 1, log
        assert "rank 1 stopped answering" in errors[0], log
        assert "FLOWBELIEF_DIST_TIMEOUT" in errors[0], log
        ranks[1].send_signal(signal.SIGCONT)
        code, _ = exit_within(ranks[1], 2 * TIMEOUT_S + 10)
        log = (tmp_path / "rank1.log").read_text()
        assert code == 1, log
        assert log.startswith("Error:") and log.count("\n") == 1, log  # one line, no trace
    finally:
        for process in ranks:
            if process.poll() is None:
                process.kill()
                process.wait()


@pytest.mark.parametrize("value", ["soon", "0", "-5", "nan", "inf", "1e9"])
def test_item06_the_timeout_setting_is_checked(monkeypatch, value):
    """"init_process_group sets no timeout": the stated one is a number of seconds in
    (0, 86400], anything else a clean ConfigError naming the variable."""
    monkeypatch.setenv("FLOWBELIEF_DIST_TIMEOUT", value)
    with pytest.raises(ConfigError, match="FLOWBELIEF_DIST_TIMEOUT"):
        distributed.timeout()


def test_item06_the_timeout_default(monkeypatch):
    """"default a few minutes": 180 s without the variable, the variable's seconds with it."""
    monkeypatch.delenv("FLOWBELIEF_DIST_TIMEOUT", raising=False)
    assert distributed.timeout().total_seconds() == distributed.DEFAULT_TIMEOUT_S == 180
    monkeypatch.setenv("FLOWBELIEF_DIST_TIMEOUT", "2.5")
    assert distributed.timeout().total_seconds() == 2.5


WATCHED = """
import sys, time
from flowbelief.runs import distributed
watchdog = distributed.Watchdog(rank=3, timeout_s=0.5, grace_s=0.5)
with watchdog.watch("all_reduce"):
    time.sleep(60)  # a collective whose backend never times out
sys.exit(0)
"""


def test_item06_the_watchdog_ends_a_collective_that_never_returns():
    """"a watchdog: a rank that waits longer than the timeout in a collective (gloo's timeout
    may not fire reliably for all ops)": the process ends, non-zero, with one error line."""
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", WATCHED], env=env, capture_output=True,
                            text=True, timeout=30)
    took = time.monotonic() - start
    assert result.returncode == 1, result.stderr
    assert took < 20, took
    assert result.stderr.startswith("Error: rank 3 waited"), result.stderr
    assert "all_reduce" in result.stderr and "Traceback" not in result.stderr, result.stderr


RACED = """
import sys, threading, time
from flowbelief.runs import distributed
reporting = threading.Event()
def roll_call():
    reporting.set()
    time.sleep(1.0)
    return "rank 0 stopped answering"
watchdog = distributed.Watchdog(rank=1, timeout_s=0.2, grace_s=0.2, roll_call=roll_call)
try:
    with watchdog.watch("all_reduce"):
        reporting.wait(10)  # the watchdog is reporting the stall now
        raise RuntimeError("Connection closed by peer")
except RuntimeError as error:
    sys.exit(f"Error: {watchdog.stalled('all_reduce', error, 0.5)}")
"""


def test_item06_a_collective_failing_while_the_watchdog_reports_gives_one_line():
    """The collective's own failure and the watchdog's report of the same stall came out
    both (seen once under load: two Error lines from one rank); the first one wins."""
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    result = subprocess.run([sys.executable, "-c", RACED], env=env, capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 1, result.stderr
    assert result.stderr.startswith("Error: rank 1 waited"), result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
