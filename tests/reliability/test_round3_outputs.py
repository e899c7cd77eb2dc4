"""Issue #39, round three, outputs: the second round of the same attempts.

A command writes only regular files that it creates or that ``--force`` lets it replace: a
device, a FIFO, a socket or a directory at an output path is refused, and so is a symbolic
link (flowbelief does not write through links: the message names the link's target); an
output that is one of the command's inputs is refused even with ``--force``; an export is
published as a whole or not at all (its manifest, written last, holds the SHA-256 of each
program and the reader checks them); a full disk still shows ``evaluate``'s scores and
leaves no lock file.
"""

import hashlib
import json
import os
import re
import resource
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.errors import OutputError
from flowbelief.files import atomic_path

from .helpers import assert_clean_cli_failure, time_limit

ROOT = os.geteuid() == 0


def invoke(args, seconds=120):
    with time_limit(seconds):
        return CliRunner().invoke(main, [str(a) for a in args])


def _kind(path: Path) -> str:
    """What is at ``path`` (not following a link)."""
    mode = os.lstat(path).st_mode
    for name, test in (("link", stat.S_ISLNK), ("fifo", stat.S_ISFIFO), ("char", stat.S_ISCHR),
                       ("socket", stat.S_ISSOCK), ("dir", stat.S_ISDIR), ("file", stat.S_ISREG)):
        if test(mode):
            return name
    return "other"


def _make(kind: str, path: Path) -> str:
    """Put a ``kind`` at ``path``; returns the message the refusal must contain."""
    if kind == "fifo":
        os.mkfifo(path)
        return "FIFO"
    if kind == "device":  # a copy of /dev/null (major 1, minor 3): never the real one
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        return "device"
    if kind == "dir":
        path.mkdir()
        return "directory"
    if kind == "link":
        target = path.with_name(path.name + ".target")
        target.write_text("the link's target\n")
        path.symlink_to(target)
        return "symbolic link"
    raise AssertionError(kind)


def _leftovers(where: Path) -> list[str]:
    return sorted(p.name for p in where.rglob("*")
                  if ".tmp" in p.name or p.name.endswith(".lock"))


def _dev_null_intact() -> None:
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode), "the real /dev/null was replaced"


@pytest.fixture(scope="module")
def history(tmp_path_factory):
    path = tmp_path_factory.mktemp("round3") / "h.csv"
    path.write_text("time,obs_x,obs_y\n0,0,0\n0.1,1,0\n0.2,2,0\n")
    return path


# --- item 1 ----------------------------------------------------------------------------------
KINDS = ["fifo", "dir", "link"] + (["device"] if ROOT else [])


@pytest.mark.parametrize("kind", KINDS + ["socket"])
def test_item01_atomic_path_refuses_a_target_that_is_not_a_regular_file(tmp_path, kind):
    """'As root, predict runs/a --history h.csv --samples 10 --out /dev/null turned
    /dev/null (and, in another attempt, /dev/full) into a regular file: the atomic rename
    lands on whatever is there.'"""
    if kind == "socket":  # AF_UNIX paths are short: a short directory of its own
        where = Path(tempfile.mkdtemp(prefix="fb", dir="/tmp"))
        target, expected = where / "s", "socket"
        server = socket.socket(socket.AF_UNIX)
        server.bind(str(target))
    else:
        where, target = tmp_path, tmp_path / "out.csv"
        expected = _make(kind, target)
    before = _kind(target)
    try:
        with pytest.raises(OutputError, match=expected) as caught:
            with atomic_path(target) as tmp:
                tmp.write_text("x\n")
        assert str(target) in str(caught.value)
        assert _kind(target) == before
        assert _leftovers(where) == []
    finally:
        if kind == "socket":
            server.close()
            shutil.rmtree(where)
    _dev_null_intact()


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """The two part files of 'simulate --part I/2' (blocks of 3 trajectories), for merge."""
    import flowbelief.vehicle.simulator as simulator

    root = tmp_path_factory.mktemp("parts")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(simulator, "CHUNK", 3)
        for i in (1, 2):
            result = invoke(["simulate", "bimodal", "-n", "6", "--part", f"{i}/2", "--out",
                             root / f"p{i}.h5"])
            assert result.exit_code == 0, result.output
    return [root / "p1.h5", root / "p2.h5"]


