"""The task registry, and a toy task added through ``register()`` alone: one module's worth
of class and one call, then built, trained, scored and loaded like the built-in kinds."""

from dataclasses import dataclass

import numpy as np
import pytest
import torch

import flowbelief
from flowbelief.config import DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import build_task
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.schema import ConfigError
from flowbelief.tasks import KINDS, TaskConfig, UnknownTask, kind, names, register
from flowbelief.tasks.base import check_count
from flowbelief.tasks.filter import FilterTask
from flowbelief.tasks.pairs import Pairs, context_ends, in_window
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


@dataclass(frozen=True)
class TwoBackTask(TaskConfig):
    """The toy: the state two kept points before the context's last observation."""

    kind: str = "two-back"

    @property
    def min_points(self) -> int:
        return max(self.min_history, 3)

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        traj, end = context_ends(dataset, self.min_points, 0)
        return in_window(dataset, traj, end, end - 3, self.window)

    def predicted(self, at: float | None = None) -> str:
        return "the state two kept points before the last observation"


@dataclass(frozen=True)
class LagTask(TaskConfig):
    """A toy with a typed option of its own: the state ``lag`` kept points back."""

    kind: str = "lag"
    lag: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("lag", self.lag, "points")

    def pairs(self, dataset: TrajectoryDataset) -> Pairs:
        traj, end = context_ends(dataset, max(self.min_history, self.lag + 1), 0)
        return in_window(dataset, traj, end, end - 1 - self.lag, self.window)


@pytest.fixture
def toys():
    """The toy kinds, registered for one test."""
    register(TwoBackTask)
    register(LagTask)
    yield
    for name in ("two-back", "lag"):
        KINDS.pop(name)


def test_the_built_in_kinds():
    assert names() == ("temporal", "history", "filter", "trajectory")
    assert kind("filter") is FilterTask
    with pytest.raises(UnknownTask, match=r"unknown task 'two-back'; expected one of "
                                          r"\('temporal', 'history', 'filter', 'trajectory'\)"):
        kind("two-back")


def test_register_refuses_what_is_not_a_kind():
    class Undecorated(TaskConfig):  # its kind field still defaults to "history"
        kind = "undecorated"

    @dataclass(frozen=True)
    class Nameless(TaskConfig):
        pass

    for bad in (Undecorated, Nameless, TaskConfig, int, "history"):
        with pytest.raises(TypeError, match="frozen dataclass subclass of TaskConfig"):
            register(bad)

    @dataclass(frozen=True)
    class Empty(TaskConfig):
        kind: str = ""

    with pytest.raises(TypeError, match="must be a non-empty name"):
        register(Empty)
    assert names() == ("temporal", "history", "filter", "trajectory")


def test_a_registered_kind_is_built_by_name(toys):
    assert names()[-2:] == ("two-back", "lag")
    task = TaskConfig(kind="two-back", window=4)
    assert type(task) is TwoBackTask and task.min_points == 5
    assert TaskConfig.from_dict(task.to_dict()) == task
    assert RunConfig.from_dict({"task": {"kind": "two-back"}}).task == TwoBackTask()
    lag = TaskConfig.from_dict({"kind": "lag", "lag": 3})  # its own option, typed
    assert lag == LagTask(lag=3) and lag.to_dict()["lag"] == 3
    with pytest.raises(ConfigError, match="lag must be of type int"):
        TaskConfig.from_dict({"kind": "lag", "lag": "3"})
    with pytest.raises(ValueError, match="lag must be a positive number of points"):
        TaskConfig(kind="lag", lag=0)
    with pytest.raises(ValueError, match="known_time applies to the history task only "
                                         r"\(not the lag task\)"):
        TaskConfig(kind="lag", known_time=True)


def test_a_registered_kind_builds_pairs(toys):
    dataset = simulate(VehicleConfig.bimodal(), 20, seed=1)
    data = build_task(dataset, TaskConfig(kind="two-back", min_history=4))
    last = (data.starts + data.lengths - 1).numpy()
    np.testing.assert_array_equal(data.target_index, last - 2)
    np.testing.assert_allclose(data.targets.numpy(), dataset.columns("x", "y")[last - 2],
                               rtol=1e-6)
    assert int(data.lengths.min()) == 4 and data.query is None
    same = build_task(dataset, TaskConfig(kind="lag", lag=2, min_history=4))
    np.testing.assert_array_equal(same.target_index, data.target_index)


@pytest.mark.slow
def test_a_registered_kind_trains_scores_and_loads(toys, tmp_path):
    """The toy task end to end through the Python API: train, evaluate, load, belief."""
    path = datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=2), tmp_path / "d.h5")
    config = RunConfig(
        data=DataConfig(path=str(path)), task=TaskConfig(kind="two-back"),
        model=ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4),
                        flow=FlowConfig(transforms=2, hidden=(4,))),
        train=TrainConfig(iterations=20, batch_size=64, eval_every=10, val_size=200))
    summary = flowbelief.train(config, tmp_path / "run", progress=False)
    assert np.isfinite(summary["best_val_log_likelihood"])
    result = flowbelief.evaluate(tmp_path / "run", coverage_contexts=30, coverage_samples=50)
    assert result["task"] == "two-back" and result["n"] > 0
    assert np.isfinite(result["log_likelihood"]) and "by_horizon" not in result
    estimator = flowbelief.load(tmp_path / "run")
    assert type(estimator.task) is TwoBackTask
    trajectory = flowbelief.load_dataset(path)[0]
    belief = estimator.belief(trajectory.times[:6], trajectory.observations[:6])
    assert torch.isfinite(belief.log_prob(torch.as_tensor(trajectory.states[3, :2]))).all()


def test_a_registered_kinds_own_option_travels_through_the_run_files(toys, tmp_path):
    """``LagTask(lag=3)``: its option is written to the run's config.toml and read back by
    the kind's class (not dropped, not refused as an unknown key)."""
    path = datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=2), tmp_path / "d.h5")
    config = RunConfig(
        data=DataConfig(path=str(path)), task=TaskConfig(kind="lag", lag=3),
        model=ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4),
                        flow=FlowConfig(transforms=2, hidden=(4,))),
        train=TrainConfig(iterations=10, batch_size=64, eval_every=10, val_size=200))
    flowbelief.train(config, tmp_path / "run", progress=False)
    assert "lag = 3" in (tmp_path / "run" / "config.toml").read_text()
    task = flowbelief.load(tmp_path / "run").task
    assert type(task) is LagTask and task.lag == 3
    assert RunConfig.from_dict(config.to_dict()) == config
