"""The trajectory task: the next H points jointly, regular and irregular sampling; joint
beliefs of the flow and the Kalman filter; the protocol's metrics."""

import dataclasses
import math
import re

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import NoPairsError, TaskConfig, build_task
from flowbelief.data.trajectories import TrajectoryDataset, concatenate
from flowbelief.evaluation.scoring import score
from flowbelief.filters.constant_velocity import ConstantVelocityFilter
from flowbelief.filters.cv_kalman import CVKalmanFilter
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import train_run
from tests.filters.test_cv_kalman import TRUE, cv_dataset


def line_dataset(times_per_trajectory):
    """Trajectories whose observation is (time, 10 * index of the point): easy to read."""
    times, obs, offsets = [], [], [0]
    for t in times_per_trajectory:
        t = np.asarray(t, float)
        times.append(t)
        obs.append(np.stack([t, 10.0 * np.arange(len(t))], axis=1))
        offsets.append(offsets[-1] + len(t))
    return TrajectoryDataset(np.concatenate(times), np.zeros((offsets[-1], 0)),
                             np.concatenate(obs), np.array(offsets), (), ("a", "b"),
                             {"layout": "imported"})


def test_regular_pairs_are_the_next_h_points_step_major():
    data = build_task(line_dataset([np.arange(8) * 0.5]),
                      TaskConfig(kind="trajectory", steps=3, min_history=2))
    assert data.config.event_shape == (3, 2) and data.targets.shape == (4, 6)
    assert data.lengths.tolist() == [2, 3, 4, 5]
    first = data.targets[0].reshape(3, 2)  # points 2, 3, 4 of the trajectory
    np.testing.assert_allclose(first[:, 1], [20.0, 30.0, 40.0])
    np.testing.assert_allclose(first[:, 0], [1.0, 1.5, 2.0])
    np.testing.assert_allclose(data.target_time, [2.0, 2.5, 3.0, 3.5])  # the final step's


def test_irregular_pairs_take_the_points_closest_to_each_offset():
    t = [0.0, 0.4, 0.81, 1.2, 1.62, 2.0, 2.37, 2.8]
    task = TaskConfig(kind="trajectory", steps=2, min_history=2, step_seconds=0.4,
                      horizon_tolerance=0.05)
    data = build_task(line_dataset([t]), task)
    # contexts ending at 0.4 (-> 0.81, 1.2), 0.81 (-> 1.2, 1.62), ..., 2.0 (-> 2.37, 2.8)
    ends = data.features[data.starts + data.lengths - 1, 0].numpy()
    np.testing.assert_allclose(ends, [0.4, 0.81, 1.2, 1.62, 2.0], atol=1e-6)
    np.testing.assert_allclose(data.targets[:, 1::2].numpy(),
                               [[20, 30], [30, 40], [40, 50], [50, 60], [60, 70]])
    tight = TaskConfig(kind="trajectory", steps=2, min_history=2, step_seconds=0.4,
                       horizon_tolerance=0.001)
    with pytest.raises(NoPairsError, match=r"points k \* 0.4 after .* within 0.001"):
        build_task(line_dataset([t]), tight)  # no offset is exact


@pytest.mark.parametrize("values, message", [
    ({"kind": "trajectory", "steps": 0}, "steps must be a positive"),
    ({"kind": "history", "step_seconds": 0.4}, "trajectory task only"),
    ({"kind": "trajectory", "horizon": 3}, "give the trajectory's length as steps"),
    ({"kind": "trajectory", "step_seconds": -1.0}, "step_seconds must be positive"),
    ({"kind": "trajectory", "step_seconds": 0.4, "horizon_tolerance": 0.5}, "must lie in"),
])
def test_bad_trajectory_tasks_are_refused(values, message):
    with pytest.raises(ValueError, match=message):
        TaskConfig(**values)


def test_too_short_trajectories_give_no_pairs():
    with pytest.raises(NoPairsError, match="at least 8 points"):
        build_task(line_dataset([np.arange(7) * 0.1]),
                   TaskConfig(kind="trajectory", steps=3, min_history=5))


@pytest.fixture(scope="module")
def cv_trajectories():
    train = cv_dataset(trajectories=150, seed=3, irregular=False)
    test = cv_dataset(trajectories=60, seed=4, irregular=False)
    task = TaskConfig(kind="trajectory", steps=5, min_history=3, target=("z0", "z1"))
    return train, test, build_task(train, task), build_task(test, task)


