"""TaskConfig: the constructor that builds the registered kind, the flat form (to_dict,
from_dict of files written by any version), clear errors, and each kind's hooks."""

import dataclasses

import pytest

from flowbelief.config import RunConfig
from flowbelief.schema import ConfigError
from flowbelief.tasks import TargetDescription, TaskConfig, UnknownTask
from flowbelief.tasks.filter import FilterTask
from flowbelief.tasks.history import HistoryTask
from flowbelief.tasks.temporal import KL_TIME, TemporalTask
from flowbelief.tasks.trajectory import TrajectoryTask

# the flat form of version 0.1: every option of every kind, in this order
FLAT = {"kind": "history", "window": None, "known_time": False, "min_history": 5,
        "target": [], "min_time": 0.25, "horizon": 1, "horizon_seconds": None,
        "horizon_tolerance": None, "steps": 12, "step_seconds": None}


@pytest.mark.parametrize("kind, cls", [("temporal", TemporalTask), ("history", HistoryTask),
                                       ("filter", FilterTask),
                                       ("trajectory", TrajectoryTask)])
def test_the_constructor_builds_the_registered_kind(kind, cls):
    task = TaskConfig(kind=kind, window=3)
    assert type(task) is cls and isinstance(task, TaskConfig) and task.kind == kind
    assert cls(window=3) == task and cls().kind == kind
    assert TaskConfig(kind, 3) == task  # positional: the flat form's order
    assert dataclasses.replace(task, min_history=2).min_history == 2
    assert type(TaskConfig()) is HistoryTask


def test_another_kind_through_replace_or_a_kind_class():
    task = TaskConfig(kind="history", window=4)
    moved = dataclasses.replace(task, kind="filter")
    assert type(moved) is FilterTask and moved.window == 4
    assert type(HistoryTask(kind="trajectory", steps=3)) is TrajectoryTask
    with pytest.raises(ValueError, match="known_time applies to the history task only"):
        dataclasses.replace(TaskConfig(known_time=True), kind="filter")


