
"""Interrupted work: ``kill -9`` of ``simulate`` and ``reproduce`` at several moments never
leaves a half-written file under an output's name, nothing unfinished is ever taken for
finished, and re-running ends exactly as an uninterrupted run. (``train`` has its own,
``test_kill.py``.)"""

import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flowbelief.config import load_config
from flowbelief.data import hdf5 as datasets
from flowbelief.errors import RunError
from flowbelief.experiments import reproduce
from flowbelief.files import read_checkpoint, read_json
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

from .conftest import tiny_config

MINI = Path(__file__).with_name("mini.toml")
TIMING = {"elapsed_s", "compute_elapsed_s", "evaluation_time_s", "train_time_s",
          "train_cpu_time_s", "command",
          "environment", "data"}  # wall-clock times, the machine, and paths


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """An uninterrupted ``reproduce`` of the mini profile (the reference)."""
    out = tmp_path_factory.mktemp("mini") / "straight"
    reproduce(MINI, out, progress=False)
    return out


def copy_of(finished, tmp_path):
    shutil.copytree(finished, tmp_path / "out")
    return tmp_path / "out"


def cli(*args):
    return [sys.executable, "-m", "flowbelief", *map(str, args)]


def kill_when(command, ready, delay=0.0, timeout=120):
    """Start ``command``; ``kill -9`` it ``delay`` seconds after ``ready()`` first holds.

    Returns whether it was still running when killed (False: it had finished already).
    """
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout
    while process.poll() is None and not ready():
        assert time.time() < deadline, "the moment to kill at never came"
        time.sleep(0.005)
    time.sleep(delay)
    running = process.poll() is None
    if running:
        os.kill(process.pid, signal.SIGKILL)
    process.wait(timeout=timeout)
    return running


def visible_files(root):
    return [p for p in Path(root).rglob("*") if p.is_file() and not p.name.startswith(".")]


def assert_nothing_half_written(root):
    """Every file under an output's name is whole (a reader accepts it); a killed write
    leaves at most a hidden temporary, and a killed writer its hidden lock file (which locks
    nothing once its process is gone: the kernel holds the lock, not the file)."""
    for path in visible_files(root):
        if path.suffix == ".h5":
            datasets.load(path)
        elif path.suffix == ".pt":
            read_checkpoint(path)
        elif path.suffix == ".json":
            read_json(path)
        elif path.name == "config.toml":
            load_config(path)
        elif path.suffix in (".png", ".gif"):
            assert path.read_bytes()[-12:] != bytes(12) and path.stat().st_size > 100
    for path in Path(root).rglob(".*"):
        if path.name.endswith(".lock"):  # a killed writer's lock file: its pid, nothing else
            assert path.read_text().strip().isdigit() or not path.read_text(), path
            continue
        assert ".tmp" in path.name, path


def assert_finished_only_when_marked(out):
    """A run directory counts as finished only with metrics.json; anything else is refused."""
    for config in Path(out).glob("runs/*/*/config.toml"):
        run = config.parent
        if (run / "metrics.json").exists():
            load(run)
        else:
            with pytest.raises(RunError, match="unfinished"):
                load(run)


@pytest.mark.slow
def test_kill_9_during_simulate(tmp_path):
    n = 10_000
    expected = simulate(VehicleConfig.bimodal(), n, seed=3)
    out = tmp_path / "b.h5"
    args = cli("simulate", "bimodal", "-n", n, "--seed", 3, "--out", out)

    def writing():
        return any(tmp_path.glob(".b.h5.*.tmp*"))

    # killed while the file is being written: nothing under its name
    assert kill_when(args, writing)
    assert not out.exists()
    subprocess.run(args, check=True, capture_output=True, timeout=120)
    assert np.array_equal(datasets.load(out).observations, expected.observations)
    # killed at a random moment of an overwrite: the old file, whole, or the new one
    moment = random.Random(11).uniform(0.0, 0.3)
    kill_when(cli("simulate", "bimodal", "-n", n, "--seed", 4, "--out", out, "--force"),
              writing, delay=moment)
    back = datasets.load(out)
    assert back.metadata["seed"] in (3, 4)
    if back.metadata["seed"] == 3:
        assert np.array_equal(back.observations, expected.observations)
    assert_nothing_half_written(tmp_path)


