"""Issue #39, round three, reuse of runs and benchmark work: the reporter's attempts again.

Every reused artefact (the benchmark's imported data, runs and evaluations, a run's data
file, its weights and checkpoint, a finished run under ``--resume``) is keyed by what
produced it and redone or refused, with one line saying which, when the key differs.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets
from flowbelief.data.seal import fingerprint
from flowbelief.errors import RunError
from flowbelief.runs.binding import DataMismatch
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import evaluate_run, train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate
from tests.data.eth_ucy_files import make_release, release_tracks, write_recording
from tests.reliability.conftest import tiny_config
from tests.reliability.helpers import assert_clean_cli_failure

SCENE = "hotel"


def bench_args(root, out, iterations=3, samples=20):
    return ["benchmark", "eth-ucy", str(root), "--out", str(out), "--iterations",
            str(iterations), "--samples", str(samples), "-q"]


@pytest.fixture(scope="module")
def finished_benchmark(tmp_path_factory):
    """A synthetic one-scene release and a finished benchmark on it (3 flow iterations)."""
    base = tmp_path_factory.mktemp("bench")
    root = make_release(base / "release", scenes=(SCENE,), pedestrians=12, seed=1)
    result = CliRunner().invoke(main, bench_args(root, base / "out"))
    assert result.exit_code == 0, result.output
    return base


@pytest.fixture()
def benchmark_copy(finished_benchmark, tmp_path):
    """A private copy of the finished benchmark (release and output): (root, out)."""
    shutil.copytree(finished_benchmark, tmp_path / "b")
    return tmp_path / "b" / "release", tmp_path / "b" / "out"


def run_metrics(out, model):
    return json.loads((out / "runs" / SCENE / model / "metrics.json").read_text())


def test_item07_more_iterations_retrain_the_flow(benchmark_copy):
    """"`benchmark eth-ucy` reruns reuse stale work silently: a rerun with --iterations 40
    reuses the 20-iteration flow while metrics.json and the report say 40." """
    root, out = benchmark_copy
    result = CliRunner().invoke(main, bench_args(root, out, iterations=4))
    assert result.exit_code == 0, result.output
    said = [line for line in result.output.splitlines() if "train.iterations" in line]
    assert len(said) == 1 and re.search(r"hotel: flow: retrain", said[0]), result.output
    assert "4" in said[0] and "3" in said[0], said
    assert run_metrics(out, "flow")["iterations"] == 4
    assert "training cv" not in result.output  # cv and cv-kalman: nothing changed for them
    metrics = json.loads((out / "metrics.json").read_text())
    assert "4 iterations" in metrics["protocol"]["flow"]
    evaluation = json.loads((out / "runs" / SCENE / "flow" / "evaluation.json").read_text())
    assert evaluation["model_fingerprint"] == fingerprint(out / "runs" / SCENE / "flow"
                                                          / "model.pt")


def test_item07_other_samples_rescore_without_retraining(benchmark_copy):
    """The same rerun with other evaluation settings (--samples): the scores are redone,
    the runs kept, one line per model saying why."""
    root, out = benchmark_copy
    result = CliRunner().invoke(main, bench_args(root, out, samples=21))
    assert result.exit_code == 0, result.output
    assert "training" not in result.output and "retrain" not in result.output
    rescored = [line for line in result.output.splitlines() if "re-scor" in line]
    assert len(rescored) == 3 and all("coverage_samples" in line for line in rescored), \
        result.output
    for model in ("flow", "cv", "cv-kalman"):
        saved = json.loads((out / "runs" / SCENE / model / "evaluation.json").read_text())
        assert saved["settings"]["coverage_samples"] == 21


def test_item07_changed_release_files_are_imported_again(benchmark_copy):
    """"a rerun after the release files changed reuses the old DIR/data/*.h5." """
    root, out = benchmark_copy
    before = datasets.load(out / "data" / f"{SCENE}-test.h5")
    test_file = sorted((root / SCENE / "test").glob("*.txt"))[0]
    tracks = next(iter(release_tracks((SCENE,), pedestrians=5, seed=7).values()))
    write_recording(test_file, tracks, seed=3)
    result = CliRunner().invoke(main, bench_args(root, out))
    assert result.exit_code == 0, result.output
    said = [line for line in result.output.splitlines() if "re-import" in line]
    assert len(said) == 1 and test_file.name in said[0], result.output
    after = datasets.load(out / "data" / f"{SCENE}-test.h5")
    assert len(after) != len(before)
    metrics = json.loads((out / "metrics.json").read_text())
    evaluation = json.loads((out / "runs" / SCENE / "cv" / "evaluation.json").read_text())
    assert metrics[SCENE]["cv"]["n"] == evaluation["n"]
    assert "re-scor" in result.output  # the scores on the old test files are redone


