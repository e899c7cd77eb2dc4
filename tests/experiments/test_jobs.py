"""``reproduce --jobs K``: each (run, seed) item in its own shard process, K at a time,
then one collect; failures are named with their logs; nothing finished is run twice."""

import json
import os

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.errors import RunError
from flowbelief.experiments import load_profile
from flowbelief.experiments.jobs import run_jobs
from flowbelief.experiments.reproduce import reproduce, run_dir, run_items

RUNS = {"history-ukf", "temporal-mdn"}  # three items: temporal-mdn has two seeds in tiny


def _most_at_once(records: list[dict]) -> int:
    edges = sorted([(r["started"], 1) for r in records] +
                   [(r["ended"], -1) for r in records])  # at a tie, the end first
    running = most = 0
    for _, step in edges:
        running += step
        most = max(most, running)
    return most


def test_jobs_run_each_item_once_in_its_own_process(tmp_path):
    out = tmp_path / "out"
    said: list[str] = []
    records = run_jobs("tiny", out, jobs=2, threads=1, only=lambda s: s.name in RUNS,
                       say=said.append, poll_s=0.05)
    profile = load_profile("tiny")
    items = run_items(list(profile.runs))
    expected = [(i, s.name, seed) for i, (s, seed) in enumerate(items, 1) if s.name in RUNS]
    assert sorted((r["item"], r["run"], r["seed"]) for r in records) == expected
    assert all(r["returncode"] == 0 for r in records)
    assert _most_at_once(records) == 2  # two at a time: the first two start together
    for item, name, seed in expected:
        directory = run_dir(out, profile.run(name), seed)
        assert (directory / "metrics.json").exists() and (directory / "evaluation.json").exists()
        log = (out / "logs" / f"shard-{item}-{len(items)}.log").read_text()
        assert f"== shard {item}/{len(items)}, run 1/1" in log and "[evaluate]" in log
    others = [p.name for p in (out / "runs").iterdir()]
    assert sorted(others) == sorted(RUNS)  # nothing outside `only`
    saved = json.loads((out / "logs" / "jobs.json").read_text())
    assert [(r["jobs"], r["threads"], r["before"]) for r in saved["shards"]] == \
        [(2, 1, "not started")] * 3
    assert said[0] == (f"[jobs] 3 of 3 items to run, 2 at a time, 1 thread each; logs in "
                       f"{out / 'logs'}")
    assert sum("started (process" in line for line in said) == 3
    assert said[-1].endswith("0 running, 0 waiting")
    # finished items are not run again
    assert run_jobs("tiny", out, jobs=2, only=lambda s: s.name in RUNS, say=said.append) == []
    # the collect counts them as this invocation's, not as reused from an earlier one
    metrics = reproduce("tiny", out, progress=False, only=lambda s: s.name in RUNS,
                        jobs={"jobs": 2, "threads": 1, "elapsed_s": 100.0, "shards": records})
    report = (out / "report.md").read_text()
    assert "every run was trained and scored by this invocation" in report
    assert ", 3 of its runs (one per seed) each in its own shard process, 2 at a time with 1 " \
           "thread each (`--jobs 2`" in report
    assert metrics["elapsed_s"] >= 100.0 and metrics["jobs"]["shards"] == records
    assert all(not done["trained"] for seeds in metrics["reused"].values()
               for done in seeds.values())


def test_a_failed_shard_is_named_and_the_others_finish(tmp_path):
    out = tmp_path / "out"
    profile = load_profile("tiny")
    broken = run_dir(out, profile.run("temporal-mdn"), 1)
    broken.mkdir(parents=True)
    (broken / "config.toml").write_text("this is not [TOML")  # a started run, corrupted
    items = run_items(list(profile.runs))
    item = next(i for i, (s, seed) in enumerate(items, 1)
                if (s.name, seed) == ("temporal-mdn", 1))
    with pytest.raises(RunError) as error:
        run_jobs("tiny", out, jobs=2, threads=1, only=lambda s: s.name == "temporal-mdn",
                 say=lambda _: None, poll_s=0.05)
    log = out / "logs" / f"shard-{item}-{len(items)}.log"
    assert f"1 of 2 shards failed: {item}/{len(items)} temporal-mdn seed 1 (see {log})" \
        in str(error.value)
    assert "config.toml" in log.read_text()  # the shard's own clear error
    assert (run_dir(out, profile.run("temporal-mdn"), 0) / "evaluation.json").exists()
    # the same command again runs only what is left, and keeps the first one's records
    (broken / "config.toml").unlink()
    again = run_jobs("tiny", out, jobs=2, threads=1, only=lambda s: s.name == "temporal-mdn",
                     say=lambda _: None, poll_s=0.05)
    assert [(r["item"], r["before"], r["returncode"]) for r in again] == [(item, "not started", 0)]
    saved = json.loads((out / "logs" / "jobs.json").read_text())["shards"]
    assert sorted((r["seed"], r["returncode"]) for r in saved) == [(0, 0), (1, 0), (1, 1)]


