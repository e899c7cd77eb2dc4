"""The registry of estimator kinds is the one table config, CLI and loader read; a kind
added through ``register`` alone trains, evaluates and loads like a built-in one."""

import dataclasses
from dataclasses import dataclass

import pytest
import torch
from click.testing import CliRunner
from torch.distributions import Independent, Normal

import flowbelief
from flowbelief import registry
from flowbelief.belief import Belief
from flowbelief.cli import main
from flowbelief.config import ConfigError, DataConfig, ModelSpec, RunConfig
from flowbelief.contract import Estimator, InputSpec, Untrained
from flowbelief.data import hdf5 as datasets
from flowbelief.data.inputs import last_point
from flowbelief.data.tasks import Batch, TaskConfig
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def test_kinds_and_how_they_are_made():
    assert registry.names() == ("flow", "gap-flow", "mdn", "cvae", "ukf", "pf", "ekf",
                                "cv-kalman", "cv")
    learned = [name for name in registry.names() if registry.kind(name).learned]
    assert learned == ["flow", "gap-flow", "mdn", "cvae"]
    for name in registry.names():  # every builder, loader and options class imports
        kind = registry.kind(name)
        assert callable(registry._resolve(kind.builder))
        assert callable(registry._resolve(kind.loader))
        assert dataclasses.is_dataclass(kind.read_options({}))


def test_config_and_cli_take_their_choices_from_the_registry():
    with pytest.raises(ConfigError, match="model.kind must be one of .*cv-kalman"):
        ModelSpec(kind="nope")
    text = CliRunner().invoke(main, ["train", "--help"]).output
    flat = text.replace("\n", "").replace(" ", "")
    assert "flow|gap-flow|mdn|cvae|ukf|pf|ekf|cv-kalman|cv" in flat