def sha256(path):
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def test_item07_metrics_hold_a_manifest_that_the_rerun_checks(benchmark_copy):
    """Outputs rule: the benchmark's result is written last with a manifest of the hashes
    of the files it consists of, and the rerun's reuse check verifies it."""
    root, out = benchmark_copy
    metrics = json.loads((out / "metrics.json").read_text())
    manifest = metrics["manifest"]
    for name in ("report.md", f"data/{SCENE}-train.h5", f"data/{SCENE}-test.h5",
                 f"runs/{SCENE}/flow/model.pt", f"runs/{SCENE}/cv/evaluation.json"):
        assert manifest[name] == sha256(out / name), name
    original = datasets.load(out / "data" / f"{SCENE}-test.h5")
    # a valid, sealed file of the wrong content under the test split's name
    shutil.copy(out / "data" / f"{SCENE}-val.h5", out / "data" / f"{SCENE}-test.h5")
    result = CliRunner().invoke(main, bench_args(root, out))
    assert result.exit_code == 0, result.output
    assert re.search(rf"data/{SCENE}-test\.h5.*(changed|differs)", result.output), \
        result.output
    assert "re-import" in result.output
    imported = datasets.load(out / "data" / f"{SCENE}-test.h5")
    assert (len(imported), imported.num_points) == (len(original), original.num_points)
    again = json.loads((out / "metrics.json").read_text())
    assert again[SCENE] == metrics[SCENE]


# --- runs --------------------------------------------------------------------------------------
def small_data(path, seed):
    datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=seed), path)
    return path


def small_run(data, run, iterations=4, seed=0):
    train_run(tiny_config(data, {"kind": "history"}, "gru", iterations=iterations,
                          eval_every=2, seed=seed), run, progress=False)
    return run


def score(run, **kwargs):
    return evaluate_run(run, coverage_contexts=20, kl_draws=1, write=False, **kwargs)


def test_item13_a_copied_project_uses_its_own_matching_data(tmp_path):
    """"A copied project refuses its own data (the absolute path is tried first and a
    fingerprint mismatch there wins over a matching file at the run-relative path)." """
    project = tmp_path / "project"
    project.mkdir()
    small_run(small_data(project / "b.h5", seed=1), project / "run")
    copy = tmp_path / "copy"
    shutil.copytree(project, copy)
    small_data(project / "b.h5", seed=2)  # the original project's file changes
    scores = score(copy / "run")
    assert scores["data_fingerprint"] == fingerprint(copy / "b.h5")
    assert str(copy / "b.h5") in scores["data"]
    result = CliRunner().invoke(main, ["evaluate", str(copy / "run"), "--coverage-contexts",
                                       "20", "--kl-draws", "1"])
    assert result.exit_code == 0, result.output
    # train --resume too: of the finished run, then of the same run unfinished
    resume = ["train", "--resume", "--out", str(copy / "run"), "-q"]
    result = CliRunner().invoke(main, resume)
    assert result.exit_code == 0 and "already finished" in result.output, result.output
    (copy / "run" / "metrics.json").unlink()
    result = CliRunner().invoke(main, resume)
    assert result.exit_code == 0 and "wrote" in result.output, result.output
    described = json.loads((copy / "run" / "data.json").read_text())
    assert described["path_from_run"] == "../b.h5"
    assert described["fingerprint"] == fingerprint(copy / "b.h5")
    small_data(copy / "b.h5", seed=3)  # now neither file is the run's
    with pytest.raises(DataMismatch) as caught:
        score(copy / "run")
    message = str(caught.value)
    assert str(project / "b.h5") in message and str(copy / "b.h5") in message, message
    assert "--accept-data-change" in message


def test_item16_resume_of_a_finished_run_checks_its_settings_and_data(tmp_path):
    """"`train --resume` on a finished run ignores new settings and a changed data file and
    exits 0 with the old summary." """
    data = small_data(tmp_path / "d.h5", seed=1)
    run = small_run(data, tmp_path / "run")
    summary = (run / "metrics.json").read_bytes()
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run),
                                       "--iterations", "7", "-q"])
    assert_clean_cli_failure(result, r"train\.iterations", "7", "4", "--force")
    assert result.exit_code in (1, 2)
    assert (run / "metrics.json").read_bytes() == summary
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "-q"])
    assert result.exit_code == 0, result.output
    assert "already finished" in result.output and "wrote" not in result.output
    small_data(data, seed=2)  # another file under the run's path
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "-q"])
    assert_clean_cli_failure(result, re.escape(str(data)), "fingerprint", "--force")
    assert (run / "metrics.json").read_bytes() == summary


def test_item17_a_foreign_model_or_checkpoint_is_refused(tmp_path):
    """"Another run's model.pt or checkpoint.pt copied into a run is used silently." """
    ours = small_run(small_data(tmp_path / "a.h5", seed=1), tmp_path / "a")
    theirs = small_run(small_data(tmp_path / "b.h5", seed=2), tmp_path / "b")  # same settings
    load(ours)
    shutil.copy(ours / "model.pt", tmp_path / "own-model.pt")
    shutil.copy(theirs / "model.pt", ours / "model.pt")
    with pytest.raises(RunError, match=re.escape(str(ours / "model.pt"))):
        load(ours)
    result = CliRunner().invoke(main, ["evaluate", str(ours)])
    assert_clean_cli_failure(result, re.escape(str(ours / "model.pt")), "another run")
    shutil.copy(tmp_path / "own-model.pt", ours / "model.pt")
    load(ours)
    (ours / "metrics.json").unlink()  # an interrupted run, resumed with the other's checkpoint
    shutil.copy(theirs / "checkpoint.pt", ours / "checkpoint.pt")
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(ours), "-q"])
    assert_clean_cli_failure(result, re.escape(str(ours / "checkpoint.pt")), "another run")
    assert not (ours / "metrics.json").exists()
