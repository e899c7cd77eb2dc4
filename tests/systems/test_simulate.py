"""Simulating any system: shapes, schedule, seeds, workers, records and the CLI."""

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5
from flowbelief.systems import make_system, record
from flowbelief.systems.simulate import Schedule, simulate, simulate_file
from tests.systems.test_loading import FILE_SYSTEM


def _entry(name: str = "pendulum", **parameters: float) -> dict:
    return record(name, make_system(name, parameters))


def test_regular_schedule_and_full_states() -> None:
    data = simulate(_entry(), Schedule(dt=0.1, horizon=2.0, every=5), 30, seed=3)
    assert len(data) == 30 and data.num_points == 30 * 5  # steps 0, 5, 10, 15, 20
    np.testing.assert_allclose(data.times[:5], [0.0, 0.5, 1.0, 1.5, 2.0])
    assert data.state_names == ("theta", "omega")
    assert data.metadata["angles"] == ["theta"]
    assert data.metadata["default_target"] == ["theta", "omega"]
    assert (np.abs(data.states[:, 0]) <= np.pi).all()
    # the observation is drawn from the state at its own step
    residual = data.observations[:, 0] + np.cos(data.states[:, 0])
    assert abs(residual.std() - 0.05) < 0.01


def test_drop_out_rate() -> None:
    data = simulate(_entry(), Schedule(dt=0.1, horizon=10.0, keep_prob=0.2), 500, seed=0)
    assert abs(data.num_points / (500 * 101) - 0.2) < 0.01


def test_seeded_and_block_independent(tmp_path: Path) -> None:
    entry, schedule = _entry(), Schedule(dt=0.5, horizon=3.0, keep_prob=0.5)
    a = simulate(entry, schedule, 40, seed=1)
    b = simulate(entry, schedule, 40, seed=1)
    c = simulate(entry, schedule, 40, seed=2)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.states[:10], c.states[:10])
    one = simulate_file(entry, schedule, 40, tmp_path / "one.h5", seed=1)
    two = simulate_file(entry, schedule, 40, tmp_path / "two.h5", seed=1, workers=2)
    np.testing.assert_array_equal(hdf5.load(one).states, hdf5.load(two).states)
    np.testing.assert_array_equal(hdf5.load(one).states, a.states)


def test_file_system_in_worker_processes(tmp_path: Path) -> None:
    """A system given by file is re-imported by path in each worker."""
    path = tmp_path / "walk.py"
    path.write_text(FILE_SYSTEM)
    source = f"{path}:RandomWalk"
    entry = record(source, make_system(source))
    out = simulate_file(entry, Schedule(horizon=1.0, keep_prob=1.0), 25, tmp_path / "w.h5",
                        workers=2)
    data = hdf5.load(out)
    assert data.num_points == 25 * 11 and data.metadata["system"]["source"] == source.replace(
        str(path), str(path.resolve()))


@pytest.mark.parametrize(("values", "message"), [
    ({"dt": 0.0}, "dt must be positive"), ({"keep_prob": 1.5}, "keep_prob must lie"),
    ({"every": -1}, "every must be a non-negative"),
])
def test_bad_schedules(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Schedule(**values)


def test_cli(tmp_path: Path) -> None:
    out = tmp_path / "p.h5"
    result = CliRunner().invoke(main, ["simulate", "--system", "pendulum", "-n", "12",
                                       "--horizon", "1", "--every", "2", "--set",
                                       "system.length=2.0", "-o", str(out)])
    assert result.exit_code == 0, result.output
    data = hdf5.load(out)
    assert data.metadata["system"]["parameters"]["length"] == 2.0
    assert data.metadata["schedule"] == {"dt": 0.1, "horizon": 1.0, "keep_prob": 0.1,
                                         "every": 2}
    for args, message in [
        (["--system", "pendulum", "--variant", "paper-text"], "--variant: for the vehicle"),
        (["bimodal", "--system", "pendulum"], "SCENARIO bimodal: for the vehicle"),
        (["--system", "pendulum", "--set", "model.kind=pf"], "system.KEY=VALUE only"),
        (["--system", "pendulum", "--set", "system.mass=1"], "unknown key"),
        ([], "name a SCENARIO"),
        (["unimodal", "--every", "3"], "--set and --every are for --system"),
    ]:
        bad = CliRunner().invoke(main, ["simulate", *args, "-n", "2", "-o",
                                        str(tmp_path / "x.h5"), "--force"])
        assert bad.exit_code != 0 and message in bad.output, (args, bad.output)
