"""predict's text, figures and sample files, from a known (Gaussian) belief."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal

from flowbelief.belief import Belief
from flowbelief.evaluation import prediction
from flowbelief.tasks import TaskConfig


def gaussian(mean: list[float], scale: float = 1.0) -> Belief:
    """A single belief: N(mean, scale^2 I)."""
    loc = torch.tensor([mean], dtype=torch.float64)
    cov = scale**2 * torch.eye(len(mean), dtype=torch.float64).expand(1, -1, -1)
    return Belief(MultivariateNormal(loc, cov), single=True, samples=20_000, seed=1)


def run(kind: str = "history", target: tuple[str, ...] = ("x", "y"), steps: int = 1,
        layout: str = "simulated", **task: object) -> SimpleNamespace:
    """A stand-in for a loaded run: what the prediction's description reads of one."""
    if kind == "trajectory":
        task["steps"] = steps
    return SimpleNamespace(task=TaskConfig(kind=kind, target=target, **task),
                           data={"layout": layout}, observation_names=("obs_x", "obs_y"))


def test_names_and_units_of_the_target():
    assert prediction.target_names(run(), 2) == ["x", "y"]
    assert prediction.target_names(run(), 3) == ["x0", "x1", "x2"]  # unknown names
    assert prediction.units(run(), ["x", "v", "psi", "other"]) == ["m", "m/s", "", ""]
    assert prediction.units(run(layout="imported"), ["x", "y"]) == ["", ""]  # the user's


@pytest.mark.parametrize(("kind", "task", "at", "what"), [
    ("temporal", {}, 5.0, "the position at t = 5 s"),
    ("filter", {}, None, "the state at the last observation"),
    ("history", {"known_time": True}, 4.5, "at t = 4.5 s (given with --at)"),
    ("history", {"horizon_seconds": 2.5}, None, "2.5 s after the last observation"),
    ("history", {}, None, "the next kept point after the last observation (its time "
                          "unknown)"),
    ("history", {"horizon": 3}, None, "3 kept points after the last observation (its time "
                                      "unknown)"),
])
def test_what_is_predicted_in_words(kind, task, at, what):
    assert run(kind, **task).task.predicted(at) == what


def test_belief_lines_of_a_2d_gaussian():
    lines = list(prediction.belief_lines(gaussian([3.0, -1.0]), ["x", "y"], ["m", "m"],
                                         "the next point"))
    assert lines[:2] == ["belief over x, y: the next point", "mean:"]
    assert lines[2].split()[0] == "x" and lines[2].endswith(" m")
    assert float(lines[2].split()[1]) == pytest.approx(3.0, abs=0.05)
    assert lines[4] == ("covariance: (units: products of m, m)  [mean and covariance: "
                        "Monte-Carlo estimates]")
    assert lines[5].split() == ["x", "y"]
    assert float(lines[6].split()[1]) == pytest.approx(1.0, abs=0.05)
    mode = lines[8]
    assert mode.startswith("mode 1: x = ") and "(log-density" in mode
    areas = [line for line in lines if line.startswith("HPD region")]
    assert [a.split()[2] for a in areas] == ["0.68:", "0.95:", "0.997:"]
    # the 0.95 region of N(0, I) in 2-D: a disc of radius sqrt(chi2_2(0.95)) = 2.448
    assert float(areas[1].split()[4]) == pytest.approx(np.pi * 5.991, rel=0.05)
    assert areas[1].endswith(" m^2")


def test_belief_lines_beyond_two_dimensions_have_no_modes():
    lines = list(prediction.belief_lines(gaussian([0.0, 1.0, 2.0]), ["a", "b", "c"],
                                         ["", "", ""], "x"))
    assert len(lines) == 2 + 3 + 2 + 3
    assert lines[5] == "covariance:  [mean and covariance: Monte-Carlo estimates]"
    assert not any(line.startswith(("mode", "HPD")) for line in lines)


def test_path_lines_and_sample_columns_of_a_trajectory_model():
    trajectory = run("trajectory", steps=3)
    belief = gaussian([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    lines = list(prediction.path_lines(trajectory, belief))
    assert lines[0] == "joint belief over the next 3 points (x, y at each)"
    assert lines[2].split() == ["step", "x", "(m)", "y", "(m)"]
    assert [line.split()[0] for line in lines[3:]] == ["1", "2", "3"]
    assert float(lines[5].split()[4]) == pytest.approx(6.0, abs=0.05)  # y at step 3
    assert prediction.path_sample_columns(trajectory) == ["x@1", "y@1", "x@2", "y@2", "x@3",
                                                          "y@3"]


def test_write_samples_is_a_csv_with_a_header(tmp_path):
    out = tmp_path / "s.csv"
    belief = gaussian([3.0, -1.0])
    prediction.write_samples(belief, 7, 2, ["x", "y"], out)
    assert out.read_text().splitlines()[0] == "x,y"
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert rows.shape == (7, 2)
    np.testing.assert_allclose(rows, belief.sample(7, seed=2).numpy(), rtol=1e-8)


def test_the_figures_are_written(tmp_path):
    observations = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 1.0]])
    prediction.plot_belief(gaussian([3.0, 1.5]), observations, run(), ["x", "y"],
                           ["m", "m"], None, tmp_path / "b.png")
    prediction.plot_sampled_paths(gaussian([3.0, 1.5, 4.0, 2.0]), observations,
                                  run("trajectory", steps=2), ["x", "y"], ["m", "m"],
                                  tmp_path / "p.png", seed=0, count=10)
    for name in ("b.png", "p.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