def _commands(tmp: Path, runs: dict, parts: list, history: Path) -> dict:
    """Each command's arguments, given the output path it must leave alone."""
    run = runs["history"]
    return {
        "simulate --out": lambda out: ["simulate", "bimodal", "-n", "5", "--force", "--out",
                                       out],
        "simulate --plot": lambda out: ["simulate", "bimodal", "-n", "5", "--force", "--out",
                                        tmp / "s.h5", "--plot", out],
        "import": lambda out: ["import", history, "--no-id", "--obs-cols", "obs_x,obs_y",
                               "--force", "--out", out],
        "merge": lambda out: ["merge", *parts, "--force", "--out", out],
        "predict --out": lambda out: ["predict", run, "--history", history, "--samples", "5",
                                      "--force", "--out", out],
        "predict --plot": lambda out: ["predict", run, "--history", history, "--force",
                                       "--plot", out],
        "export": lambda out: ["export", run, "--max-steps", "4", "--force", "--out",
                               out.with_name(out.name.removesuffix(".json"))],
    }


FILE_OUTPUTS = ["simulate --out", "simulate --plot", "import", "merge", "predict --out",
                "predict --plot", "export"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", FILE_OUTPUTS)
def test_item01_no_command_replaces_a_device_fifo_or_link_even_with_force(
        tmp_path, tiny_runs, parts, history, command, kind):
    """'An output path that is a device, a FIFO or a symlink is replaced ... check every
    command's --out: /dev/null must survive every command's --out.'"""
    out = tmp_path / {"export": "P.json", "simulate --plot": "out.png", "predict --plot":
                      "out.png", "predict --out": "out.csv"}.get(command, "out.h5")
    expected = _make(kind, out)
    before = _kind(out)
    target = out.with_name(out.name + ".target")
    result = invoke(_commands(tmp_path, tiny_runs, parts, history)[command](out))
    assert_clean_cli_failure(result, expected)
    assert str(out) in result.output
    assert _kind(out) == before
    if kind == "link":
        assert target.read_text() == "the link's target\n"
    assert _leftovers(tmp_path) == []
    _dev_null_intact()


@pytest.mark.parametrize("flags", [[], ["--json"]])
def test_item01_evaluate_leaves_a_fifo_at_its_evaluation_file(tmp_path, tiny_runs, flags):
    """'Then check every command's --out (... evaluate --json/out ...)': the evaluation file
    that evaluate writes into the run is an output too."""
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    (run / "evaluation.json").unlink(missing_ok=True)
    os.mkfifo(run / "evaluation.json")
    result = invoke(["evaluate", run, "--coverage-contexts", "20", *flags])
    assert_clean_cli_failure(result, "FIFO", "evaluation.json")
    assert re.search("log.likelihood", result.output)  # the scores come before the refusal
    assert _kind(run / "evaluation.json") == "fifo"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("command", ["train", "reproduce"])
def test_item01_directory_outputs_refuse_a_fifo_with_its_name(tmp_path, tiny_data, command):
    """'Then check every command's --out (simulate, import, train, ..., reproduce ...)':
    train and reproduce said only 'Error: 17' for a FIFO at --out (refused now before the
    command starts: its lock is never taken beside a FIFO, a device or a socket)."""
    out = tmp_path / "out"
    os.mkfifo(out)
    args = {"train": ["train", "--data", tiny_data["bimodal"], "--iterations", "2",
                      "--batch-size", "16", "-q", "--out", out],
            "reproduce": ["reproduce", "--profile", "tiny", "-q", "--out", out]}[command]
    result = invoke(args)
    assert_clean_cli_failure(result, "FIFO")
    assert str(out) in result.output
    assert _kind(out) == "fifo"


def test_item01_the_real_dev_null_survives_predict(tiny_runs, history):
    """'predict runs/a --history h.csv --samples 10 --out /dev/null turned /dev/null into a
    regular file' (the refusal comes before anything is written: the command checks its
    outputs first)."""
    from flowbelief.files import check_output

    with pytest.raises(OutputError, match="device"):
        check_output(Path("/dev/null"), force=True)  # refuses before anything is written
    result = invoke(["predict", tiny_runs["history"], "--history", history, "--samples", "10",
                     "--out", "/dev/null", "--force"])
    assert_clean_cli_failure(result, "/dev/null", "device")
    assert "belief over" not in result.output  # refused before the model is even loaded
    _dev_null_intact()


# --- item 8 ----------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def exported(tmp_path_factory, estimators):
    """Two exports of two different models: P (the GRU history flow) and Q (temporal)."""
    from flowbelief.export import export_estimator

    root = tmp_path_factory.mktemp("exports")
    export_estimator(estimators["history"], root / "P", max_steps=4)
    export_estimator(estimators["temporal"], root / "Q", max_steps=4)
    return root


def _copy_prefix(source: Path, prefix: Path) -> None:
    for suffix in (".log_prob.pt2", ".sample.pt2", ".json"):
        shutil.copyfile(source.with_name(source.name + suffix),
                        prefix.with_name(prefix.name + suffix))


def test_item08_the_manifest_holds_each_programs_sha256(exported):
    """'P.json holds no hashes of the programs, so nothing can tell.'"""
    manifest = json.loads((exported / "P.json").read_text())
    for name in ("log_prob", "sample"):
        entry = manifest["programs"][name]
        program = exported / entry["file"]
        assert entry["file"] == f"P.{name}.pt2"
        assert entry["sha256"] == _sha256(program)
        assert entry["bytes"] == program.stat().st_size


def test_item08_a_mix_of_two_exports_is_refused_naming_the_file(tmp_path, exported):
    """'A killed export leaves a prefix that mixes two models: P.log_prob.pt2 from the new
    run, P.sample.pt2 and P.json from the old.'"""
    from flowbelief.export import load_programs

    _copy_prefix(exported / "P", tmp_path / "P")
    programs = load_programs(tmp_path / "P")  # a whole export loads
    assert set(programs) >= {"log_prob", "sample", "description"}
    shutil.copyfile(exported / "Q.log_prob.pt2", tmp_path / "P.log_prob.pt2")
    with pytest.raises(ValueError, match=r"P\.log_prob\.pt2") as caught:
        load_programs(tmp_path / "P")
    assert "P.json" in str(caught.value)


def test_item08_an_export_killed_between_its_files_is_never_taken_for_whole(
        tmp_path, exported, estimators, monkeypatch):
    """'A killed export leaves a prefix that mixes two models' -- killed here (an exception
    that nothing catches, like SIGKILL) right after its first program is renamed into
    place, over a whole older export of another model."""
    import flowbelief.files
    from flowbelief.export import export_estimator, load_programs

    _copy_prefix(exported / "Q", tmp_path / "P")  # the old export, of the temporal model
    real_replace, renamed = os.replace, []

    def killed_after_first(source, target):  # noqa: ANN001, ANN202
        if renamed:
            raise KeyboardInterrupt("killed")
        real_replace(source, target)
        renamed.append(Path(target).name)

    monkeypatch.setattr(flowbelief.files.os, "replace", killed_after_first)
    with pytest.raises(KeyboardInterrupt):
        export_estimator(estimators["history"], tmp_path / "P", max_steps=4)
    monkeypatch.undo()
    assert renamed and renamed[0].endswith(".pt2")  # one new program is in place
    with pytest.raises(ValueError, match=r"P\.(json|log_prob\.pt2|sample\.pt2)"):
        load_programs(tmp_path / "P")


# --- item 12 ---------------------------------------------------------------------------------
def test_item12_predict_and_export_refuse_an_existing_output_without_force(
        tmp_path, tiny_runs, history):
    """'predict --out and export --out overwrite existing files without --force.'"""
    run = tiny_runs["history"]
    samples = tmp_path / "s.csv"
    samples.write_text("keep me\n")
    result = invoke(["predict", run, "--history", history, "--samples", "5", "--out",
                     samples])
    assert_clean_cli_failure(result, "exists", "--force")
    assert samples.read_text() == "keep me\n"
    (tmp_path / "P.sample.pt2").write_text("keep me too\n")
    result = invoke(["export", run, "--max-steps", "4", "--out", tmp_path / "P"])
    assert_clean_cli_failure(result, r"P\.sample\.pt2", "exists", "--force")
    assert (tmp_path / "P.sample.pt2").read_text() == "keep me too\n"
    assert not (tmp_path / "P.json").exists() and not (tmp_path / "P.log_prob.pt2").exists()
    result = invoke(["predict", run, "--history", history, "--samples", "5", "--out", samples,
                     "--force"])
    assert result.exit_code == 0, result.output
    assert len(samples.read_text().splitlines()) == 6  # a header and five samples


def test_item12_an_output_that_is_an_input_is_refused_even_with_force(tmp_path, tiny_runs,
                                                                      history):
    """'predict --out and export --out overwrite existing files without --force, even the
    --history input itself.'"""
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    mine = tmp_path / "h.csv"
    shutil.copyfile(history, mine)
    alias = tmp_path / "alias.csv"
    os.link(mine, alias)  # the same file under another name
    text = mine.read_text()
    for out, force in ((mine, []), (mine, ["--force"]), (alias, ["--force"])):
        result = invoke(["predict", run, "--history", mine, "--samples", "5", "--out", out,
                         *force])
        assert_clean_cli_failure(result, "same file", "--history")
        assert mine.read_text() == text
    result = invoke(["predict", run, "--history", mine, "--force", "--plot", run / "model.pt"])
    assert_clean_cli_failure(result, "model.pt", "same file")
    metrics = (run / "metrics.json").read_bytes()
    result = invoke(["export", run, "--max-steps", "4", "--force", "--out", run / "metrics"])
    assert_clean_cli_failure(result, "metrics.json", "same file")
    assert (run / "metrics.json").read_bytes() == metrics
    assert _leftovers(tmp_path) == []


def test_item12_merge_refuses_an_output_that_is_one_of_its_parts(tmp_path, parts):
    """'... even the --history input itself': merge --force onto one of its own parts would
    read the part while replacing it."""
    mine = [tmp_path / "p1.h5", tmp_path / "p2.h5"]
    for source, copy in zip(parts, mine, strict=True):
        shutil.copyfile(source, copy)
    before = mine[0].read_bytes()
    result = invoke(["merge", *mine, "--force", "--out", mine[0]])
    assert_clean_cli_failure(result, "same file", "part 1")
    assert mine[0].read_bytes() == before


def test_item12_plot_loss_keeps_an_existing_file_and_its_input(tmp_path, tiny_runs):
    """'... overwrite existing files without --force': plot-loss --out too (its default,
    RUN_DIR/loss.png, is its own figure and is redrawn)."""
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["history"], run)
    mine = tmp_path / "mine.png"
    mine.write_text("keep me\n")
    assert_clean_cli_failure(invoke(["plot-loss", run, "--out", mine]), "exists", "--force")
    assert mine.read_text() == "keep me\n"
    losses = (run / "loss.csv").read_bytes()
    result = invoke(["plot-loss", run, "--out", run / "loss.csv", "--force"])
    assert_clean_cli_failure(result, "same file", "loss.csv")
    assert (run / "loss.csv").read_bytes() == losses
    for _ in range(2):
        result = invoke(["plot-loss", run])
        assert result.exit_code == 0, result.output
    assert invoke(["plot-loss", run, "--out", mine, "--force"]).exit_code == 0
    assert mine.read_bytes().startswith(b"\x89PNG")


