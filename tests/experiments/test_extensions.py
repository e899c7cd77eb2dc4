"""A task and an estimator added through their registries alone, as a user's own code adds
them, run through a reproduce profile of their own: trained, scored and in the report."""

from flowbelief import registry, tasks
from flowbelief.experiments.reproduce import reproduce
from flowbelief.tasks.registry import KINDS
from tests.tasks.test_registry import TwoBackTask
from tests.test_registry import ToyOptions, _build, _load

PROFILE = """
[profile]
name = "extensions"
description = "a toy task and a toy estimator"

[evaluation]
kl_draws = 2
coverage_contexts = 30
max_test_pairs = 100

[datasets.bimodal]
scenario = "bimodal"
trajectories = 120
seed = 1

[defaults.model]
conditioner = { hidden = 4, embedding = 4 }
flow = { hidden = [4] }

[defaults.train]
batch_size = 64
eval_every = 4
val_size = 100

[[runs]]
name = "two-back-flow"
table = "variants"
variant = "two points back"
label = "flow, toy task"
dataset = "bimodal"
config.task = { kind = "two-back" }
config.model = { conditioner = { kind = "gru" } }
config.train = { iterations = 4 }

[[runs]]
name = "filter-toy"
table = "variants"
variant = "filter"
label = "toy estimator"
dataset = "bimodal"
config.task = { kind = "filter" }
config.model = { kind = "toy", options = { scale = 2.0 } }
"""


def test_a_registered_task_and_estimator_run_through_reproduce_and_the_report(
        tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "_KINDS", dict(registry._KINDS))  # undone after the test
    monkeypatch.setitem(KINDS, "two-back", TwoBackTask)
    registry.register("toy", _build, _load, learned=False, options=ToyOptions)
    assert "two-back" in tasks.names() and "toy" in registry.names()
    profile = tmp_path / "extensions.toml"
    profile.write_text(PROFILE)
    metrics = reproduce(profile, tmp_path / "out", progress=False)
    assert set(metrics["runs"]) == {"two-back-flow", "filter-toy"}
    report = (tmp_path / "out" / "report.md").read_text()
    for label in ("flow, toy task", "toy estimator", "two points back"):
        assert label in report, label
