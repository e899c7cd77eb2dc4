import numpy as np
from click.testing import CliRunner

from flowbelief import datasets
from flowbelief.cli import main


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