def test_options_a_kind_lacks_are_accepted_at_their_defaults_only():
    assert TaskConfig(kind="filter", known_time=False, steps=12, horizon=1) == \
        TaskConfig(kind="filter")
    with pytest.raises(ValueError, match=r"steps applies to the trajectory task only \(not "
                                         r"the history task\)"):
        TaskConfig(kind="history", steps=4)
    with pytest.raises(ValueError, match=r"min_time applies to the temporal task only \(not "
                                         r"the filter task\)"):
        TaskConfig(kind="filter", min_time=0.5)
    with pytest.raises(ValueError, match="history and trajectory tasks only"):
        TaskConfig(kind="filter", horizon_tolerance=0.1)
    with pytest.raises(ValueError, match="not the temporal task: its context is the target"):
        TaskConfig(kind="temporal", horizon_seconds=1.0)
    with pytest.raises(ValueError, match="horizon applies"):
        TaskConfig(kind="filter", horizon=True)  # a bool is not the default 1
    with pytest.raises(TypeError, match="the history task has no option 'lag'; its options"):
        TaskConfig(kind="history", lag=2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        TaskConfig().window = 3
    with pytest.raises(ValueError, match="init=False"):  # the flat field is not the kind's
        dataclasses.replace(TaskConfig(kind="filter"), steps=3)


def test_unknown_kind_names_the_known_ones():
    with pytest.raises(UnknownTask, match=r"unknown task 'forecast'; expected one of "
                                          r"\('temporal', 'history', 'filter', 'trajectory'\)"):
        TaskConfig(kind="forecast")
    with pytest.raises(UnknownTask, match="unknown task 3"):
        TaskConfig(kind=3)
    with pytest.raises(ConfigError, match="task: unknown task 'forecast'"):
        RunConfig.from_dict({"task": {"kind": "forecast"}})


@pytest.mark.parametrize("values, message", [
    ({"window": 0}, "window must be a positive integer"),
    ({"min_history": 0}, "min_history must be a positive integer"),
    ({"target": ["x", "x"]}, "twice"),
    ({"horizon": 0}, "horizon must be a positive number of steps"),
    ({"horizon_seconds": float("inf")}, "horizon_seconds must be positive and finite"),
    ({"kind": "trajectory", "steps": 0}, "steps must be a positive number of points"),
    ({"kind": "trajectory", "step_seconds": 0.2, "horizon_tolerance": 0.3}, "must lie in"),
])
def test_bad_values_are_refused(values, message):
    with pytest.raises(ValueError, match=message):
        TaskConfig(**values)
    with pytest.raises(ConfigError, match=message):
        TaskConfig.from_dict(values)


def test_to_dict_is_the_flat_form_in_its_order():
    for kind in ("temporal", "history", "filter", "trajectory"):
        values = TaskConfig(kind=kind).to_dict()
        assert list(values) == list(FLAT) and values == {**FLAT, "kind": kind}
    task = TaskConfig(kind="trajectory", steps=3, step_seconds=0.4, target=("x", "y"))
    assert TaskConfig.from_dict(task.to_dict()) == task
    assert RunConfig(task=task).to_dict()["task"] == {
        k: v for k, v in {**task.to_dict(), "target": ["x", "y"]}.items() if v is not None}


@pytest.mark.parametrize("kind, own", [
    ("temporal", {"min_time": 0.5}), ("history", {"known_time": True, "horizon": 2}),
    ("filter", {"window": 3}), ("trajectory", {"steps": 4, "step_seconds": 0.2})])
def test_from_dict_reads_old_full_flat_dicts(kind, own):
    """Run directories and TOML files written by older code hold every field."""
    old = {**FLAT, "kind": kind, **own}
    task = TaskConfig.from_dict(old)
    assert task == TaskConfig(kind=kind, **own) and task.to_dict() == old
    assert RunConfig.from_dict({"task": {k: v for k, v in old.items() if v is not None}}
                               ).task == task
    with pytest.raises(ConfigError, match="unknown key"):
        TaskConfig.from_dict({**old, "lag": 1})
    with pytest.raises(ConfigError, match="window must be of type"):
        TaskConfig.from_dict({**old, "window": "3"})


def test_a_flat_option_the_kind_lacks_is_refused_from_files():
    with pytest.raises(ConfigError, match=r"task: known_time applies to the history task "
                                          r"only \(not the filter task\)"):
        RunConfig.from_dict({"task": {"kind": "filter", "known_time": True}})
    with pytest.raises(ConfigError, match="task options: steps applies to the trajectory"):
        TaskConfig.from_dict({"kind": "history", "steps": 6})


def test_options_each_kind_uses():
    assert TemporalTask.options() == ("target", "min_time")
    assert HistoryTask.options() == ("window", "known_time", "min_history", "target",
                                     "horizon", "horizon_seconds", "horizon_tolerance")
    assert FilterTask.options() == ("window", "min_history", "target")
    assert TrajectoryTask.options() == ("window", "min_history", "target",
                                        "horizon_tolerance", "steps", "step_seconds")


def test_timing_hooks():
    temporal, filtering = TaskConfig(kind="temporal"), TaskConfig(kind="filter")
    unknown, known = TaskConfig(), TaskConfig(known_time=True)
    ahead, joint = TaskConfig(horizon_seconds=0.5), TaskConfig(kind="trajectory", steps=4)
    assert [t.sequence for t in (temporal, filtering, unknown, joint)] == \
        [False, True, True, True]
    assert [t.time_unknown for t in (temporal, filtering, unknown, known, ahead, joint)] == \
        [False, False, True, False, False, False]
    assert [t.target_at_last_observation for t in (temporal, filtering, unknown)] == \
        [False, True, False]
    assert ahead.seconds_ahead == 0.5 and unknown.seconds_ahead is None
    assert joint.joint_steps == 4 and unknown.joint_steps is None
    assert [t.scored_by_time_ahead for t in (temporal, filtering, unknown, joint)] == \
        [False, False, True, False]
    assert temporal.kl_time == KL_TIME and unknown.kl_time is None
    assert temporal.kl_context().tolist() == [[KL_TIME]]
    with pytest.raises(ValueError, match="no KL time"):
        unknown.kl_context()
    assert temporal.default_conditioner == "identity" and joint.default_conditioner == "lstm"


def test_what_is_predicted():
    assert TaskConfig(kind="temporal").predicted(1.5) == "the position at t = 1.5 s"
    assert TaskConfig(kind="filter").predicted() == "the state at the last observation"
    assert TaskConfig(known_time=True).predicted(2.0) == "at t = 2 s (given with --at)"
    assert TaskConfig(horizon_seconds=2.5).predicted() == "2.5 s after the last observation"
    assert TaskConfig().predicted() == \
        "the next kept point after the last observation (its time unknown)"
    assert TaskConfig(horizon=3).predicted() == \
        "3 kept points after the last observation (its time unknown)"
    assert TaskConfig(kind="trajectory", steps=4).predicted() == \
        "the next 4 kept points after the last observation, jointly"


def test_target_description():
    task = TaskConfig(target=("x", "theta", "v", "speed"))
    assert task.describe() == TargetDescription(("x", "theta", "v", "speed"),
                                                ("m", "rad", "m/s", ""),
                                                (False, False, False, False))
    # an angle is what the dataset's metadata names, not a unit
    assert task.describe(angles=("theta",)).angles == (False, True, False, False)
    assert task.circular_dims(("theta", "psi")) == (1,)
    assert TaskConfig(kind="trajectory", target=("x", "theta"), steps=3).circular_dims(
        ("theta",)) == (1, 3, 5)
    assert task.describe("imported").units == ("", "", "", "")
    with pytest.raises(ValueError, match="one each"):
        TargetDescription(("x",), (), ())
