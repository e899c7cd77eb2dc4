"""Corrupted files: every truncation or bit flip of a dataset, checkpoint, model, config or
JSON file that flowbelief wrote is detected and reported with the file and the problem (or
changes nothing that is read); loading never runs code from a file; files of another
format version are refused with a clear message."""

import hashlib
import os
import pickle
import shutil
import warnings

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import event, given
from hypothesis import strategies as st

from flowbelief.cli import main
from flowbelief.config import CHECKSUM_LINE, EditedConfigWarning, load_config
from flowbelief.data import hdf5 as datasets
from flowbelief.data.published import save_published
from flowbelief.data.trajectories import DatasetError
from flowbelief.errors import RunError
from flowbelief.files import read_checkpoint, read_json, save_torch
from flowbelief.runs.estimator import load
from flowbelief.runs.training import TrainingError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

from .helpers import assert_clean_cli_failure, examples, time_limit

damage = st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7),
                   st.sampled_from(["flip"] * 4 + ["truncate"]))


def damaged(source, target, where, bit, kind):
    """``source`` copied to ``target`` with one bit flipped (or cut off) at ``where`` (0..1)."""
    raw = bytearray(source.read_bytes())
    position = int(where * len(raw))
    if kind == "truncate":
        raw = raw[:position]
    else:
        raw[position] ^= 1 << bit
    target.write_bytes(bytes(raw))
    return target


def same_dataset(a, b):
    def meta(d):
        return {k: v for k, v in d.metadata.items() if k != "source"}  # the file's own name

    return all(np.array_equal(getattr(a, k), getattr(b, k))
               for k in ("times", "states", "observations", "offsets")) and \
        (a.state_names, a.observation_names, meta(a)) == (b.state_names, b.observation_names,
                                                          meta(b))


# --- HDF5 datasets ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("h5")
    original = simulate(VehicleConfig.bimodal(), 40, seed=2)
    own = datasets.save(original, root / "own.h5")
    published = save_published(original, root / "published.h5")
    return {"own": (own, original), "published": (published, datasets.load(published))}


@examples(60)
@given(layout=st.sampled_from(["own", "published"]), hit=damage)
def test_damaged_datasets_are_reported(tmp_path_factory, dataset_files, layout, hit):
    source, original = dataset_files[layout]
    path = damaged(source, tmp_path_factory.mktemp("bad") / "d.h5", *hit)
    with time_limit(20):  # libhdf5 can loop forever on damaged metadata: never reached
        try:
            back = datasets.load(path)
        except DatasetError as error:
            event("detected")
            assert str(path) in str(error)
            return
    event("harmless")  # e.g. a flip in the unused part of the seal's block
    assert same_dataset(back, original)


@pytest.fixture(scope="module")
def chunked_file(tmp_path_factory):
    """A file written block by block (``TrajectoryWriter``, as ``simulate`` writes)."""
    original = simulate(VehicleConfig.bimodal(), 40, seed=2)
    path = tmp_path_factory.mktemp("chunked") / "chunked.h5"
    with datasets.TrajectoryWriter(path, original.metadata) as writer:
        for start in range(0, 40, 15):
            writer.append(original.subset(range(start, min(start + 15, 40))))
    return path, original


@examples(40)
@given(reader=st.sampled_from(["load", "range"]), hit=damage)
def test_damaged_chunked_files_are_reported(tmp_path_factory, chunked_file, reader, hit):
    source, original = chunked_file
    path = damaged(source, tmp_path_factory.mktemp("bad") / "c.h5", *hit)
    with time_limit(20):
        try:
            if reader == "load":
                back = datasets.load(path)
            else:
                with datasets.TrajectoryFile(path) as f:
                    back = f.read(0, len(f))
        except DatasetError as error:
            event("detected")
            assert str(path) in str(error)
            return
    event("harmless")
    assert same_dataset(back, original)


def test_unsealed_files_are_still_checked_array_by_array(tmp_path, dataset_files):
    path = tmp_path / "d.h5"
    shutil.copy(dataset_files["own"][0], path)
    with h5py.File(path, "r+") as f:  # another program edits the file (and breaks its seal)
        f.attrs["metadata"] = f.attrs["metadata"].replace('"seed": 2', '"seed": 3')
    with pytest.raises(DatasetError, match="d.h5: corrupted or truncated"):
        datasets.load(path)
    with open(path, "r+b") as handle:
        handle.write(bytes(80))  # the seal gone: the attribute checksum still sees it
    with pytest.raises(DatasetError, match="d.h5: attributes are corrupted"):
        datasets.load(path)


