"""Learned and classical estimators meet in the typed contract of ``flowbelief.contract``."""

import pytest
import torch

from flowbelief.contract import Predictor, Streaming, Trainable, Untrained
from flowbelief.data.tasks import TaskConfig
from flowbelief.filters.classical import ClassicalModel
from flowbelief.filters.ukf import UKFBaseline
from flowbelief.models.base import BeliefModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.cvae import ConditionalVAE
from flowbelief.models.mdn import MixtureDensityNetwork
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig


def test_learned_models_are_trainable_and_stream():
    config = ModelConfig(3, 2, conditioner=ConditionerConfig(kind="gru", hidden=4, embedding=4))
    for cls in (BeliefModel, MixtureDensityNetwork, ConditionalVAE):
        model = cls(config)
        assert isinstance(model, Predictor) and isinstance(model, Trainable)
        assert isinstance(model, Streaming) and model.recurrent
        assert not isinstance(model, Untrained)
    assert BeliefModel(config).compilable and not MixtureDensityNetwork(config).compilable


def test_classical_filters_are_untrained_predictors():
    model = ClassicalModel("ukf", UKFBaseline(VehicleConfig(), TaskConfig(kind="filter")))
    assert isinstance(model, Predictor) and isinstance(model, Untrained)
    assert not isinstance(model, Trainable) and not isinstance(model, Streaming)
    assert model.summary() == {"iterations": 0, "trained": False, "parameters": 0}


def test_step_checks_times_and_the_query():
    config = ModelConfig(3, 2, 1, conditioner=ConditionerConfig(kind="rnn", hidden=4,
                                                                 embedding=4))
    model = BeliefModel(config)
    embedding, state = model.step(torch.tensor([[0.0, 0.0, 1.0]]), None, torch.tensor([[2.0]]))
    assert embedding.shape == (1, model.context_dim)
    for point, at, message in [([[0.0, 0.0, 1.0]], [[2.0]], "strictly increase"),
                               ([[0.0, 0.0, 2.0]], None, "pass at="),
                               ([[0.0, 0.0, 2.0]], [[1.5]], "later than")]:
        with pytest.raises(InputError, match=message):
            model.step(torch.tensor(point), state, None if at is None else torch.tensor(at))
