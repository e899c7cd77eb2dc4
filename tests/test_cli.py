import numpy as np
import pytest
import torch
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets


def test_help_lists_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0 and "simulate" in result.output


def test_simulate_writes_and_refuses_overwrite(tmp_path):
    out = tmp_path / "u.h5"
    png = tmp_path / "u.png"
    runner = CliRunner()
    result = runner.invoke(main, ["simulate", "unimodal", "-n", "50", "--seed", "1", "--out",
                                  str(out), "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert png.stat().st_size > 1000
    ds = datasets.load(out)
    assert len(ds) == 50 and ds.metadata["seed"] == 1
    again = runner.invoke(main, ["simulate", "unimodal", "-n", "50", "--out", str(out)])
    assert again.exit_code != 0 and "--force" in again.output
    forced = runner.invoke(main, ["simulate", "unimodal", "-n", "50", "--seed", "2", "--out",
                                  str(out), "--force"])
    assert forced.exit_code == 0
    assert datasets.load(out).metadata["seed"] == 2


def test_simulate_no_noise_and_published_format(tmp_path):
    out = tmp_path / "p.h5"
    result = CliRunner().invoke(main, ["simulate", "unimodal", "-n", "20", "--no-noise",
                                       "--keep-prob", "1", "--format", "published",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    ds = datasets.load(out)
    assert np.allclose(ds[0].states[-1], [78.7349, 34.3548], atol=1e-4)


def test_simulate_bad_options(tmp_path):
    runner = CliRunner()
    for args, message in [
        (["simulate", "trimodal"], "trimodal"),
        (["simulate", "unimodal", "-n", "-3", "--out", str(tmp_path / "a.h5")], "-3"),
        (["simulate", "unimodal", "--dt", "nan", "--out", str(tmp_path / "a.h5")], "finite"),
        (["simulate", "unimodal", "--keep-prob", "2", "--out", str(tmp_path / "a.h5")], "2"),
    ]:
        result = runner.invoke(main, args)
        assert result.exit_code != 0 and message in result.output
        assert "Traceback" not in result.output


def test_train_and_evaluate_from_the_command_line(tmp_path):
    import json

    runner = CliRunner()
    data = tmp_path / "b.h5"
    assert runner.invoke(main, ["simulate", "bimodal", "-n", "200", "--out", str(data)]
                         ).exit_code == 0
    run = tmp_path / "run"
    args = ["train", "--data", str(data), "--task", "history", "--conditioner", "rnn",
            "--iterations", "20", "--batch-size", "64", "--seed", "1", "--out", str(run),
            "--set", "model.flow.transforms=2", "--set", "train.eval_every=10", "-q"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    config = (run / "config.toml").read_text()
    assert 'kind = "rnn"' in config and "transforms = 2" in config
    again = runner.invoke(main, args)
    assert again.exit_code != 0 and "--force" in again.output
    result = runner.invoke(main, ["evaluate", str(run), "--json", "--coverage-contexts", "50"])
    assert result.exit_code == 0, result.output
    scores = json.loads(result.output)
    assert scores["n"] > 0 and set(scores["coverage"]) == {"0.68", "0.95", "0.997"}
    table = runner.invoke(main, ["evaluate", str(run), "--coverage-contexts", "50"])
    assert "log-likelihood, standardized" in table.output
    # --device: honoured (the same scores on the CPU named explicitly), refused cleanly
    # where the device does not exist
    named = runner.invoke(main, ["evaluate", str(run), "--json", "--coverage-contexts", "50",
                                 "--device", "cpu"])
    assert json.loads(named.output)["log_likelihood"] == scores["log_likelihood"]
    for device, message in [("gpu", "unknown device 'gpu'"),
                            ("cuda:99", "CUDA device")]:
        for command in (["evaluate", str(run)], ["predict", str(run), "--at", "1"]):
            bad = runner.invoke(main, [*command, "--device", device])
            assert bad.exit_code == 1 and message in bad.output, bad.output
            assert "Traceback" not in bad.output
    if torch.cuda.is_available():  # the same scores on a GPU
        on_gpu = runner.invoke(main, ["evaluate", str(run), "--json", "--coverage-contexts",
                                      "50", "--device", "cuda"])
        assert on_gpu.exit_code == 0, on_gpu.output
        assert json.loads(on_gpu.output)["log_likelihood"] == pytest.approx(
            scores["log_likelihood"], abs=1e-4)


def test_train_rejects_bad_options_before_work(tmp_path):
    runner = CliRunner()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[train]\niterations = 'ten'\n")
    for args, message in [
        (["train", "--config", str(cfg), "--out", str(tmp_path / "r")], "train.iterations"),
        (["train", "--set", "train.lr=-1", "--out", str(tmp_path / "r")], "train.lr"),
        (["train", "--set", "model.flow.wat=1", "--out", str(tmp_path / "r")], "wat"),
        (["train", "--out", str(tmp_path / "r")], "data.path"),
        (["train", "--data", str(tmp_path / "none.h5"), "--out", str(tmp_path / "r")],
         "no such file"),
        (["evaluate", str(tmp_path / "nothing")], "no such run directory"),
    ]:
        result = runner.invoke(main, args)
        assert result.exit_code != 0, args
        assert message in result.output, (args, result.output)
        assert "Traceback" not in result.output
    assert not (tmp_path / "r").exists()


def test_simulate_in_parts_and_merge(tmp_path, monkeypatch):
    import flowbelief.vehicle.simulator as simulator

    monkeypatch.setattr(simulator, "CHUNK", 30)  # 4 blocks from 100 trajectories
    runner = CliRunner()
    whole = tmp_path / "whole.h5"
    assert runner.invoke(main, ["simulate", "bimodal", "-n", "100", "--out", str(whole)]
                         ).exit_code == 0
    parts = []
    for i in (1, 2):
        parts.append(tmp_path / f"part{i}.h5")
        result = runner.invoke(main, ["simulate", "bimodal", "-n", "100", "--part", f"{i}/2",
                                      "--out", str(parts[-1])])
        assert result.exit_code == 0 and f"part {i} of 2" in result.output, result.output
    result = runner.invoke(main, ["merge", *map(str, parts), "--out", str(tmp_path / "m.h5")])
    assert result.exit_code == 0, result.output
    a, b = datasets.load(whole), datasets.load(tmp_path / "m.h5")
    assert np.array_equal(a.observations, b.observations) and a.metadata == b.metadata
    for bad in ("0/2", "3/2", "x"):
        result = runner.invoke(main, ["simulate", "bimodal", "--part", bad, "--out",
                                      str(tmp_path / "bad.h5")])
        assert result.exit_code != 0 and "--part" in result.output


def test_train_streaming_flag(tmp_path):
    runner = CliRunner()
    data = tmp_path / "b.h5"
    assert runner.invoke(main, ["simulate", "bimodal", "-n", "150", "--out", str(data)]
                         ).exit_code == 0
    result = runner.invoke(main, ["train", "--data", str(data), "--streaming", "--conditioner",
                                  "rnn", "--iterations", "10", "--batch-size", "32", "-q",
                                  "--set", "model.flow.transforms=2", "--set",
                                  "data.cache_blocks=2", "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    assert "streaming = true" in (tmp_path / "run" / "config.toml").read_text()


def test_help_and_argument_errors_need_no_torch():
    """--help and a bad option answer without importing torch (fast: no 2-6 s start)."""
    import subprocess
    import sys

    code = ("import sys\nfrom click.testing import CliRunner\nfrom flowbelief.cli import main\n"
            "for args in (['--help'], ['train', '--help'], ['train', '--bogus'], "
            "['simulate', '--help']):\n"
            "    CliRunner().invoke(main, args)\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_ctrl_c_during_train_says_how_to_resume(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    data = tmp_path / "b.h5"
    assert CliRunner().invoke(main, ["simulate", "bimodal", "-n", "100", "--out", str(data)]
                              ).exit_code == 0
    run = tmp_path / "run"
    # A shell without job control starts background commands with SIGINT ignored, and
    # Python keeps an ignored SIGINT; the child gets the default disposition, as from a
    # terminal, so that Ctrl-C reaches it wherever the suite runs.
    child = subprocess.Popen(
        [sys.executable, "-m", "flowbelief", "train", "--data", str(data), "--conditioner",
         "gru", "--iterations", "100000", "--batch-size", "32", "--set",
         "train.eval_every=5", "-q", "--out", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 120
        while not (run / "checkpoint.pt").exists() and time.time() < deadline:
            time.sleep(0.1)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
    finally:
        child.kill()  # never left training in the background
        child.wait()
    assert child.returncode == 130, err
    assert f"continue it with: flowbelief train --resume --out {run}" in err
    assert "Traceback" not in err and "Aborted" not in err


@pytest.mark.parametrize("command", ["train", "evaluate", "reproduce"])
def test_threads_sets_torchs_threads_and_rejects_nonsense(command, tmp_path, monkeypatch):
    """``--threads N`` gives PyTorch N threads for the command (shards side by side take one
    each); 0 or a word is refused with a message naming the option."""
    import flowbelief.experiments as experiments

    before = torch.get_num_threads()
    wanted = before + 1  # not what it runs with already (the suite's workers take one each)
    seen = {}

    def shard_status(profile, out):  # reproduce --status, recording the threads it ran with
        seen["threads"] = torch.get_num_threads()
        return [{"item": 1, "run": "r", "seed": 0, "state": "not started"}]

    monkeypatch.setattr(experiments, "shard_status", shard_status)
    try:
        if command == "reproduce":
            result = CliRunner().invoke(main, ["reproduce", "--profile", "tiny", "--out",
                                               str(tmp_path), "--status", "--threads",
                                               str(wanted)])
            assert result.exit_code == 0, result.output
            assert seen["threads"] == wanted
        for bad in ("0", "two"):
            result = CliRunner().invoke(main, [command, "--threads", bad])
            assert result.exit_code != 0 and "--threads" in result.output, result.output
    finally:
        torch.set_num_threads(before)


def test_every_commands_help_needs_no_torch():
    """Each command's --help (and ``python -m flowbelief.cli``) answers without torch."""
    import subprocess
    import sys

    commands = [[name] for name in main.commands] + [["benchmark", "eth-ucy"]]
    code = ("import sys\nfrom click.testing import CliRunner\nfrom flowbelief.cli import main\n"
            f"for args in {commands!r}:\n"
            "    result = CliRunner().invoke(main, [*args, '--help'])\n"
            "    assert result.exit_code == 0 and 'Usage:' in result.output, args\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    shown = subprocess.run([sys.executable, "-m", "flowbelief.cli", "--help"], check=True,
                           capture_output=True, text=True).stdout
    assert "Usage:" in shown and "simulate" in shown


def test_the_choices_are_the_librarys():
    from flowbelief import registry
    from flowbelief.data import eth_ucy, tables
    from flowbelief.models import conditioners, flows
    from flowbelief.models.names import CONDITIONERS, FAMILIES

    def choices(command, name):
        (param,) = [p for p in main.commands[command].params if p.name == name]
        return list(param.type.choices)

    assert choices("train", "model_kind") == list(registry.names())
    assert choices("train", "conditioner") == list(CONDITIONERS) == \
        list(conditioners.CONDITIONERS)
    assert choices("train", "family") == list(FAMILIES) == list(flows.FAMILIES)
    assert choices("import", "table_format") == [*tables.FORMATS, eth_ucy.FORMAT]


def test_each_module_of_the_command_line_is_small():
    from pathlib import Path

    import flowbelief.cli

    modules = sorted(Path(flowbelief.cli.__file__).parent.glob("*.py"))
    assert len(modules) >= 6
    for module in modules:
        assert len(module.read_text().splitlines()) < 400, module.name


def test_plot_calibration_draws_the_saved_evaluation(tmp_path):
    """plot-calibration draws SBC and TARP from evaluation.json (no re-scoring); without
    one, or with an older one lacking them, it says to run evaluate first."""
    import json

    from flowbelief.files import read_json, write_json

    runner = CliRunner()
    data = tmp_path / "b.h5"
    assert runner.invoke(main, ["simulate", "bimodal", "-n", "80", "--out", str(data)]
                         ).exit_code == 0
    run = tmp_path / "run"
    result = runner.invoke(main, ["train", "--data", str(data), "--model", "cv-kalman",
                                  "--out", str(run), "-q"])
    assert result.exit_code == 0, result.output
    missing = runner.invoke(main, ["plot-calibration", str(run)])
    assert missing.exit_code == 1 and "evaluate" in missing.output
    assert "no such file" in missing.output and "Traceback" not in missing.output
    result = runner.invoke(main, ["evaluate", str(run), "--json", "--coverage-contexts", "60"])
    assert result.exit_code == 0, result.output
    scores = json.loads(result.output)
    assert set(scores["sbc"]["dimensions"][0]) >= {"histogram", "p", "verdict"}
    assert len(scores["tarp"]["ecp"]) == len(scores["tarp"]["alpha"])
    result = runner.invoke(main, ["plot-calibration", str(run)])
    assert result.exit_code == 0, result.output
    assert (run / "calibration.png").stat().st_size > 1000  # the default, redrawn each time
    assert runner.invoke(main, ["plot-calibration", str(run)]).exit_code == 0
    mine = tmp_path / "mine.png"
    assert runner.invoke(main, ["plot-calibration", str(run), "-o", str(mine)]).exit_code == 0
    again = runner.invoke(main, ["plot-calibration", str(run), "-o", str(mine)])
    assert again.exit_code != 0 and "--force" in again.output
    assert runner.invoke(main, ["plot-calibration", str(run), "-o", str(mine), "--force"]
                         ).exit_code == 0
    assert not list(tmp_path.glob(".mine.png.*"))  # no temporary file left
    older = {k: v for k, v in read_json(run / "evaluation.json").items()
             if k not in ("sbc", "tarp")}
    write_json(older, run / "evaluation.json")
    old = runner.invoke(main, ["plot-calibration", str(run), "-o", str(mine), "--force"])
    assert old.exit_code == 1 and "no SBC / TARP scores" in old.output
    assert "flowbelief evaluate" in old.output and "Traceback" not in old.output