def test_kalman_joint_belief_is_its_one_step_beliefs_and_calibrated(cv_trajectories):
    """The joint Gaussian's first step is the history task's belief 0.1 s ahead (closed
    form), and on data of its own model its joint HPD regions hold their mass."""
    train, test, data, held_out = cv_trajectories
    kalman = CVKalmanFilter.from_task(train, data, TRUE)
    one_step = TaskConfig(kind="history", min_history=3, target=("z0", "z1"),
                          horizon_seconds=0.1, horizon_tolerance=0.01)
    single = build_task(train, one_step)
    batch = data.batch(torch.arange(20))
    assert torch.equal(batch.context, single.batch(torch.arange(20)).context)
    joint = kalman.predict(batch)
    step = CVKalmanFilter.from_task(train, single, TRUE).predict(single.batch(
        torch.arange(20)))
    torch.testing.assert_close(joint.mean[:, :2], step.mean)
    torch.testing.assert_close(torch.diagonal(joint.covariance_matrix[:, :2, :2], 0, 1, 2),
                               step.variance)
    # the steps of one coordinate are correlated, the coordinates are not
    cov = joint.covariance_matrix[0]
    assert cov[0, 2] > 0 and cov[0, 1] == 0
    result = score(kalman.predict, held_out, data.fit_standardizer(train),
                   coverage_contexts=1200, coverage_samples=300)
    for level, observed in result["coverage"].items():
        assert observed == pytest.approx(float(level), abs=0.035), (level, observed)
    for level, observed in result["final_coverage"].items():  # the KDE's, by sampling
        assert observed == pytest.approx(float(level), abs=0.05), (level, observed)
    assert result["steps"] == 5
    assert result["log_likelihood_per_step"] == pytest.approx(result["log_likelihood"] / 5)
    steps = result["by_step"]
    assert [s["step"] for s in steps] == [1, 2, 3, 4, 5]
    assert steps[-1]["displacement_mean"] == pytest.approx(result["fde_1"])
    assert np.mean([s["displacement_mean"] for s in steps]) == pytest.approx(result["ade_1"])
    assert result["min_ade_20"] < result["ade_1"] and result["min_fde_20"] < result["fde_1"]


def test_constant_velocity_extrapolates_the_last_velocity(cv_trajectories):
    train, _, data, _ = cv_trajectories
    cv = ConstantVelocityFilter.fit(train, data)
    np.testing.assert_allclose(cv.offsets, 0.1 * np.arange(1, 6))
    batch = data.batch(torch.arange(3))
    last = batch.context[torch.arange(3), batch.lengths - 1].double()
    before = batch.context[torch.arange(3), batch.lengths - 2].double()
    velocity = (last[:, :2] - before[:, :2]) / (last[:, 2:] - before[:, 2:])
    expected = last[:, None, :2] + 0.1 * torch.arange(1, 6)[None, :, None] * velocity[:, None]
    torch.testing.assert_close(cv.point(batch), expected.reshape(3, -1), atol=1e-5, rtol=0)
    # the fitted spread is the residuals' root mean square, growing with the step
    scale = np.array(cv.scale).reshape(5, 2)
    assert np.all(np.diff(scale, axis=0) > 0)
    rebuilt = ConstantVelocityFilter.from_config(cv.config())
    torch.testing.assert_close(rebuilt.predict(batch).log_prob(batch.target.double()),
                               cv.predict(batch).log_prob(batch.target.double()))
    with pytest.raises(ValueError, match="known time ahead"):
        ConstantVelocityFilter(TaskConfig(kind="history", target=("z0", "z1")), ("z0", "z1"))