def test_datasets_of_another_format_version_are_refused(tmp_path):
    path = tmp_path / "future.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "flowbelief-trajectories"
        f.attrs["format_version"] = 99
        f.create_dataset("times", data=np.zeros(1))
    with pytest.raises(DatasetError, match="future.h5: format version 99, this flowbelief "
                                           "reads 1"):
        datasets.load(path)
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(DatasetError, match="text.h5: not a readable HDF5 file"):
        datasets.load(tmp_path / "text.h5")


# --- run directories: checkpoints, models, configs, JSON --------------------------------------
def copy_run(run, tmp_path_factory):
    target = tmp_path_factory.mktemp("run") / "run"
    shutil.copytree(run, target)
    return target


@examples(40)
@given(name=st.sampled_from(["model.pt", "checkpoint.pt"]), hit=damage)
def test_damaged_checkpoints_are_reported(tmp_path_factory, tiny_runs, name, hit):
    run = copy_run(tiny_runs["history"], tmp_path_factory)
    original = read_checkpoint(run / name)
    damaged(tiny_runs["history"] / name, run / name, *hit)
    try:
        data = read_checkpoint(run / name)
    except TrainingError as error:
        event("detected")
        assert str(run / name) in str(error)
        if name == "model.pt":
            with pytest.raises(RunError, match=str(run / name)):
                load(run)
        return
    event("harmless")  # zip padding, or a header field torch does not read
    key = "state_dict" if name == "model.pt" else "model"
    assert all(torch.equal(original[key][k], data[key][k]) for k in original[key])


def test_a_flipped_weight_is_caught_although_torch_reads_it(tmp_path, tiny_runs):
    """torch's loader ignores the zip CRCs: a flip inside a tensor loads silently; the
    checksum stored beside the contents catches it."""
    import zipfile

    path = tmp_path / "model.pt"
    shutil.copy(tiny_runs["history"] / "model.pt", path)
    with zipfile.ZipFile(path) as archive:
        record = max((i for i in archive.infolist() if "/data/" in i.filename),
                     key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    start = record.header_offset + 30 + len(record.filename) + len(record.extra)
    raw[start + record.file_size // 2] ^= 0x10
    path.write_bytes(bytes(raw))
    torch.load(path, weights_only=True)  # torch alone does not notice
    with pytest.raises(TrainingError, match="model.pt: corrupted"):
        read_checkpoint(path)


@examples(40)
@given(hit=damage)
def test_damaged_configs_are_reported_or_read_unchanged(tmp_path_factory, tiny_runs, hit):
    run = copy_run(tiny_runs["history"], tmp_path_factory)
    damaged(tiny_runs["history"] / "config.toml", run / "config.toml", *hit)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            estimator = load(run)
        except RunError as error:
            event("detected")
            assert str(run / "config.toml") in str(error)
            return
    edited = [w for w in caught if issubclass(w.category, EditedConfigWarning)]
    if estimator.config == load_config(tiny_runs["history"] / "config.toml"):
        event("harmless")  # e.g. the checksum line's own text, or 'e' <-> 'E' in a float
        return
    event("changed, used with a warning")  # an edit that still reads as a configuration
    assert len(edited) == 1 and str(run / "config.toml") in str(edited[0].message)


@examples(40)
@given(name=st.sampled_from(["standardizer.json", "metrics.json"]), hit=damage)
def test_damaged_json_files_are_reported(tmp_path_factory, tiny_runs, name, hit):
    run = copy_run(tiny_runs["history"], tmp_path_factory)
    damaged(tiny_runs["history"] / name, run / name, *hit)
    try:
        values = read_json(run / name)
    except ValueError as error:
        event("detected")
        assert str(run / name) in str(error)
        if name == "standardizer.json":
            with pytest.raises(RunError, match=str(run / name)):
                load(run)
        return
    event("harmless")  # whitespace
    assert values == read_json(tiny_runs["history"] / name)


def test_a_hand_edited_config_is_used_with_a_warning(tmp_path, tiny_runs):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    text = (run / "config.toml").read_text()
    (run / "config.toml").write_text(text.replace("iterations = 10", "iterations = 11"))
    with pytest.warns(EditedConfigWarning, match="config.toml: changed since flowbelief wrote"):
        assert load(run).config.train.iterations == 11  # used as edited
    result = CliRunner().invoke(main, ["evaluate", str(run), "--coverage-contexts", "50"])
    assert result.exit_code == 0, result.output
    assert "Warning: " in result.output and "config.toml: changed since" in result.output
    assert "Traceback" not in result.output
    (run / "config.toml").write_text(text.split("\n", 1)[1])  # no checksum line: as written
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load(run).config.train.iterations == 10
    (run / "config.toml").write_text(text.replace("iterations = 10", "iterations = [1"))
    with pytest.raises(RunError, match="not valid TOML.*checksum does not match"):
        load(run)


def test_a_corrupted_checkpoint_stops_resume_with_its_name(tmp_path, tiny_runs):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    (run / "metrics.json").unlink()  # an interrupted run
    damaged(run / "checkpoint.pt", run / "checkpoint.pt", 0.5, 0, "truncate")
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "-q"])
    assert_clean_cli_failure(result, "checkpoint.pt: (corrupted|not a readable)")


