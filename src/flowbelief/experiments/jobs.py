"""``reproduce --jobs K``: a profile's (run, seed) items in K processes at once.

Each item runs as its own ``flowbelief reproduce --shard I/N`` process (``N`` the number of
items, so that a shard is one item), at most K at a time, in the profile's order, each with
its own CPU threads. What a shard prints goes to ``OUT/logs/shard-I-N.log``; when and how
long each ran, to ``OUT/logs/jobs.json``. Items already scored with the profile's settings
are not started again, nor items that another process is writing. Collecting them into the
figures and the report is ``reproduce``'s, afterwards.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from flowbelief.errors import RunError
from flowbelief.experiments.profiles import RunSpec, load_profile
from flowbelief.experiments.report import format_duration
from flowbelief.experiments.reproduce import make_datasets, run_items, shard_status
from flowbelief.files import read_json, write_json

STOP_WAIT_S = 30.0  # how long a stopped shard gets to exit before it is killed


def _stop(signum: int, frame: object) -> None:
    """SIGTERM as an exit, so that the shards are stopped on the way out."""
    raise SystemExit(128 + signum)


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def threads_per_job(jobs: int) -> int:
    """Each of ``jobs`` processes' share of the usable cores (at least one thread)."""
    return max(1, usable_cores() // jobs)


def shard_command(profile_name: str | Path, out: Path, item: int, items: int,
                  threads: int) -> list[str]:
    """The command line that trains and scores item ``item`` of ``items`` alone."""
    return [sys.executable, "-m", "flowbelief", "reproduce", "--profile", str(profile_name),
            "--out", str(out), "--shard", f"{item}/{items}", "--threads", str(threads), "-q"]


def _record(row: dict, log: Path, started: float, ended: float | None,
            returncode: int | None, jobs: int, threads: int) -> dict:
    """One shard's entry in ``logs/jobs.json`` (``ended`` None: not seen to end)."""
    return {"item": row["item"], "run": row["run"], "seed": row["seed"],
            "before": row["state"], "log": str(log), "started": round(started, 3),
            "ended": None if ended is None else round(ended, 3),
            "wall_s": None if ended is None else round(ended - started, 1),
            "returncode": returncode, "jobs": jobs, "threads": threads}


def _save_records(path: Path, items: int, done: list[dict], running: dict, jobs: int,
                  threads: int) -> None:
    """``logs/jobs.json``: the shards ended so far, then the ones running (ended null), so
    that a parent killed outright still leaves a trace of what it had started."""
    open_ = [_record(row, log, started, None, None, jobs, threads)
             for row, log, started in running.values()]
    write_json({"items": items, "shards": done + open_}, path)


def run_jobs(profile_name: str | Path, out: str | Path, jobs: int,
             threads: int | None = None, only: Callable[[RunSpec], bool] | None = None,
             say: Callable[[str], None] | None = None, poll_s: float = 1.0) -> list[dict]:
    """Train and score every unfinished item of the profile in ``jobs`` processes at once.

    Args:
        profile_name: ``quick``, ``full``, ``tiny`` or a TOML path.
        out: the output directory the shards share.
        jobs: how many shard processes run at once (at least 1).
        threads: CPU threads of each [default: the usable cores divided among the jobs,
            at least one].
        only: restrict to the runs it accepts.
        say: where progress lines go [default: standard error].
        poll_s: how often finished processes are looked for.

    Returns:
        One record per shard started: ``{"item", "run", "seed", "before" (its
        ``shard_status`` state when it was started), "log", "started", "ended", "wall_s",
        "returncode", "jobs", "threads"}`` (``started`` and ``ended`` in seconds since the
        epoch). The
        records of earlier invocations' shards stay in ``OUT/logs/jobs.json`` beside these.
        That file lists each shard from the moment it starts: one still running (or whose
        parent was killed before it could see the end) has ``ended``, ``wall_s`` and
        ``returncode`` null; one stopped by an interrupted parent is recorded with the
        signal's negative return code.

    Raises:
        RunError: a shard failed (after the others have finished; the message names each
            failed item and its log). Its finished runs are kept.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    say = say or (lambda message: print(message, file=sys.stderr, flush=True))
    profile = load_profile(profile_name)
    out = Path(out)
    threads = threads or threads_per_job(jobs)
    items = run_items(list(profile.runs))
    rows, todo = _unfinished(profile_name, out, items, only, say)
    if not todo:
        return []
    # simulated once here, not by the first shards while the others wait for the file
    make_datasets(profile, out, only={profile.run(r["run"]).dataset for r in todo})
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    say(f"[jobs] {len(todo)} of {len(rows)} items to run, {min(jobs, len(todo))} at a time, "
        f"{threads} thread{'s' * (threads > 1)} each; logs in {logs}")
    shards = _Shards(profile_name, out, len(items), jobs, threads, say)
    waiting = list(todo)
    on_term = None  # a terminated parent stops its shards too (only a main thread may ask)
    if threading.current_thread() is threading.main_thread():
        on_term = signal.signal(signal.SIGTERM, _stop)
    try:
        while waiting or shards.running:
            while waiting and len(shards.running) < jobs:
                shards.start(waiting.pop(0))
            time.sleep(poll_s)
            shards.reap(len(waiting))
    finally:  # interrupted (Ctrl-C, SIGTERM): stop the shards; each run resumes later
        shards.stop()
        if on_term is not None:
            signal.signal(signal.SIGTERM, on_term)
    records = shards.records
    failed = [r for r in records if r["returncode"] != 0]
    if failed:
        raise RunError(f"{len(failed)} of {len(records)} shards failed: " + "; ".join(
            f"{r['item']}/{len(items)} {r['run']} seed {r['seed']} (see {r['log']})"
            for r in failed) + "; the others' runs are kept, so running the same command "
            "again retries only what is left")
    return records


def _unfinished(profile_name: str | Path, out: Path, items: list,
                only: Callable[[RunSpec], bool] | None, say: Callable[[str], None]
                ) -> tuple[list[dict], list[dict]]:
    """The ``shard_status`` rows of the wanted items, and those of them to run: not scored
    with the profile's settings and not being written by another process (each of which
    is named)."""
    wanted = {(spec.name, seed) for spec, seed in items if only is None or only(spec)}
    rows = [r for r in shard_status(profile_name, out) if (r["run"], r["seed"]) in wanted]
    for row in rows:
        if "process" in row:
            say(f"[jobs] {row['item']}/{len(items)} {row['run']} seed {row['seed']}: being "
                f"written by process {row['process']}, left to it")
    todo = [r for r in rows if "process" not in r and
            (r["state"] != "scored" or r.get("other_settings"))]
    return rows, todo


class _Shards:
    """The shard processes of one ``run_jobs``: started, watched and stopped, each listed
    in ``OUT/logs/jobs.json`` from when it starts (after earlier invocations' shards)."""

    def __init__(self, profile_name: str | Path, out: Path, items: int, jobs: int,
                 threads: int, say: Callable[[str], None]) -> None:
        self.profile_name, self.out, self.items = profile_name, out, items
        self.jobs, self.threads, self.say = jobs, threads, say
        self.logs = out / "logs"
        self.record_file = self.logs / "jobs.json"
        try:  # earlier invocations' shards (a long profile runs over several), kept
            self.earlier = list(read_json(self.record_file).get("shards", []))
        except ValueError:  # none yet (or not a file flowbelief wrote: replaced)
            self.earlier = []
        self.environment = {**os.environ, "OMP_NUM_THREADS": str(threads),
                            "MKL_NUM_THREADS": str(threads)}
        self.running: dict[subprocess.Popen, tuple[dict, Path, float]] = {}
        self.records: list[dict] = []  # the shards ended

    def _save(self) -> None:
        _save_records(self.record_file, self.items, self.earlier + self.records,
                      self.running, self.jobs, self.threads)

    def start(self, row: dict) -> None:
        """Start the shard of ``row``, its output into its log."""
        log = self.logs / f"shard-{row['item']}-{self.items}.log"
        with open(log, "ab") as sink:
            process = subprocess.Popen(
                shard_command(self.profile_name, self.out, row["item"], self.items,
                              self.threads),
                stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=self.environment)
        self.running[process] = (row, log, time.time())
        self._save()
        self.say(f"[jobs] {row['item']}/{self.items} {row['run']} seed {row['seed']}: "
                 f"started (process {process.pid})")

    def reap(self, waiting: int) -> None:
        """Record the shards that have ended (``waiting``: how many are yet to start)."""
        for process in [p for p in self.running if p.poll() is not None]:
            row, log, started = self.running.pop(process)
            ended = time.time()  # found ended: what starts next starts after it
            wall = ended - started
            self.records.append(_record(row, log, started, ended, process.returncode,
                                        self.jobs, self.threads))
            self._save()
            outcome = (f"done in {format_duration(wall)}" if process.returncode == 0 else
                       f"failed (exit status {process.returncode}); see {log}")
            self.say(f"[jobs] {row['item']}/{self.items} {row['run']} seed {row['seed']}: "
                     f"{outcome}; {len(self.running)} running, {waiting} waiting")

    def stop(self) -> None:
        """Stop the shards still running (terminated, killed after ``STOP_WAIT_S``) and
        record them with their return codes."""
        for process in self.running:
            process.terminate()
        for process in self.running:
            try:
                process.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if self.running:
            stopped = time.time()
            self.records += [_record(row, log, started, stopped, process.returncode,
                                     self.jobs, self.threads)
                             for process, (row, log, started) in self.running.items()]
            self.running = {}
            self._save()