@pytest.mark.slow
def test_kill_9_during_reproduce_then_rerun_equals_uninterrupted(tmp_path, finished):
    out = tmp_path / "killed"
    args = cli("reproduce", "--profile", MINI, "--out", out, "-q")
    flow = out / "runs" / "history-gru" / "seed0"
    moments = [  # mid-training (after a checkpoint), while drawing the figures
        lambda: (flow / "checkpoint.pt").exists(),
        lambda: (out / "figures" / "datasets.png").exists(),
    ]
    rng = random.Random(5)
    for ready in moments:
        if not kill_when(args, ready, delay=rng.uniform(0.0, 0.2)):
            break  # it finished first: nothing left to interrupt
        assert not (out / "metrics.json").exists()  # never marked finished early
        assert_nothing_half_written(out)
        assert_finished_only_when_marked(out)
    subprocess.run(args, check=True, capture_output=True, timeout=300)

    def scores(root):
        return strip(json.loads((root / "metrics.json").read_text())["runs"])

    assert scores(out) == scores(finished)
    a = read_checkpoint(finished / "runs/history-gru/seed0/model.pt")["state_dict"]
    b = read_checkpoint(flow / "model.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (out / "report.md").exists()
    assert sorted(p.name for p in visible_files(out / "figures")) == \
        sorted(p.name for p in visible_files(finished / "figures"))


def strip(value):
    """``value`` without wall-clock timings and machine details."""
    if isinstance(value, dict):
        return {k: strip(v) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [strip(v) for v in value]
    return value


def test_a_rerun_never_takes_the_old_results_for_finished(tmp_path, finished, monkeypatch):
    """While a re-run works, the directory is not marked finished; a failure midway
    leaves it unmarked (metrics.json is written last)."""
    out = copy_of(finished, tmp_path)

    def broken(*args, **kwargs):
        raise KeyboardInterrupt  # as a Ctrl-C while drawing the figures

    monkeypatch.setattr("flowbelief.experiments.figures.draw_figures", broken)
    with pytest.raises(KeyboardInterrupt):
        reproduce(MINI, out, progress=False)
    assert not (out / "metrics.json").exists()
    monkeypatch.undo()
    reproduce(MINI, out, progress=False)
    assert strip(read_json(out / "metrics.json")["runs"]) == \
        strip(read_json(finished / "metrics.json")["runs"])


def test_a_rerun_does_not_reuse_scores_of_other_data_or_settings(tmp_path, finished):
    """An evaluation.json that a manual evaluate wrote (another data file, other settings)
    is not taken for reproduce's own: it is recomputed."""
    from flowbelief.files import write_json

    out = copy_of(finished, tmp_path)
    evaluations = sorted(out.glob("runs/**/evaluation.json"))
    assert evaluations
    other = tmp_path / "other.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 30, seed=8), other)
    for path in evaluations:
        stale = read_json(path)
        # what 'flowbelief evaluate RUN --data other.h5' wrote before evaluations were keyed
        write_json({**stale, "log_likelihood": 123.0, "data_fingerprint": "sha256:other",
                    "data": str(other)}, path)
    reproduce(MINI, out, progress=False)
    assert strip(read_json(out / "metrics.json")["runs"]) == \
        strip(read_json(finished / "metrics.json")["runs"])
    for path in evaluations:
        assert read_json(path)["log_likelihood"] != 123.0


def test_a_changed_profile_does_not_reuse_finished_runs(tmp_path, finished):
    out = copy_of(finished, tmp_path)
    changed = tmp_path / "changed.toml"
    changed.write_text(MINI.read_text().replace("iterations = 150", "iterations = 140"))
    with pytest.raises(RunError, match="another configuration.*--force"):
        reproduce(changed, out, progress=False)
    assert (out / "metrics.json").exists()  # refused before anything was touched


def test_a_run_killed_between_its_first_files_resumes(tmp_path, tiny_data):
    """config.toml marks a started run; a kill right after it (before any checkpoint, or,
    with an older flowbelief, before standardizer.json) still resumes to a whole run."""
    config = tiny_config(tiny_data["bimodal"], {"kind": "history"}, "gru")
    run = tmp_path / "run"
    train_run(config, run, progress=False)
    for name in ("checkpoint.pt", "model.pt", "loss.csv", "metrics.json", "standardizer.json"):
        (run / name).unlink()
    with pytest.raises(RunError, match="--resume"):
        train_run(config, run, progress=False)
    train_run(config, run, resume=True, progress=False)
    load(run)


def test_force_unmarks_a_finished_directory_before_deleting_it(tmp_path, finished, tiny_runs,
                                                               monkeypatch):
    """A kill in the middle of reproduce --force's deletion leaves an unfinished directory;
    train --force never deletes the old run before the new one has finished."""
    import flowbelief.runs.pipeline as pipeline

    out = copy_of(finished, tmp_path)
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    weights = (run / "model.pt").read_bytes()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(shutil, "rmtree", interrupted)
        with pytest.raises(KeyboardInterrupt):
            reproduce(MINI, out, force=True, progress=False)
    assert not (out / "metrics.json").exists()
    # train --force: interrupted while training, or unable to start, the old run stays
    config = load_config(run / "config.toml")
    with monkeypatch.context() as patch:
        patch.setattr(pipeline, "fit", interrupted)
        with pytest.raises(KeyboardInterrupt):
            train_run(config, run, force=True, progress=False)
    missing = dataclasses.replace(config, data=dataclasses.replace(config.data,
                                                                   path=str(tmp_path / "x.h5")))
    with pytest.raises(Exception, match="no such file"):
        train_run(missing, run, force=True, progress=False)
    assert (run / "metrics.json").exists() and (run / "model.pt").read_bytes() == weights
    load(run)
    # and a --force that finishes replaces it, leaving nothing beside it
    train_run(dataclasses.replace(config, train=dataclasses.replace(config.train, seed=5)),
              run, force=True, progress=False)
    assert load(run).config.train.seed == 5
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
