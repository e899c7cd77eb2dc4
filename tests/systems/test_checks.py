"""The protocol's checks: each way a system can be wrong gets one clear error naming it."""

import dataclasses
from dataclasses import dataclass

import pytest
import torch

from flowbelief.systems import CheckedSystem, SystemModelError
from flowbelief.systems.linear import ControlledLinear, LinearGaussian
from flowbelief.systems.pendulum import Pendulum


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def _variant(**methods: object) -> object:
    """A LinearGaussian subclass with some methods replaced."""
    return dataclass(type("Broken", (LinearGaussian,), dict(methods)))()


def test_a_good_system_passes_and_is_float64() -> None:
    checked = CheckedSystem(LinearGaussian())
    x = checked.initial(7, _gen())
    assert x.shape == (7, 2) and x.dtype == torch.float64
    assert checked.gaussian and checked.transition_density
    assert checked.process_noise(x, 0.0, 0.1).shape == (7, 2, 2)  # broadcast
    assert checked.parameters() == dataclasses.asdict(LinearGaussian())


def test_angles_are_wrapped_after_every_draw() -> None:
    checked = CheckedSystem(Pendulum(angle_std=0.0, rate_std=0.0))
    x = torch.tensor([[3.1, 10.0]], dtype=torch.float64)  # crosses +pi in one step
    stepped = checked.transition(x, 0.0, 0.1, _gen())
    assert -torch.pi <= stepped[0, 0] < torch.pi
    assert torch.isclose(stepped[0, 0], torch.tensor(3.1 + 1.0 - 2 * torch.pi,
                                                     dtype=torch.float64), atol=1e-12)


@pytest.mark.parametrize(("methods", "message"), [
    ({"initial": lambda self, n, g: torch.zeros(n, 3)}, r"initial\(\) returned shape \(4, 3\)"),
    ({"initial": lambda self, n, g: torch.full((n, 2), float("nan"))},
     r"initial\(\) returned 8 NaN or infinite"),
    ({"initial": lambda self, n, g: [[0.0, 0.0]] * n}, r"initial\(\) must return a torch"),
    ({"initial": lambda self, n, g: 1 / 0}, r"initial\(\) failed: ZeroDivisionError"),
])
def test_wrong_outputs_are_named(methods: dict, message: str) -> None:
    with pytest.raises(SystemModelError, match=message):
        CheckedSystem(_variant(**methods)).initial(4, _gen())


def test_nan_log_densities_are_refused_but_minus_infinity_is_allowed() -> None:
    x = torch.zeros(3, 2, dtype=torch.float64)
    z = torch.zeros(3, 1, dtype=torch.float64)
    minus = _variant(observation_log_prob=lambda self, z, x, t: torch.full((3,), -torch.inf))
    assert (CheckedSystem(minus).observation_log_prob(z, x, 0.0) == -torch.inf).all()
    nan = _variant(observation_log_prob=lambda self, z, x, t: torch.full((3,), torch.nan))
    with pytest.raises(SystemModelError, match="observation_log_prob.*NaN or \\+inf"):
        CheckedSystem(nan).observation_log_prob(z, x, 0.0)


def test_declarations_are_checked() -> None:
    @dataclass
    class NoNames(LinearGaussian):
        state_names = ()

    with pytest.raises(SystemModelError, match="state_names is empty"):
        CheckedSystem(NoNames())

    @dataclass
    class BadAngle(LinearGaussian):
        angles = ("heading",)

    with pytest.raises(SystemModelError, match="angles names \\['heading'\\]"):
        CheckedSystem(BadAngle())

    @dataclass
    class Inputs(LinearGaussian):
        input_names = ("odometry",)

    with pytest.raises(SystemModelError, match="declares input_names but lacks the method "
                                               "inputs"):
        CheckedSystem(Inputs())

    @dataclass
    class Clash(ControlledLinear):
        input_names = ("measured",)

    with pytest.raises(SystemModelError, match="named both an observation and an input"):
        CheckedSystem(Clash())

    class NotData(LinearGaussian):
        pass

    with pytest.raises(SystemModelError, match="must be a dataclass"):
        CheckedSystem(dataclass(NotData))  # the class, not an instance


def test_half_a_gaussian_description_is_refused() -> None:
    @dataclass
    class Half(Pendulum):
        observation_noise = None  # type: ignore[assignment]

    with pytest.raises(SystemModelError, match="observation_noise.*missing"):
        CheckedSystem(Half())


def test_asymmetric_noise_is_refused() -> None:
    broken = _variant(process_noise=lambda self, x, t, dt: torch.tensor([[1.0, 0.5],
                                                                        [0.0, 1.0]]))
    with pytest.raises(SystemModelError, match="process_noise\\(\\) is not symmetric"):
        CheckedSystem(broken).process_noise(torch.zeros(2, 2), 0.0, 0.1)


def test_inputs_are_checked_where_they_are_passed() -> None:
    x = torch.zeros(3, 2, dtype=torch.float64)
    controlled = CheckedSystem(ControlledLinear())
    assert controlled.input_names == ("acceleration",) and controlled.recorded_dim == 2
    u = torch.ones(3, 1, dtype=torch.float64)
    assert controlled.transition(x, 0.0, 0.1, _gen(), u).shape == (3, 2)
    with pytest.raises(SystemModelError, match=r"transition\(\) needs its inputs "
                                               r"\(acceleration\)"):
        controlled.transition(x, 0.0, 0.1, _gen())
    with pytest.raises(SystemModelError, match=r"inputs must be finite, of shape \(3, 1\); "
                                               r"got \(3, 2\)"):
        controlled.transition_mean(x, 0.0, 0.1, torch.ones(3, 2))
    with pytest.raises(SystemModelError, match="inputs must be finite"):
        controlled.process_noise(x, 0.0, 0.1, torch.full((3, 1), torch.nan))
    with pytest.raises(SystemModelError, match="was given inputs, but LinearGaussian "
                                               "declares no input_names"):
        CheckedSystem(LinearGaussian()).transition(x, 0.0, 0.1, _gen(), u)
    # no columns of inputs is no input (what the filters pass for a system without them)
    assert CheckedSystem(LinearGaussian()).transition(x, 0.0, 0.1, _gen(),
                                                      torch.zeros(3, 0)).shape == (3, 2)
    broken = dataclass(type("Broken", (ControlledLinear,), {
        "inputs": lambda self, t, u, z, g: torch.zeros(z.shape[0], 2)}))()
    with pytest.raises(SystemModelError, match=r"inputs\(\) returned shape \(3, 2\); "
                                               r"expected \(3, 1\)"):
        CheckedSystem(broken).inputs(0.0, torch.zeros(3, 0, 1), torch.zeros(3, 1, 1), _gen())
