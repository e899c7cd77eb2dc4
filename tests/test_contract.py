"""Learned and classical estimators meet in the typed contract of ``flowbelief.contract``:
the same protocol, the same ``belief``, the same input checks (``InputSpec``)."""

import numpy as np
import pytest
import torch

from flowbelief.belief import Belief
from flowbelief.contract import Estimator, InputSpec, Streaming, Trainable, Untrained
from flowbelief.data.tasks import Standardizer, TaskConfig
from flowbelief.filters.classical import ClassicalEstimator
from flowbelief.filters.ukf import UnscentedFilter
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig


def _standardizer(features=3, query=0):
    return Standardizer(np.zeros(2), np.ones(2), np.zeros(features), np.ones(features),
                        np.zeros(query), np.ones(query))


def _ukf(kind="filter", known_time=False):
    task = TaskConfig(kind=kind, known_time=known_time)
    return ClassicalEstimator("ukf", UnscentedFilter(VehicleConfig(), task),
                          _standardizer(query=int(known_time)))


def test_learned_models_are_trainable_and_stream():
    config = ModelConfig(3, 2, conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4))
    for cls in (FlowModel, MixtureDensityNetwork, ConditionalVAE):
        model = cls(config)
        assert isinstance(model, Estimator) and isinstance(model, Trainable)
        assert isinstance(model, Streaming) and model.recurrent and model.learned
        assert not isinstance(model, Untrained)
        assert model.embedding_dim == 4 and model.device == torch.device("cpu")
    assert FlowModel(config).compilable and not MixtureDensityNetwork(config).compilable


def test_classical_filters_are_untrained_predictors():
    model = _ukf()
    assert isinstance(model, Estimator) and isinstance(model, Untrained)
    assert not isinstance(model, Trainable) and not isinstance(model, Streaming)
    assert not model.learned and model.device == torch.device("cpu")
    assert model.summary() == {"iterations": 0, "trained": False, "parameters": 0}


def _context(b=2, t=4):
    context = torch.zeros(b, t, 3)
    context[..., 2] = torch.arange(1.0, t + 1)
    return context, torch.full((b,), t)


def test_every_estimator_offers_the_same_belief():
    config = ModelConfig(3, 2, conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4))
    context, lengths = _context()
    for model in (FlowModel(config), MixtureDensityNetwork(config), _ukf()):
        belief = model.belief(context, lengths, samples=16)
        assert isinstance(belief, Belief) and belief.batch_shape == (2,)
        assert belief.event_shape == (2,) and model.input_spec.target_dim == 2
        assert model.belief(context[:1], lengths[:1], single=True).batch_shape == ()


@pytest.mark.parametrize("known_time", [False, True])
def test_one_checker_refuses_the_same_inputs_for_learned_and_classical(known_time):
    config = ModelConfig(3, 2, int(known_time),
                         conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4))
    learned, classical = FlowModel(config), _ukf("history", known_time)
    context, lengths = _context()
    query = torch.full((2, 1), 9.0) if known_time else None
    repeated = context.clone()
    repeated[1, 2, 2] = repeated[1, 1, 2]
    nan = context.clone()
    nan[0, 0, 0] = float("nan")
    far = context.clone()
    far[0, 0, 0] = 1e9
    cases = [((context[..., :2], lengths, query), "features per step"),
             ((context, lengths[:1], query), "lengths must have shape"),
             ((context, torch.tensor([0, 4]), query), "at least one point"),
             ((context, torch.tensor([5, 4]), query), "exceeds"),
             ((nan, lengths, query), "NaN or infinite"),
             ((repeated, lengths, query), "history 1 has repeated"),
             ((far, lengths, query), "standard deviations from the training data"),
             ((context, lengths, None if known_time else torch.ones(2, 1)),
              "needs a query" if known_time else "takes no query")]
    for args, message in cases:
        errors = []
        for model in (learned, classical):
            with pytest.raises(InputError, match=message) as error:
                model.belief(*args)
            errors.append(str(error.value))
        assert errors[0] == errors[1]


def test_input_spec_checks_raw_histories_and_target_times():
    spec = InputSpec(3, 1, 2)
    context = spec.history([0.0, 1.0], [[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(context, [[1.0, 2.0, 0.0], [3.0, 4.0, 1.0]])
    for times, observations, message in [([[0.0]], [[1.0, 2.0]], r"shape \(T,\)"),
                                         ([], np.zeros((0, 2)), "empty"),
                                         ([0.0], [[1.0]], r"shape \(1, 2\)"),
                                         ([1.0, 0.0], np.zeros((2, 2)), "strictly increase")]:
        with pytest.raises(InputError, match=message):
            spec.history(times, observations)
    assert InputSpec(2, 0, 1).history([0.0, 1.0], [5.0, 6.0]).shape == (2, 2)
    assert spec.target_time(2.0, 1.0) == 2.0
    for at, message in [(None, "pass at=T"), (1.0, "later than"), ([1.0, 2.0], "at")]:
        with pytest.raises(InputError, match=message):
            spec.target_time(at, 1.0)
    with pytest.raises(InputError, match="drop at="):
        InputSpec(3, 0, 2).target_time(2.0, 1.0)
    assert InputSpec(3, 0, 2).target_time(None, 1.0) is None
    assert InputSpec(1, 0, 2).time_column is None and spec.time_column == -1


def test_a_meta_batch_is_checked_for_shapes_only():
    spec = InputSpec(3, 0, 2, (torch.zeros(3), torch.ones(3)))
    spec.check(torch.empty(2, 4, 3, device="meta"), torch.empty(2, dtype=torch.long,
                                                                device="meta"))
    with pytest.raises(InputError, match="features per step"):
        spec.check(torch.empty(2, 4, 2, device="meta"), torch.empty(2, device="meta"))