def test_the_cli_runs_the_jobs_then_collects(tmp_path, monkeypatch):
    """``--jobs`` hands its count and ``--threads`` to the jobs, clears ``--out`` first with
    ``--force``, then collects without redoing anything; it excludes --shard and --status."""
    import flowbelief.experiments as experiments
    import flowbelief.experiments.jobs as jobs

    calls = []
    monkeypatch.setattr(jobs, "run_jobs", lambda profile, out, count, threads: calls.append(
        ("jobs", profile, out, count, threads, (out / "runs" / "old").exists())) or [])
    monkeypatch.setattr(experiments, "reproduce", lambda profile, out, force, progress, jobs: (
        calls.append(("collect", profile, out, force, jobs["jobs"], jobs["threads"],
                      jobs["shards"])) or {"elapsed_s": 1.0}))
    out = tmp_path / "out"
    (out / "runs" / "old").mkdir(parents=True)
    runner = CliRunner()
    result = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                  "--jobs", "3", "--threads", "2"])
    assert result.exit_code == 0, result.output
    assert calls == [("jobs", "tiny", out, 3, 2, True), ("collect", "tiny", out, False, 3, 2, [])]
    calls.clear()
    result = runner.invoke(main, ["reproduce", "--profile", "tiny", "--out", str(out),
                                  "-j", "2", "--force"])
    assert result.exit_code == 0, result.output
    share = max(1, jobs.usable_cores() // 2)  # without --threads: the cores shared out
    assert share == jobs.threads_per_job(2)
    assert calls == [("jobs", "tiny", out, 2, share, False),
                     ("collect", "tiny", out, False, 2, share, [])]
    for extra, message in ((["--shard", "1/2"], "--shard and --jobs exclude each other"),
                           (["--status"], "--status only reads"),
                           (["--jobs", "0"], "0 is not in the range x>=1")):
        args = ["reproduce", "--profile", "tiny", "--out", str(out), "--jobs", "2", *extra]
        bad = runner.invoke(main, args)
        assert bad.exit_code != 0 and message in bad.output, (extra, bad.output)


def test_a_run_another_process_writes_is_left_to_it(tmp_path):
    from flowbelief.locks import exclusive

    out = tmp_path / "out"
    profile = load_profile("tiny")
    items = run_items(list(profile.runs))
    item = next(i for i, (s, _) in enumerate(items, 1) if s.name == "history-ukf")
    directory = run_dir(out, profile.run("history-ukf"), 0)
    said: list[str] = []
    with exclusive(directory):  # a live writer (this process)
        assert run_jobs("tiny", out, jobs=2, only=lambda s: s.name == "history-ukf",
                        say=said.append) == []
    assert said == [f"[jobs] {item}/{len(items)} history-ukf seed 0: being written by "
                    f"process {os.getpid()}, left to it"]
    assert not (out / "logs").exists() and not (directory / "metrics.json").exists()


def test_a_terminated_jobs_run_stops_its_shards(tmp_path):
    """SIGTERM to the parent stops the shard processes it started (as Ctrl-C does), so that
    none is left writing a run."""
    import signal
    import subprocess
    import sys
    import time

    script = ("import sys, flowbelief.experiments.jobs as jobs\n"
              "jobs.shard_command = lambda *args: [sys.executable, '-c', "
              "'import time; time.sleep(120)']\n"
              f"jobs.run_jobs('tiny', {str(tmp_path / 'out')!r}, 2, threads=1, "
              "only=lambda s: s.name == 'history-ukf', say=lambda m: print(m, flush=True))\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    line = ""
    while "started (process" not in line:
        line = parent.stdout.readline()
        assert line or parent.poll() is None, "the jobs run ended before starting a shard"
    shard = int(line.rsplit("process ", 1)[1].rstrip(")\n"))
    record_file = tmp_path / "out" / "logs" / "jobs.json"
    (running,) = json.loads(record_file.read_text())["shards"]  # listed from its start:
    assert running["run"] == "history-ukf" and running["ended"] is None  # a killed parent
    assert running["returncode"] is None and running["wall_s"] is None  # leaves a trace

    def alive() -> bool:
        try:
            os.kill(shard, 0)  # (reaped by the parent: gone)
        except ProcessLookupError:
            return False
        return True

    parent.send_signal(signal.SIGTERM)
    try:
        assert parent.wait(60) == 128 + signal.SIGTERM  # it exited, not merely died
        deadline = time.time() + 10
        while alive() and time.time() < deadline:
            time.sleep(0.1)
        assert not alive(), f"shard process {shard} outlived its terminated parent"
        (stopped,) = json.loads(record_file.read_text())["shards"]
        assert stopped["returncode"] == -signal.SIGTERM and stopped["wall_s"] >= 0
    finally:
        if alive():
            os.kill(shard, signal.SIGKILL)
