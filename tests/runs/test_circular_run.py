"""A run whose target is an angle, end to end: a pendulum's data file with theta named in its
metadata["angles"], the filter task, a flow trained through ``train_run`` and scored by
``evaluate_run`` on the circle; what cannot serve it is refused."""

import math

import numpy as np
import pytest
import torch

from flowbelief.config import ConfigError, DataConfig, ModelSpec, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig
from flowbelief.errors import RunError
from flowbelief.export import export_estimator
from flowbelief.files import read_json
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import evaluate_run, train_run
from tests.data.angles import pendulum

TASK = TaskConfig(kind="filter", min_history=2, target=("theta", "omega"))


def config(path, kind: str = "flow") -> RunConfig:
    return RunConfig(
        data=DataConfig(path=str(path)), task=TASK,
        model=ModelSpec(kind=kind, conditioner=ConditionerConfig(kind="gru", hidden=8,
                                                                embedding=8),
                        flow=FlowConfig(transforms=3)),
        train=TrainConfig(iterations=300, batch_size=128, eval_every=100, val_size=300))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("angles")
    datasets.save(pendulum(count=300), root / "pendulum.h5")
    train_run(config(root / "pendulum.h5"), root / "run", progress=False)
    return root


def test_a_flow_over_an_angle_trains_and_scores_on_the_circle(run):
    saved = read_json(run / "run" / "standardizer.json")
    assert saved["circular"] == [0] and saved["target_scale"][0] == 1.0
    estimator = load(run / "run")
    assert estimator.model.config.circular == (0,) and not estimator.model.fused
    scores = evaluate_run(run / "run", coverage_contexts=200, coverage_samples=100,
                          write=False)
    for name in ("log_likelihood", "energy_score", "rmse_mean", "rmse_mode", "min_ade_20",
                 "sharpness_hpd95"):
        assert math.isfinite(scores[name]), name
    assert scores["rmse_mean"] < math.pi  # wrapped: no error can pass pi on the angle
    assert {"sbc", "tarp"} <= set(scores)
    # a belief on the circle: its draws' angles lie in [-pi, pi)
    batch_draws = estimator.model.belief(*_history(estimator)).sample(500)
    angle = batch_draws[..., 0].numpy()
    assert angle.min() >= -np.pi and angle.max() < np.pi


def _history(estimator) -> tuple[torch.Tensor, torch.Tensor]:
    """One test history of the pendulum, raw (observations and time), with its length."""
    data = pendulum(count=1, length=6, seed=9)
    context = torch.tensor(np.concatenate([data.observations, data.times[:, None]], 1),
                           dtype=torch.float32)[None]
    return context, torch.tensor([6])


def test_what_cannot_serve_an_angle_is_refused(run, tmp_path):
    with pytest.raises(ValueError, match="circular target dimensions"):
        export_estimator(load(run / "run"), tmp_path / "m")
    # the same file without its angles: not the run's target
    plain = tmp_path / "plain.h5"
    datasets.save(pendulum(count=40, seed=5, angles=False), plain)
    with pytest.raises(RunError, match="angles"):
        evaluate_run(run / "run", data_path=plain, write=False, coverage_contexts=20,
                     coverage_samples=20)
    # a filter whose beliefs live on the line
    with pytest.raises(ConfigError, match="no beliefs on the circle"):
        train_run(config(run / "pendulum.h5", kind="cv-kalman"), tmp_path / "cv",
                  progress=False)
