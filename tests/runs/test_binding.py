"""Runs are bound to their data: an absolute path, a run-relative one and the file's
fingerprint; another file under the same name is refused; evaluations of other splits and
files go to their own files."""

import json
import shutil

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import RunConfig, load_config
from flowbelief.data import hdf5 as datasets
from flowbelief.data.seal import fingerprint
from flowbelief.errors import RunError
from flowbelief.runs.binding import DataMismatch
from flowbelief.runs.pipeline import evaluate_run, evaluation_path, train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def config(path, iterations=6):
    return RunConfig.from_dict({
        "data": {"path": str(path)}, "task": {"kind": "history"},
        "model": {"conditioner": {"kind": "gru"}, "flow": {"transforms": 2}},
        "train": {"iterations": iterations, "batch_size": 32, "eval_every": 3,
                  "val_size": 100}})


@pytest.fixture()
def project(tmp_path, monkeypatch):
    """A project directory with a data file, trained from inside it with a relative path."""
    root = tmp_path / "project"
    root.mkdir()
    datasets.save(simulate(VehicleConfig.bimodal(), 120, seed=1), root / "b.h5")
    monkeypatch.chdir(root)
    train_run(config("b.h5"), root / "run", progress=False)
    return root


def score(run, **kwargs):
    return evaluate_run(run, coverage_contexts=20, kl_draws=1, **kwargs)


def test_the_run_records_an_absolute_path_and_the_fingerprint(project):
    saved = load_config(project / "run" / "config.toml")
    assert saved.data.path == str((project / "b.h5").resolve())
    described = json.loads((project / "run" / "data.json").read_text())
    assert described["path_from_run"] == "../b.h5"
    assert described["fingerprint"] == fingerprint(project / "b.h5")
    assert described["fingerprint"].startswith("sha256:")


def test_evaluate_from_another_directory_scores_the_runs_own_file(project, tmp_path,
                                                                  monkeypatch):
    here = score(project / "run")
    elsewhere = tmp_path / "other"
    elsewhere.mkdir()
    datasets.save(simulate(VehicleConfig(), 80, seed=9), elsewhere / "b.h5")  # a decoy
    monkeypatch.chdir(elsewhere)
    there = score(project / "run")
    assert there["log_likelihood"] == here["log_likelihood"]
    assert there["data_fingerprint"] == fingerprint(project / "b.h5")


def test_a_different_file_under_the_runs_path_is_refused(project):
    run = project / "run"
    before = fingerprint(project / "b.h5")
    datasets.save(simulate(VehicleConfig.bimodal(), 120, seed=2), project / "b.h5")
    after = fingerprint(project / "b.h5")
    with pytest.raises(DataMismatch) as caught:
        score(run)
    message = str(caught.value)
    assert str(project / "b.h5") in message and before in message and after in message
    assert not (run / "evaluation.json").exists()
    assert score(run, accept_data_change=True)["data_fingerprint"] == after
    result = CliRunner().invoke(main, ["evaluate", str(run)])
    assert result.exit_code == 1 and "--accept-data-change" in result.output
    # train --resume refuses it too (an unfinished run on the old file)
    (run / "metrics.json").unlink()
    with pytest.raises(DataMismatch, match="not the data file"):
        train_run(load_config(run / "config.toml"), run, resume=True, progress=False)


def test_a_moved_project_finds_its_data_by_the_run_relative_path(project, tmp_path,
                                                                 monkeypatch):
    expected = score(project / "run")["log_likelihood"]
    moved = tmp_path / "moved"
    shutil.move(project, moved)
    monkeypatch.chdir(tmp_path)
    assert score(moved / "run")["log_likelihood"] == expected


def test_a_missing_file_says_where_the_path_came_from(project):
    (project / "b.h5").unlink()
    with pytest.raises(RunError, match=r"no such file \(the path comes from .*config\.toml; "
                                       r"--data FILE"):
        score(project / "run")


def test_each_split_and_data_file_has_its_own_evaluation_file(project, tmp_path):
    run = project / "run"
    test = score(run)
    val = score(run, split="val")
    other = tmp_path / "other.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=4), other)
    elsewhere = score(run, data_path=other)
    files = {p.name for p in run.glob("evaluation*.json")}
    assert "evaluation.json" in files and "evaluation-val.json" in files
    assert evaluation_path(run, other).name in files and len(files) == 3
    assert json.loads((run / "evaluation.json").read_text())["n"] == test["n"]
    assert json.loads((run / "evaluation-val.json").read_text())["split"] == "val"
    assert val["n"] != elsewhere["n"] or val["data"] != elsewhere["data"]
    assert elsewhere["data_fingerprint"] == fingerprint(other)