def test_flow_learns_a_joint_belief_through_the_pipeline(tmp_path, cv_trajectories):
    """A trajectory-task flow trains through the pipeline; its belief has the joint event,
    its samples reshape to paths, and its joint log-density is finite."""
    train, test, data, held_out = cv_trajectories
    path = datasets.save(concatenate([train, test]), tmp_path / "cv.h5")
    config = RunConfig(
        data=DataConfig(path=str(path)),
        task=TaskConfig(kind="trajectory", steps=5, min_history=3, window=6),
        model=ModelSpec(kind="flow", conditioner=ConditionerConfig(kind="gru", hidden=16)),
        train=TrainConfig(iterations=150, batch_size=256, lr=3e-3, seed=0, eval_every=50))
    train_run(config, tmp_path / "flow", progress=False)
    estimator = load(tmp_path / "flow")
    trajectory = test[0]
    belief = estimator.belief(trajectory.times[:6], trajectory.observations[:6])
    assert tuple(belief.event_shape) == (10,) and estimator.task.event_shape == (5, 2)
    paths = belief.sample(20, seed=0).reshape(20, *estimator.task.event_shape)
    assert paths.shape == (20, 5, 2) and torch.isfinite(paths).all()
    truth = torch.as_tensor(trajectory.observations[6:11].reshape(1, -1), dtype=torch.float32)
    assert math.isfinite(float(belief.log_prob(truth).detach()))
    history = tmp_path / "h.csv"
    history.write_text("time,z0,z1\n" + "".join(
        f"{t},{a},{b}\n" for t, (a, b) in zip(trajectory.times[:6],
                                              trajectory.observations[:6], strict=True)))
    result = CliRunner().invoke(main, ["predict", str(tmp_path / "flow"), "--history",
                                       str(history), "--plot", str(tmp_path / "p.png"),
                                       "--samples", "4", "--out", str(tmp_path / "s.csv")])
    assert result.exit_code == 0, result.output
    assert "joint belief over the next 5 points (p0, p1 at each)" in result.output
    steps = [line for line in result.output.splitlines() if re.match(r"^\s+\d+\s+-?\d", line)]
    assert len(steps) == 5 and steps[0].split()[0] == "1"
    rows = (tmp_path / "s.csv").read_text().splitlines()
    assert rows[0] == "p0@1,p1@1,p0@2,p1@2,p0@3,p1@3,p0@4,p1@4,p0@5,p1@5" and len(rows) == 5
    assert (tmp_path / "p.png").stat().st_size > 1000
    # one pair per context, however many steps its target holds: paired scores cluster by it
    assert build_task(test, config.task).trajectory.shape == (len(held_out),)
    train_run(dataclasses.replace(config, model=ModelSpec(kind="cv")), tmp_path / "cv",
              progress=False)
    result = CliRunner().invoke(main, ["evaluate", str(tmp_path / "flow"), "--against",
                                       str(tmp_path / "cv"), "--coverage-contexts", "50"])
    assert result.exit_code == 0, result.output
    assert "against" in result.output


@pytest.mark.parametrize("conditioner, family", [
    ("rnn", "maf"), ("gru", "nsf"), ("lstm", "unaf"), ("mlp", "maf"),
    ("transformer", "maf"), ("transformer-encdec", "maf")])
def test_every_conditioner_and_family_takes_the_joint_target(tmp_path, cv_trajectories,
                                                              conditioner, family):
    """A few steps of each conditioner and flow family on the trajectory task: the kernels
    or the tensor paths, whichever covers the 10-value target, give finite densities that
    agree with the samples' shape."""
    train, test, _, _ = cv_trajectories
    path = datasets.save(concatenate([train, test]), tmp_path / "cv.h5")
    small = {"transformer": {"d_model": 16, "heads": 2, "encoder_layers": 1, "ff": 32},
             "transformer-encdec": {"d_model": 16, "heads": 2, "encoder_layers": 1,
                                    "decoder_layers": 1, "ff": 32}}.get(conditioner, {})
    config = RunConfig.from_dict({
        "data": {"path": str(path)},
        "task": {"kind": "trajectory", "steps": 5, "min_history": 3, "window": 4},
        "model": {"kind": "flow", "conditioner": {"kind": conditioner, **small},
                  "flow": {"family": family, "transforms": 2, "hidden": [16]}},
        "train": {"iterations": 3, "batch_size": 64, "eval_every": 3, "val_size": 200}})
    train_run(config, tmp_path / "run", progress=False)
    estimator = load(tmp_path / "run")
    trajectory = test[1]
    belief = estimator.belief(trajectory.times[:6], trajectory.observations[:6], samples=64)
    draws = belief.sample(8, seed=0)
    assert draws.shape == (8, 10)
    assert torch.isfinite(belief.log_prob(draws)).all()
