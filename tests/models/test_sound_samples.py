"""Sound samples from short-trained models: a million draws, all finite and physically
sized, and log-densities that fall off like a Gaussian's far from the data, not explosively
(the bounded MADE inputs, ``FlowConfig.made_input_bound``)."""

import pytest
import torch

import flowbelief as fb
from flowbelief.data.tasks import build_task

DRAWS = 10 ** 6
SPREAD_MULTIPLE = 40  # every draw within this many of the data's spreads of its mean
TASKS = {"trajectory": {"kind": "trajectory", "steps": 4, "window": 8, "min_history": 8},
         "history": {"kind": "history"}}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("sound") / "bimodal.h5"
    dataset = fb.simulate(fb.VehicleConfig.bimodal(), 400, seed=0)
    fb.save_dataset(dataset, path)
    return dataset, path


def _trained(data, tmp_path, task, bound=5.0, df=0.0):
    dataset, path = data
    config = fb.RunConfig.from_dict({
        "data": {"path": str(path)}, "task": TASKS[task],
        "model": {"kind": "flow", "conditioner": {"kind": "lstm"},
                  "flow": {"hidden": [16], "made_input_bound": bound, "base_df": df}},
        "train": {"iterations": 300, "batch_size": 256, "seed": 0, "eval_every": 300}})
    fb.train(config, tmp_path / task, progress=False, force=True)
    estimator = fb.load(tmp_path / task)
    pairs = build_task(dataset, estimator.config.task)
    targets = pairs.batch(torch.arange(len(pairs))).target.reshape(len(pairs), -1).double()
    return estimator, pairs, targets.mean(0), targets.std(0)
