"""Sound samples from short-trained models: a million draws, all finite and physically
sized, and log-densities that fall off like a Gaussian's far from the data, not explosively
(the bounded MADE inputs, ``FlowConfig.made_input_bound``)."""

import numpy as np
import pytest
import torch

import flowbelief as fb
from flowbelief.data.tasks import build_task

DRAWS = 10 ** 6
# every draw within this many of the data's spreads (about the reference) of its pair's
# target: measured 21 (trajectory) and 18 (history) with the bound, 375 and 1.9e6 without
SPREAD_MULTIPLE = 40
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
    return estimator, build_task(dataset, estimator.config.task)


def _contexts(pairs, count=100):
    """A batch of ``count`` pairs spread over the data."""
    step = max(1, len(pairs) // count)
    return pairs.batch(torch.arange(0, step * count, step) % len(pairs))


def _spread(estimator) -> torch.Tensor:
    """``[D]`` the data's spread of the target about its reference (the last observation):
    the model's own standardization scale, fitted on the training split."""
    return estimator.model.head_scale.double()


@pytest.mark.parametrize("task", TASKS)
def test_a_million_draws_are_finite_and_physically_sized(data, tmp_path, task):
    estimator, pairs = _trained(data, tmp_path, task)
    batch = _contexts(pairs)
    with torch.no_grad():
        draws = estimator.predict(batch).sample((DRAWS // len(batch.target),)).double()
    draws = draws.reshape(*draws.shape[:2], -1)
    assert draws.shape[0] * draws.shape[1] == DRAWS
    assert torch.isfinite(draws).all()
    target = batch.target.reshape(len(batch.target), -1).double()
    multiple = ((draws - target) / _spread(estimator)).abs().amax()
    assert multiple < SPREAD_MULTIPLE, float(multiple)


def _drops(estimator, pairs, distances=(10, 100)) -> np.ndarray:
    """``[P, len(distances)]``: how much log-density each of a few held targets loses when
    moved ``k`` data spreads away (every dimension at once)."""
    batch = _contexts(pairs, 20)
    with torch.no_grad():
        belief = estimator.predict(batch)
        target = batch.target.double()
        step = _spread(estimator).reshape(target.shape[1:])
        at = belief.log_prob(target.float()).double()
        drops = [at - belief.log_prob((target + k * step).float()).double() for k in distances]
    return torch.stack(drops, -1).numpy()


@pytest.mark.parametrize("task", TASKS)
def test_far_targets_lose_log_density_at_most_quadratically(data, tmp_path, task):
    """10 and 100 spreads away: finite, and from 10 to 100 the loss grows at most like a
    Gaussian's (100-fold, with a margin for the not yet asymptotic part: 10^2.5), not
    explosively as an affine flow with unbounded MADE inputs could (its parameters then
    extrapolate linearly and compound over the blocks)."""
    estimator, pairs = _trained(data, tmp_path, task)
    drops = _drops(estimator, pairs)
    assert np.isfinite(drops).all()
    assert (drops[:, 0] > 0).all()  # farther is less likely
    growth = np.log10(drops[:, 1] / drops[:, 0])
    assert growth.max() < 2.5, growth


def test_a_t_base_loses_log_density_logarithmically(data, tmp_path):
    """Over a Student's t base (``flow.base_df``) a target far from the data loses
    log-density like ``log`` of its distance: from 10 to 100 spreads a few nats per
    dimension, not a hundredfold."""
    estimator, pairs = _trained(data, tmp_path, "history", df=5.0)
    drops = _drops(estimator, pairs)
    assert np.isfinite(drops).all() and (drops[:, 0] > 0).all()
    growth = drops[:, 1] - drops[:, 0]
    # asymptotically (df + 1) / 2 * log(100) per dimension: 27.6 nats for df = 5 in 2-D
    # (measured: at most 26.6); a normal base loses 1,200 here
    assert growth.max() < 1.25 * 2 * 3 * np.log(100), growth


def test_unbounded_made_inputs_are_what_the_bound_fixes(data, tmp_path):
    """The same short training with the MADEs' inputs unbounded (flowbelief before the
    bound, ``made_input_bound = 0``) fails both checks above: draws hundreds of spreads
    out (measured 375, against 21 bounded), and log-densities that reach -inf 100 spreads
    away. So the checks can fail, and the bound is what passes them."""
    estimator, pairs = _trained(data, tmp_path, "trajectory", bound=0.0)
    batch = _contexts(pairs)
    with torch.no_grad():
        draws = estimator.predict(batch).sample((DRAWS // len(batch.target),)).double()
    draws = draws.reshape(*draws.shape[:2], -1)
    target = batch.target.reshape(len(batch.target), -1).double()
    multiple = ((draws - target) / _spread(estimator)).abs().amax()
    assert not torch.isfinite(draws).all() or multiple > 4 * SPREAD_MULTIPLE
    drops = _drops(estimator, pairs)
    assert not np.isfinite(drops).all() or np.log10(drops[:, 1] / drops[:, 0]).max() > 2.5
