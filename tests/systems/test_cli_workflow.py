"""A system written outside the package, in one file, through the command line alone:
simulate, train a flow over its full state (an angle among it), build the particle filter,
the UKF and the EKF, and score each against the particle filter."""

import json
import math
from pathlib import Path

from click.testing import CliRunner

from flowbelief.cli import main

PENDULUM = Path(__file__).resolve().parents[2] / "examples" / "pendulum.py"


def _ok(*args: str) -> str:
    result = CliRunner().invoke(main, list(args))
    assert result.exit_code == 0, result.output
    return result.output


def test_own_system_through_the_cli(tmp_path: Path) -> None:
    data = tmp_path / "p.h5"
    _ok("simulate", "--system", f"{PENDULUM}:Pendulum", "-n", "60", "--every", "2",
        "--horizon", "4", "--set", "system.damping=0.3", "-o", str(data))
    common = ["--data", str(data), "--task", "filter", "--target", "theta,omega"]
    _ok("train", *common, "--model", "pf", "--set", "model.options.particles=256",
        "--out", str(tmp_path / "pf"))
    _ok("train", *common, "--iterations", "30", "--batch-size", "64",
        "--out", str(tmp_path / "flow"))
    scores = {}
    for kind in ("flow", "ukf", "ekf"):
        if kind != "flow":
            _ok("train", *common, "--model", kind, "--out", str(tmp_path / kind))
        out = _ok("evaluate", str(tmp_path / kind), "--against", str(tmp_path / "pf"),
                  "--json", "--coverage-contexts", "100")
        scores[kind] = json.loads(out)
    for kind, result in scores.items():
        assert result["against"]["n"] == scores["flow"]["against"]["n"] > 0, kind
        assert math.isfinite(result["log_likelihood"]), kind  # the UKF's is -1e9 here
    config = (tmp_path / "flow" / "config.toml").read_text()
    assert "theta" in config
    checkpoint = json.loads((tmp_path / "flow" / "data.json").read_text())
    assert checkpoint  # the run records what it was trained on


def test_bad_targets_and_systems_get_one_clear_error(tmp_path: Path) -> None:
    data = tmp_path / "p.h5"
    _ok("simulate", "--system", "pendulum", "-n", "20", "--every", "2", "--horizon", "2",
        "-o", str(data))
    for args, message in [
        (["--model", "pf", "--target", "theta"], "predicts its full state"),
        (["--model", "ekf", "--target", "height"], "observation columns"),
        (["--model", "ukf", "--task", "history"], "target time is unknown"),
        (["--model", "pf", "--set", "model.options.lag=3"], "options of the vehicle's pf"),
    ]:
        task = [] if "--task" in args else ["--task", "filter"]
        result = CliRunner().invoke(main, ["train", "--data", str(data), *task, *args,
                                           "--out", str(tmp_path / "r"), "--force"])
        assert result.exit_code != 0 and message in result.output, (args, result.output)
    vehicle = tmp_path / "v.h5"
    _ok("simulate", "unimodal", "-n", "20", "-o", str(vehicle))
    result = CliRunner().invoke(main, ["train", "--data", str(vehicle), "--task", "filter",
                                       "--model", "ekf", "--out", str(tmp_path / "e")])
    assert result.exit_code != 0 and "needs data simulated from a system" in result.output


def test_a_system_with_inputs_through_the_cli(tmp_path: Path) -> None:
    """The inputs are recorded beside the observations; the flow reads them in its context,
    the filters in their predicts; the exact Kalman filter (ekf) is the yardstick."""
    data = tmp_path / "c.h5"
    result = CliRunner().invoke(main, ["simulate", "--system", "linear-controlled", "-n", "10",
                                       "-o", str(data)])
    assert result.exit_code != 0 and "observe every step (--every 1)" in result.output
    out = _ok("simulate", "--system", "linear-controlled", "-n", "80", "--every", "1",
              "--horizon", "2", "-o", str(data))
    assert "inputs acceleration" in out
    common = ["--data", str(data), "--task", "filter"]
    _ok("train", *common, "--model", "ekf", "--out", str(tmp_path / "ekf"))
    _ok("train", *common, "--model", "pf", "--set", "model.options.particles=1024",
        "--out", str(tmp_path / "pf"))
    _ok("train", *common, "--iterations", "200", "--batch-size", "128",
        "--out", str(tmp_path / "flow"))
    for kind in ("pf", "flow"):
        scored = json.loads(_ok("evaluate", str(tmp_path / kind), "--against",
                                str(tmp_path / "ekf"), "--json", "--coverage-contexts", "50"))
        gap = scored["log_likelihood"] - scored["against"]["log_likelihood"]
        assert scored["against"]["n"] > 100 and math.isfinite(gap), kind
        assert gap < 0.1, (kind, gap)  # nothing beats the exact filter beyond its noise
    result = CliRunner().invoke(main, ["train", *common[:2], "--task", "history",
                                       "--known-time", "--model", "ekf",
                                       "--out", str(tmp_path / "h")])
    assert result.exit_code != 0 and "future inputs" in result.output, result.output
