"""The ETH/UCY benchmark command: the protocol's cases, the files it writes, constant
velocity against its closed form, resuming, and clear errors."""

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from tests.data.eth_ucy_files import make_release

SIGMA = 0.01  # observation noise of the straight walkers (m)


def straight_walkers(path, count, seed):
    """Pedestrians walking straight at constant velocity for 25 steps, observed with
    SIGMA noise, staggered in time, in the release's row format."""
    rng = np.random.default_rng(seed)
    rows = []
    for ped in range(count):
        start = 10 * int(rng.integers(0, 40))
        p, v = rng.uniform(-5, 5, 2), rng.uniform(-1.5, 1.5, 2)
        for k in range(25):
            x, y = p + 0.4 * k * v + rng.normal(0, SIGMA, 2)
            rows.append((start + 10 * k, ped + 1, x, y))
    rows.sort(key=lambda r: (r[0], r[1]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.5f}\t{y:.5f}\n" for f, p, x, y in rows))


def test_constant_velocity_matches_its_closed_form_and_files_are_laid_out(tmp_path):
    """On straight walkers the constant-velocity error at step k is Gaussian with variance
    SIGMA^2 ((1 + k)^2 + k^2 + 1) per coordinate (the last two observations' and the
    target's noise), so its mean displacement is sqrt(pi / 2) times that std."""
    root = tmp_path / "release"
    for split, seed in (("train", 0), ("val", 1), ("test", 2)):
        straight_walkers(root / "zara1" / split / f"{split}.txt", 30, seed)
    out = tmp_path / "out"
    args = ["benchmark", "eth-ucy", str(root), "--out", str(out), "--iterations", "20",
            "--samples", "20", "-q"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenes"] == ["zara1"]
    cases = 30 * (25 - 20 + 1)  # every window of 20 consecutive steps
    for model in ("flow", "cv", "cv-kalman"):
        m = metrics["zara1"][model]
        assert m["n"] == cases
        for key in ("min_ade_20", "min_fde_20", "ade_1", "fde_1", "nll", "nll_per_step",
                    "kde_nll", "energy_score"):
            assert math.isfinite(m[key]), (model, key)
        assert m["nll"] == m["nll_per_step"] * 12
        assert metrics["average"][model]["ade_1"] == m["ade_1"]
    k = np.arange(1, 13)
    mean_displacement = math.sqrt(math.pi / 2) * SIGMA * np.sqrt((1 + k) ** 2 + k ** 2 + 1)
    cv = metrics["zara1"]["cv"]
    assert cv["ade_1"] == pytest.approx(mean_displacement.mean(), rel=0.1)
    assert cv["fde_1"] == pytest.approx(mean_displacement[-1], rel=0.15)
    assert cv["min_ade_20"] == cv["ade_1"]  # deterministic: best of 20 is itself
    report = (out / "report.md").read_text()
    assert "| zara1 | cv | 180 |" in report and "| average | flow |" in report
    for split in ("train", "val", "test"):
        assert (out / "data" / f"zara1-{split}.h5").exists()
    again = CliRunner().invoke(main, args)  # finished runs and scores are reused
    assert again.exit_code == 0 and "training" not in again.output
    assert json.loads((out / "metrics.json").read_text())["zara1"] == metrics["zara1"]


def test_synthetic_release_and_bad_requests(tmp_path):
    root = make_release(tmp_path / "release", scenes=("eth", "hotel"), pedestrians=12, seed=1)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["benchmark", "eth-ucy", str(root), "--out", str(out),
                                       "--scenes", "hotel", "--iterations", "10",
                                       "--samples", "20", "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "metrics.json").read_text())["scenes"] == ["hotel"]
    result = CliRunner().invoke(main, ["benchmark", "eth-ucy", str(root), "--out",
                                       str(tmp_path / "o2"), "--scenes", "univ"])
    assert result.exit_code != 0 and "no scene folder ['univ']" in result.output
    assert "Traceback" not in result.output
    (root / "eth" / "val").rename(root / "eth" / "validation")
    result = CliRunner().invoke(main, ["benchmark", "eth-ucy", str(root), "--out",
                                       str(tmp_path / "o3"), "--scenes", "eth"])
    assert result.exit_code != 0 and "val" in result.output and "Traceback" not in \
        result.output