@pytest.mark.parametrize("kind, options, message", [
    ("mdn", {"componets": 3}, r"unknown key\(s\) in model.options: \['componets'\]"),
    ("mdn", {"components": "3"}, "model.options.components must be of type int"),
    ("mdn", {"components": 0}, "model.options.components must be at least 1"),
    ("mdn", {"hidden": []}, "model.options.hidden must list"),
    ("cvae", {"layers": 2.0}, "model.options.layers must be of type int"),
    ("cvae", {"importance": 0}, "model.options.importance must be at least 1"),
    ("flow", {"components": 3}, r"unknown key\(s\) in model.options: \['components'\]"),
    ("gap-flow", {"gap_law": {}}, r"unknown key\(s\) in model.options"),
    ("ukf", {"alpha": "0.1"}, "model.options.alpha must be of type float"),
    ("ukf", {"alpha": 1.5}, "model.options: alpha must be <= 1.0"),
    ("pf", {"particles": 1}, "model.options: particles must be an integer >= 2"),
    ("pf", {"output": "samples"}, "model.options: output must be one of"),
    ("cv-kalman", {"gapz": 8}, r"unknown key\(s\) in model.options: \['gapz'\]"),
    ("cv-kalman", {"gaps": 0}, "gaps must be a positive integer"),
    ("cv", {"scale": 1.0}, r"unknown key\(s\) in model.options: \['scale'\]"),
])
def test_options_are_typed_per_kind(kind, options, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig.from_dict({"model": {"kind": kind, "options": options}})


def test_options_keep_their_defaults_and_their_table():
    assert registry.kind("mdn").read_options({"hidden": [16]}).hidden == (16,)
    assert registry.kind("pf").read_options({}).particles is None  # 256 vehicle, 4096 system
    config = RunConfig.from_dict({"model": {"kind": "cvae", "options": {"layers": 2}}})
    assert config.to_dict()["model"]["options"] == {"layers": 2}  # as written


def test_an_import_error_surfaces_as_itself(monkeypatch):
    monkeypatch.setitem(registry._KINDS, "broken",
                        registry.Kind("broken", "flowbelief.no_such_module:build",
                                      "flowbelief.no_such_module:load"))
    with pytest.raises(ModuleNotFoundError, match="flowbelief.no_such_module"):
        registry.kind("broken").load({})


def test_unknown_checkpoint_kind():
    with pytest.raises(registry.UnknownKind, match="'nope'"):
        registry.from_checkpoint({"kind": "nope"})


# --- a toy kind, added through register() alone -------------------------------------------
@dataclass(frozen=True)
class ToyOptions:
    """The toy's ``[model.options]``: the spread of its Gaussian (metres)."""

    scale: float = 1.0

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ConfigError(f"model.options.scale must be positive, got {self.scale}")


class LastObservation(torch.nn.Module):
    """An isotropic Gaussian around the last observation: ``Untrained`` (nothing to fit)."""

    kind = "toy"
    exact_log_prob = True
    learned = False

    def __init__(self, options: ToyOptions, spec: InputSpec) -> None:
        super().__init__()
        self.options, self.spec = options, spec

    @property
    def input_spec(self) -> InputSpec:
        return self.spec

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def predict(self, batch):
        last = last_point(batch.context, batch.lengths)[:, :self.spec.target_dim].double()
        return Independent(Normal(last, torch.full_like(last, self.options.scale)), 1)

    def belief(self, context, lengths, query=None, single=False, samples=4096, seed=0):
        self.spec.check(context, lengths, query)
        batch = Batch(context, lengths, query, torch.zeros(len(lengths), self.spec.target_dim))
        return Belief(self.predict(batch), single=single, samples=samples, seed=seed)

    def checkpoint(self):
        return {"format": "flowbelief-model", "kind": "toy", "version": 1,
                "config": {"scale": self.options.scale, "shapes": [
                    self.spec.feature_dim, self.spec.query_dim, self.spec.target_dim]}}

    def summary(self):
        return {"iterations": 0, "trained": False, "parameters": 0}


def _build(spec, data, standardizer, vehicle=None, dataset=None):
    return LastObservation(registry.kind(spec.kind).read_options(spec.options),
                           InputSpec(data.feature_dim, data.query_dim, data.target_dim))


def _load(checkpoint, standardizer=None):
    return LastObservation(ToyOptions(checkpoint["config"]["scale"]),
                           InputSpec(*checkpoint["config"]["shapes"]))


def test_a_kind_added_through_register_trains_evaluates_and_loads(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "_KINDS", dict(registry._KINDS))  # undone after the test
    registry.register("toy", _build, _load, learned=False, options=ToyOptions)
    assert "toy" in registry.names() and not registry.kind("toy").learned
    with pytest.raises(ConfigError, match="model.options.scale must be positive"):
        ModelSpec(kind="toy", options={"scale": -1.0})
    path = datasets.save(simulate(VehicleConfig.bimodal(), 60, seed=2), tmp_path / "d.h5")
    config = RunConfig(data=DataConfig(path=str(path)), task=TaskConfig(kind="filter"),
                       model=ModelSpec(kind="toy", options={"scale": 2.0}))
    summary = flowbelief.train(config, tmp_path / "run", progress=False)
    assert summary["trained"] is False
    result = flowbelief.evaluate(tmp_path / "run")
    assert result["model"] == "toy" and result["n"] > 0
    estimator = flowbelief.load(tmp_path / "run")
    model = estimator.model
    assert isinstance(model, Estimator) and isinstance(model, Untrained)
    assert model.options == ToyOptions(2.0)
    belief = estimator.belief([0.0, 0.1, 0.2], [[1.0, 2.0], [1.5, 2.5], [2.0, 3.0]])
    torch.testing.assert_close(belief.mean, torch.tensor([2.0, 3.0], dtype=torch.float64),
                               atol=0.2, rtol=0)
    with pytest.raises(InputError, match="strictly increase"):
        estimator.belief([0.0, 0.0], [[1.0, 2.0], [1.5, 2.5]])


def test_only_kinds_with_beliefs_on_the_circle_build_for_angles():
    from flowbelief.data.tasks import build_task
    from tests.data.angles import pendulum

    assert [n for n in registry.names() if registry.kind(n).circular] == [
        "flow", "gap-flow", "ukf", "pf", "ekf"]
    data = build_task(pendulum(count=20), TaskConfig(kind="filter", min_history=2,
                                                     target=("theta", "omega")))
    standardizer = data.fit_standardizer()
    for name in ("mdn", "cv-kalman"):
        with pytest.raises(ConfigError, match=f"'{name}' has no beliefs on the circle"):
            registry.build(ModelSpec(kind=name), data, standardizer, dataset=data.dataset)
    flow = registry.build(ModelSpec(kind="flow"), data, standardizer)
    assert flow.config.circular == (0,)
