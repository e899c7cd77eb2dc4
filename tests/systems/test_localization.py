"""The localization system: the beam model's density integrates to one and agrees with its
draws, the odometry motion model's density is its noise's (exact, Jacobian 1), the policy
keeps the robot in free space, and bad settings get one clear error each."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from flowbelief.maps import OccupancyMap
from flowbelief.maps.ros import save_ros_map
from flowbelief.systems import make_system, record
from flowbelief.systems.checks import CheckedSystem
from flowbelief.systems.localization import Localization
from flowbelief.systems.simulate import Schedule, simulate


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _box(tmp_path: Path) -> str:
    """A 6 m x 4 m room with a pillar, as a ROS map YAML."""
    occupied = np.zeros((40, 60), bool)
    occupied[:2] = occupied[-2:] = True
    occupied[:, :2] = occupied[:, -2:] = True
    occupied[15:25, 20:26] = True
    path = tmp_path / "box.yaml"
    save_ros_map(OccupancyMap(occupied, ~occupied, 0.1, (0.0, 0.0), "box"), path)
    return str(path)


def test_the_beam_model_integrates_to_one_and_matches_its_draws(tmp_path: Path) -> None:
    system = Localization(map=_box(tmp_path), beams=1, max_range=3.0)
    pose = torch.tensor([[1.0, 2.0, 0.0]], dtype=torch.float64)  # the pillar 1 m ahead
    r = float(system.true_ranges(pose)[0, 0])
    assert r == pytest.approx(1.0, abs=1e-6)
    z = torch.linspace(0, system.max_range, 300_001, dtype=torch.float64)[:-1, None]
    density = system.observation_log_prob(z, pose.expand(len(z), 3), 0.0).exp()
    at_max = system.observation_log_prob(torch.tensor([[3.0]], dtype=torch.float64), pose,
                                         0.0).exp()
    mass = float(density.sum() * (z[1, 0] - z[0, 0]) + at_max[0])
    assert mass == pytest.approx(1.0, abs=1e-3)
    draws = system.observe(pose.expand(200_000, 3), 0.0, _gen())[:, 0]
    assert float((draws == 3.0).double().mean()) == pytest.approx(system.weight_max, abs=0.003)
    near = (draws - r).abs() < 0.2  # within two hit deviations: mostly hits
    expected = float(density[(z[:, 0] - r).abs() < 0.2].sum() * (z[1, 0] - z[0, 0]))
    assert float(near.double().mean()) == pytest.approx(expected, abs=0.005)


def test_the_motion_density_is_its_noise_density(tmp_path: Path) -> None:
    checked = CheckedSystem(Localization(map=_box(tmp_path)))
    x = torch.tensor([[3.0, 1.0, 2.9]], dtype=torch.float64).expand(100_000, 3)
    u = torch.tensor([[0.5, 1.2]], dtype=torch.float64).expand(100_000, 2)
    moved = checked.transition(x, 0.0, 0.5, _gen(), u)
    log_p = checked.transition_log_prob(moved, x, 0.0, 0.5, u)
    std = checked.system.noise_std(u[:1], 0.5)[0]
    entropy = float(torch.log(std).sum() + 1.5 * math.log(2 * math.pi * math.e))
    assert float(-log_p.mean()) == pytest.approx(entropy, abs=0.02)  # E[-log p] = H
    # the arc of 0.5 m/s at 1.2 rad/s for 0.5 s, turned into the world frame
    turn = 0.6
    forward, left = 0.25 * math.sin(turn) / turn, 0.25 * (1 - math.cos(turn)) / turn
    c, s = math.cos(2.9), math.sin(2.9)
    expected = torch.tensor([3.0 + c * forward - s * left, 1.0 + s * forward + c * left])
    assert torch.allclose(moved[:, :2].mean(0).float(), expected.float(), atol=2e-3)
    assert (moved[:, 2].abs() <= math.pi).all()  # 2.9 + 0.6 wrapped


def test_the_robot_stays_in_free_space_on_the_built_in_maps() -> None:
    for name in ("corridor", "hall"):
        entry = record("localization", make_system("localization", {"map": name}))
        data = simulate(entry, Schedule(dt=0.1, horizon=20.0, every=1), 50, seed=1)
        grid = Localization(map=name).grid
        free = grid.is_free(torch.as_tensor(data.states[:, :2]))
        assert bool(free.all()), (name, int((~free).sum()))
        assert data.observations.shape[1] == 36 + 2
        moving = data.observations[:, 36] > 0
        assert 0.5 < moving.mean() < 1.0, name  # it drives, and turns where it must


@pytest.mark.parametrize(("parameters", "message"), [
    ({"beams": 0}, "beams must be a positive integer"),
    ({"weight_hit": 0.9}, "must be non-negative and sum to 1"),
    ({"hit_std": 0.0}, "hit_std must be positive"),
    ({"map": "nowhere"}, "nowhere"),
])
def test_bad_settings_are_refused(parameters: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Localization(**parameters).grid  # noqa: B018 - the map loads on first use


def test_a_ros_map_through_the_cli(tmp_path: Path) -> None:
    """A user's map (ROS map_server YAML + PGM): simulate, train the flow and Monte Carlo
    localization (the particle filter for free), score one against the other."""
    import json

    from click.testing import CliRunner

    from flowbelief.cli import main

    def ok(*args: str) -> str:
        result = CliRunner().invoke(main, list(args))
        assert result.exit_code == 0, result.output
        return result.output

    data = tmp_path / "loc.h5"
    out = ok("simulate", "localization", "--map", _box(tmp_path), "-n", "30", "--horizon", "1",
             "--set", "system.beams=12", "-o", str(data))
    assert "observations range_00 ... range_11 (12); inputs odom_v, odom_w" in out
    common = ["--data", str(data), "--task", "filter"]
    ok("train", *common, "--model", "pf", "--set", "model.options.particles=256",
       "--out", str(tmp_path / "mcl"))
    ok("train", *common, "--iterations", "30", "--batch-size", "64",
       "--out", str(tmp_path / "flow"))
    scored = json.loads(ok("evaluate", str(tmp_path / "flow"), "--against",
                           str(tmp_path / "mcl"), "--json", "--coverage-contexts", "20"))
    assert scored["against"]["n"] == scored["n"] > 0
    assert math.isfinite(scored["log_likelihood"])
    result = CliRunner().invoke(main, ["simulate", "--map", "hall", "--system", "pendulum",
                                       "-o", str(tmp_path / "x.h5")])
    assert result.exit_code != 0 and "--map is for SCENARIO localization" in result.output


def test_the_data_records_the_map_and_warns_when_it_changed(tmp_path: Path) -> None:
    import warnings

    from flowbelief.maps.loading import clear_cache
    from flowbelief.systems import from_record

    path = _box(tmp_path)
    entry = record("localization", make_system("localization", {"map": path}))
    assert entry["parameters"]["map"] == str(Path(path).resolve())
    assert len(entry["fingerprints"]["map"]) == 64
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from_record(entry)  # unchanged: no warning
    occupied = np.zeros((40, 60), bool)
    occupied[:3] = occupied[-3:] = occupied[:, :3] = occupied[:, -3:] = True
    save_ros_map(OccupancyMap(occupied, ~occupied, 0.1, (0.0, 0.0), "box"), path)
    clear_cache()
    with pytest.warns(UserWarning, match="map changed since the data was made"):
        from_record(entry)


def test_poses_outside_the_map_and_scans_of_the_wrong_width_are_refused(tmp_path: Path) -> None:
    from flowbelief.systems import SystemModelError

    checked = CheckedSystem(Localization(map=_box(tmp_path), beams=8))
    wall = torch.tensor([[0.05, 2.0, 0.0], [3.0, 2.0, 0.0]], dtype=torch.float64)
    with pytest.raises(SystemModelError, match=r"observe\(\) failed: ValueError: 1 poses lie "
                                               r"outside the free space"):
        checked.observe(wall, 0.0, _gen())
    away = torch.tensor([[50.0, 2.0, 0.0]], dtype=torch.float64)
    with pytest.raises(SystemModelError, match="outside the free space"):
        checked.observe(away, 0.0, _gen())
    # a scan of 7 ranges for an 8-beam system: the shape check names the method
    pose = torch.tensor([[3.0, 2.0, 0.0]], dtype=torch.float64)
    with pytest.raises(SystemModelError, match=r"observation_log_prob\(\) failed: ValueError: a "
                                               r"scan holds 8 ranges \(beams\), got 7"):
        checked.observation_log_prob(torch.ones(1, 7, dtype=torch.float64), pose, 0.0)