# --- item 15 ---------------------------------------------------------------------------------
@pytest.fixture()
def full_disk(tmp_path):
    """A directory on a tmpfs of its own (root), to be filled by the test; else None."""
    where = tmp_path / "disk"
    where.mkdir()
    if not ROOT or shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(where)],
            capture_output=True).returncode != 0:
        yield None
        return
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _fill(where: Path) -> None:
    """Fill the file system of ``where`` to its last byte."""
    fd = os.open(where / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)


def _no_file_can_grow() -> None:  # a full disk without root: a file-size limit of 0 bytes
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))


def test_item15_evaluate_on_a_full_disk_prints_its_scores_and_leaves_no_lock(
        full_disk, tmp_path, tiny_runs):
    """'On a full disk evaluate prints no scores and no path (the lock write fails first)
    and leaves a 0-byte lock.'"""
    where = full_disk or tmp_path / "limited"
    run = where / "run"
    shutil.copytree(tiny_runs["history"], run)
    (run / "evaluation.json").unlink(missing_ok=True)
    if full_disk is not None:
        _fill(full_disk)
    result = subprocess.run([sys.executable, "-m", "flowbelief", "evaluate", str(run),
                             "--coverage-contexts", "20"], capture_output=True, text=True,
                            timeout=300, preexec_fn=None if full_disk else _no_file_can_grow)
    text = result.stdout + result.stderr
    assert result.returncode == 1, text
    errors = [line for line in text.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and str(run / "evaluation.json") in errors[0], text
    cause = "no space left" if full_disk else "file-size limit"
    assert cause in errors[0] and "Traceback" not in text, text
    assert "log-likelihood" in result.stdout, text  # the scores, before the failed write
    assert _leftovers(where) == [], text
    assert not (run / "evaluation.json").exists()


def test_item15_a_lock_whose_holder_cannot_be_written_still_locks(tmp_path):
    """'... (the lock write fails first) and leaves a 0-byte lock': the lock is taken all the
    same, a second writer is refused, and the file goes when it is released."""
    script = (
        "import resource, signal, sys\n"
        "from flowbelief.locks import InUse, exclusive\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))\n"
        "with exclusive(sys.argv[1]):\n"
        "    try:\n"
        "        with exclusive(sys.argv[1]):\n"
        "            print('taken twice')\n"
        "    except InUse as error:\n"
        "        print('refused:', error)\n")
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path / "out.csv")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "refused:" in result.stdout and "in use" in result.stdout, result.stdout
    assert _leftovers(tmp_path) == []
