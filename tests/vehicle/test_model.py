"""The vehicle's parameters: checked when made, round trip through plain data."""

import dataclasses

import pytest

from flowbelief.vehicle.model import VehicleConfig


@pytest.mark.parametrize(
    "bad",
    [
        {"scenario": "trimodal"},
        {"dt": float("nan")},
        {"dt": -0.1},
        {"sigma_v": -1.0},
        {"keep_prob": 0.0},
        {"keep_prob": 1.5},
        {"horizon": float("inf")},
        {"variant": "nope"},
    ],
)
def test_bad_parameters_raise_clear_errors(bad):
    with pytest.raises(ValueError, match="|".join(bad)):
        VehicleConfig(**bad)


def test_config_round_trip():
    cfg = VehicleConfig.bimodal(keep_prob=0.3)
    assert VehicleConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown key.*vehicle parameters.*wheelbase"):
        VehicleConfig.from_dict({**cfg.to_dict(), "wheelbase": 3})
    assert dataclasses.replace(cfg, dt=0.2).steps == 75