# --- safe loading -----------------------------------------------------------------------------
class Payload:
    """Unpickling this runs a shell command (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("writer", ["torch", "torch-legacy", "pickle"])
@pytest.mark.parametrize("name", ["model.pt", "checkpoint.pt"])
def test_loading_never_runs_code_from_a_file(tmp_path, tiny_runs, writer, name):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    marker = tmp_path / "code-ran"
    evil = {**read_checkpoint(run / name), "extra": Payload(marker)}
    if writer == "torch":
        torch.save(evil, run / name)
    elif writer == "torch-legacy":
        torch.save(evil, run / name, _use_new_zipfile_serialization=False)
    else:
        (run / name).write_bytes(pickle.dumps(evil))
    if name == "model.pt":
        with pytest.raises(RunError, match="model.pt: not a readable checkpoint"):
            load(run)
    else:
        (run / "metrics.json").unlink()
        result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "-q"])
        assert_clean_cli_failure(result, "checkpoint.pt: not a readable checkpoint")
    assert not marker.exists()


# --- other versions ---------------------------------------------------------------------------
def rewrite(path, **changes):
    """Re-save a checkpoint with ``changes`` (and a valid checksum): a well-formed file from
    another version."""
    data = read_checkpoint(path)
    for key, value in changes.items():
        node = data
        *parents, last = key.split(".")
        for parent in parents:
            node = node[parent]
        node[last] = value
    save_torch(data, path)


@pytest.mark.parametrize("change,message", [
    ({"version": 99}, "model.pt: model format version 99; this flowbelief reads version 1"),
    ({"format": "something-else"}, "model.pt: not a flowbelief model checkpoint"),
    ({"kind": "hologram"}, "model.pt: unknown estimator kind 'hologram'"),
    ({"config.flow.warp_drive": 1}, "model.pt: .*warp_drive"),
])
def test_models_from_another_version_are_refused(tmp_path, tiny_runs, change, message):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    rewrite(run / "model.pt", **change)
    with pytest.raises(RunError, match=message):
        load(run)


def test_checkpoints_from_another_version_are_refused(tmp_path, tiny_runs):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    (run / "metrics.json").unlink()
    rewrite(run / "checkpoint.pt", version=2)
    result = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "-q"])
    assert_clean_cli_failure(result, "checkpoint.pt: checkpoint format version 2, this "
                                     "flowbelief resumes version 1")


def test_configs_from_another_version_are_refused(tmp_path, tiny_runs):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    body = (run / "config.toml").read_text().split("\n", 1)[1] + "\n[cloud]\nregion = 'eu'\n"
    digest = hashlib.sha256(body.encode()).hexdigest()
    (run / "config.toml").write_text(CHECKSUM_LINE + digest + "\n" + body)
    with pytest.raises(RunError, match=r"config.toml: unknown key\(s\) in the configuration: "
                                       r"\['cloud'\]"):
        load(run)
