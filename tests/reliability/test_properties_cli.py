"""Property-based tests of the command line: random options, values, files and typos end
in exit status 0 with a correct output, or a non-zero status with one ``Error:`` line that
names the problem; never a traceback, never a hang."""

import itertools
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import event, given
from hypothesis import strategies as st

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets

from .helpers import assert_clean_cli_failure, examples, time_limit

counter = itertools.count()
number_text = st.one_of(
    st.sampled_from(["0", "-1", "1", "2", "0.5", "nan", "inf", "-inf", "1e-30", "1e30",
                     "1e300", "abc", "", "3.5e38", "0x10"]),
    st.floats(allow_nan=False).map(repr), st.integers(-5, 40).map(str))
typos = st.sampled_from(["--bogus", "--trajectorie", "-Z", "--out=", "--seed=", "extra"])


def invoke(args, seconds=60):
    with time_limit(seconds):
        return CliRunner().invoke(main, [str(a) for a in args])


SIMULATE_OPTIONS = ["--trajectories", "--seed", "--keep-prob", "--dt", "--horizon", "--v0",
                    "--obs-sigma", "--sigma-phi", "--wheel-base", "--switch-time", "--variant",
                    "--format"]


@examples(40)
@given(scenario=st.sampled_from(["unimodal", "bimodal", "bimodal", "trimodal", ""]),
       options=st.lists(st.tuples(st.sampled_from(SIMULATE_OPTIONS),
                                  st.one_of(st.sampled_from(["0.1", "0.5", "1", "3", "4"]),
                                            number_text, st.sampled_from(
                                                ["published", "paper-text", "flowbelief"]))),
                        max_size=3),
       typo=st.one_of(st.none(), st.none(), typos))
def test_simulate_with_random_options(tmp_path_factory, scenario, options, typo):
    out = tmp_path_factory.mktemp("sim") / "out.h5"
    args = ["simulate", scenario, "--out", out, "-n", "5"]
    for name, value in options:
        args += [name, value]
    if typo:
        args.append(typo)
    result = invoke(args)
    if result.exit_code == 0:
        event("simulated")
        assert datasets.load(out).num_points >= 0 and "Traceback" not in result.output
    else:
        event("refused")
        assert_clean_cli_failure(result)
        assert not out.exists()


TRAIN_KEYS = ["train.iterations", "train.batch_size", "train.lr", "train.eval_every",
              "train.seed", "train.clip_grad", "train.schedule", "train.on_nonfinite",
              "task.window", "task.min_history", "task.kind", "task.known_time",
              "model.kind", "model.flow.transforms", "model.flow.hidden",
              "model.conditioner.kind", "model.conditioner.hidden", "model.options.wat",
              "data.split", "wat", "train.wat", "model.flow"]
set_values = st.one_of(number_text, st.sampled_from(
    ["true", "[4]", "[0]", "[-1]", "[0.5, 0.5, 0.0]", "[1, 0, 0]", "'cosine'", "'skip'",
     "'temporal'", "'filter'", "'mdn'", "'ukf'", "'gru'", "'bogus'", "{", "'a' 'b'"]))


@pytest.fixture(scope="module")
def data_file(tiny_data):
    return tiny_data["bimodal"]


@examples(30)
@given(settings=st.lists(st.tuples(st.sampled_from(TRAIN_KEYS), set_values), max_size=2),
       flags=st.lists(st.sampled_from([["--window", "2"], ["--family", "nsf"],
                                       ["--schedule", "cosine"], ["--conditioner", "rnn"],
                                       ["--model", "mdn"], ["--task", "filter"],
                                       ["--window", "0"], ["--lr", "0"], ["--seed", "-1"],
                                       ["--batch-size", "0"], ["--task", "temporal"],
                                       ["--known-time"], ["--model", "cvae"], ["--resume"],
                                       ["--force"], ["--schedule", "x"]]),
                      max_size=2),
       typo=st.one_of(st.none(), st.none(), typos))
def test_train_with_random_settings(tmp_path_factory, data_file, settings, flags, typo):
    out = tmp_path_factory.mktemp("train") / f"run{next(counter)}"
    args = ["train", "--data", data_file, "--out", out, "--iterations", "2",
            "--batch-size", "16", "--set", "train.eval_every=1", "--set", "train.val_size=20",
            "--set", "model.flow.transforms=1", "-q"]
    for key, value in settings:
        if key in ("train.iterations", "train.batch_size", "model.flow.transforms"):
            value = value if value in ("0", "-1", "abc", "", "nan", "1e30") else "2"
        args += ["--set", f"{key}={value}"]
    for flag in flags:
        args += flag
    if typo:
        args.append(typo)
    result = invoke(args, seconds=120)
    if result.exit_code == 0:
        event("trained")
        assert (out / "metrics.json").exists(), result.output
    else:
        event("refused")
        assert_clean_cli_failure(result)


csv_cells = st.sampled_from(["nan", "inf", "", "x", "1e30", "1e300", "-0", " 3 ", "1,2"])
FLAWS = ["header", "columns", "cell", "unsorted", "repeat", "empty", "header only", "binary",
         "blank lines"]


@st.composite
def history_files(draw):
    """A valid history CSV (time,obs_x,obs_y; increasing times) or one with a single flaw."""
    length = draw(st.integers(1, 6))
    times = np.cumsum(np.full(length, 0.5))
    rows = [[repr(float(t)), repr(draw(st.floats(-60, 60))), repr(draw(st.floats(-60, 60)))]
            for t in times]
    header = "time,obs_x,obs_y"
    flaw = draw(st.sampled_from(["none"] * len(FLAWS) + FLAWS))
    if flaw == "header":
        header = draw(st.sampled_from(["time,obs_x", "t,x,y", "time,obs_x,obs_y,z", "x"]))
    elif flaw == "columns":
        rows[draw(st.integers(0, length - 1))].append("1.0")
    elif flaw == "cell":
        rows[draw(st.integers(0, length - 1))][draw(st.integers(0, 2))] = draw(csv_cells)
    elif flaw == "unsorted" and length > 1:
        rows.reverse()
    elif flaw == "repeat" and length > 1:
        rows[1][0] = rows[0][0]
    elif flaw == "empty":
        header, rows = "", []
    elif flaw == "header only":
        rows = []
    lines = [header, *(",".join(r) for r in rows)]
    text = ("\n\n" if flaw == "blank lines" else "\n").join(lines) + "\n"
    return b"\xff\xfe" + text.encode() if flaw == "binary" else text.encode()


@examples(30)
@given(content=history_files(), at=st.one_of(st.none(), number_text))
def test_predict_with_random_history_files(tmp_path_factory, tiny_runs, content, at):
    history = tmp_path_factory.mktemp("predict") / "h.csv"
    history.write_bytes(content)
    args = ["predict", tiny_runs["history"], "--history", history]
    if at is not None:
        args += ["--at", at]
    result = invoke(args)
    if result.exit_code == 0:
        event("predicted")
        assert "mean:" in result.output and "HPD region 0.95" in result.output
    else:
        event("refused")
        assert_clean_cli_failure(result)


@examples(40)
@given(command=st.sampled_from(["simulate", "train", "evaluate", "predict", "export",
                                "reproduce"]),
       option=st.text(st.characters(codec="ascii", categories=["L", "N"]), min_size=1,
                      max_size=8))
def test_unknown_options_are_named(command, option):
    result = invoke([command, f"--zz{option}"])
    assert_clean_cli_failure(result, r"no such option|missing")


@pytest.mark.parametrize("args,message", [
    (["evaluate", "{run}", "--split", "nope"], "nope"),
    (["evaluate", "{run}", "--kl-draws", "0"], "kl-draws"),
    (["evaluate", "{run}", "--coverage-contexts", "-1"], "coverage-contexts"),
    (["evaluate", "{run}", "--data", "{missing}"], "no such file"),
    (["evaluate", "{unfinished}"], "unfinished"),
    (["predict", "{run}"], "--history"),
    (["predict", "{run}", "--history", "{missing}"], "no such file"),
    (["predict", "{run}", "--samples", "0", "--out", "{tmp}/s.csv"], "samples"),
    (["predict", "{temporal}", "--at", "1e300"], "float32"),
    (["predict", "{temporal}", "--at", "nan"], "NaN"),
    (["export", "{run}", "--out", "{tmp}/e", "--max-steps", "0"], "max-steps"),
    (["reproduce", "--profile", "nonexistent"], "unknown profile"),
    (["reproduce", "--profile", "{bad_profile}", "--out", "{tmp}/r"], "wat"),
    (["train", "--config", "{binary}", "--out", "{tmp}/x"], "UTF-8"),
    (["train", "--config", "{tmp}", "--out", "{tmp}/x"], "config"),
    (["simulate", "unimodal", "-n", "3", "--dt", "1e-30", "--out", "{tmp}/a.h5"], "steps"),
    (["simulate", "unimodal", "-n", "10000000000000", "--out", "{tmp}/a.h5"], "points"),
    (["simulate", "unimodal", "-n", "3", "--v0", "1e308", "--sigma-v", "1e308", "--out",
      "{tmp}/a.h5"],
     "overflowed"),
    (["nosuchcommand"], "No such command"),
])
def test_bad_invocations_fail_with_specific_messages(tmp_path, tiny_runs, args, message):
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    for name in ("config.toml", "model.pt", "standardizer.json"):
        (unfinished / name).write_bytes((tiny_runs["history"] / name).read_bytes())
    (tmp_path / "bad.toml").write_text('[profile]\nextends = "tiny"\nwat = 1\n'
                                       '[overrides.history-lstm]\nwat = 2\n')
    (tmp_path / "binary.toml").write_bytes(b"[train]\niterations = \xff\xfe\n")
    names = {"run": tiny_runs["history"], "temporal": tiny_runs["temporal"],
             "missing": tmp_path / "missing.csv", "tmp": tmp_path, "unfinished": unfinished,
             "bad_profile": tmp_path / "bad.toml", "binary": tmp_path / "binary.toml"}
    result = invoke([a.format(**names) for a in args])
    assert_clean_cli_failure(result, message)


@pytest.mark.slow
def test_the_installed_entry_point_fails_cleanly(tmp_path):
    """The same through ``python -m flowbelief`` in a process of its own, with a timeout:
    status 1, the message on stderr, no traceback."""
    broken = tmp_path / "broken.h5"
    broken.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(200))
    for args, message in [
        (["train", "--data", broken, "--out", tmp_path / "r", "-q"], "broken.h5"),
        (["simulate", "unimodal", "--keep-prob", "0", "--out", tmp_path / "a.h5"],
         "keep-prob"),
    ]:
        done = subprocess.run([sys.executable, "-m", "flowbelief", *map(str, args)],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode != 0
        assert "Traceback" not in done.stderr and message in done.stderr, done.stderr
        assert done.stderr.strip().splitlines()[-1].startswith("Error"), done.stderr
    assert not (tmp_path / "r").exists() and not (tmp_path / "a.h5").exists()
    np.testing.assert_equal(sorted(p.name for p in tmp_path.iterdir()), ["broken.h5"])
