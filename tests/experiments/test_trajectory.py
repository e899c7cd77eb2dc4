"""``reproduce``'s joint 12-step beliefs (the trajectory task on the bimodal dataset): the
runs in every profile, the report's section with its numbers from the runs' evaluations,
and the figure of sampled paths."""

import copy
import math
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

from flowbelief.data.tasks import build_task
from flowbelief.errors import RunError
from flowbelief.experiments import load_profile, reproduce
from flowbelief.experiments.report import render_report
from flowbelief.experiments.reproduce import run_dir
from flowbelief.files import read_json
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

NAMES = ("trajectory-flow", "trajectory-cv", "trajectory-cv-kalman")
KINDS = {"trajectory-flow": "flow", "trajectory-cv": "cv", "trajectory-cv-kalman": "cv-kalman"}


def _trajectory_only(spec) -> bool:
    return spec.table == "trajectory"


@pytest.mark.parametrize("name", ["quick", "full", "tiny"])
def test_every_profile_has_the_trajectory_runs(name):
    profile = load_profile(name)
    specs = [s for s in profile.runs if s.table == "trajectory"]
    assert [s.name for s in specs] == list(NAMES)
    for spec in specs:
        config = spec.run_config("d.h5", spec.seeds[0], profile.defaults)
        assert spec.dataset == "bimodal" and spec.seeds == (0,)
        assert config.task.kind == "trajectory" and config.task.steps == 12
        assert config.model.kind == KINDS[spec.name]
        settings = {**profile.evaluation, **spec.evaluation}
        # 24-dimensional flows sample slowly: few sampled contexts and draws per run
        assert settings["coverage_contexts"] * settings["coverage_samples"] <= 200_000


def test_the_quick_flow_is_the_preset_at_a_short_budget():
    from flowbelief.presets import preset

    quick = load_profile("quick")
    spec = quick.run("trajectory-flow")
    config = spec.run_config("d.h5", 0, quick.defaults)
    recipe = preset("trajectory-best")
    for key in ("conditioner", "flow"):
        for option, value in recipe["model"][key].items():
            assert getattr(getattr(config.model, key), option) == \
                (tuple(value) if isinstance(value, list) else value), (key, option)
    for option in ("batch_size", "lr", "schedule"):
        assert getattr(config.train, option) == recipe["train"][option], option
    assert 300 <= config.train.iterations <= 800
    assert "short budget" in spec.label and f"{config.train.iterations} iterations" in spec.label
    assert quick.run("trajectory-flow").evaluation == {"coverage_contexts": 300,
                                                       "coverage_samples": 100}
    full = load_profile("full").run("trajectory-flow")
    assert full.run_config("d.h5", 0, {}).train.iterations == recipe["train"]["iterations"]


def test_the_quick_task_gives_enough_pairs():
    """The quick profile's 10,000 bimodal trajectories (about 15 kept points each): contexts
    of 4 to 8 points give about 15,000 pairs, over 1,000 of them held out."""
    quick = load_profile("quick")
    spec = quick.datasets["bimodal"]
    dataset = simulate(VehicleConfig.for_scenario(spec["scenario"]), spec["trajectories"],
                       seed=spec["seed"])
    task = quick.run("trajectory-flow").run_config("d.h5", 0, quick.defaults).task
    assert len(build_task(dataset, task)) > 12_000
    train, _, test = dataset.split([0.8, 0.1, 0.1], seed=0)
    assert len(build_task(test, task)) > 1_000 and len(build_task(train, task)) > 10_000


def _record(monkeypatch) -> dict:
    """Record the trajectory figure's panels as ``draw_figures`` saves it."""
    from flowbelief.experiments import figures

    seen = {}
    save = figures.save_figure

    def recording(fig, path):
        if Path(path).name == "trajectories.png":
            seen["axes"] = [(ax.get_xlabel(), ax.get_ylabel(), ax.get_title())
                            for ax in fig.axes if ax.get_visible()]
            seen["legend"] = [t.get_text() for legend in fig.legends for t in legend.texts]
            seen["lines"] = [len(ax.collections) for ax in fig.axes if ax.get_xlabel() == "x (m)"]
        return save(fig, path)

    monkeypatch.setattr(figures, "save_figure", recording)
    return seen


def _rows(report: str) -> dict[str, list[str]]:
    start = report.index("## Joint 12-step beliefs")
    section = report[start:report.index("\n## ", start + 1)]
    rows = {}
    for line in section.splitlines():
        if line.startswith("| ") and not line.startswith("| model"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells
    return rows


@pytest.mark.slow
def test_tiny_reproduce_writes_the_section_and_the_figure(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    seen = _record(monkeypatch)
    metrics = reproduce("tiny", out, progress=False, only=_trajectory_only)
    report = (out / "report.md").read_text()
    profile = load_profile("tiny")
    assert "## Joint 12-step beliefs (bimodal dataset)" in report
    assert "particle filter's belief over a joint path" in report and "not tractable" in report
    assert "deterministic" in report and "equal its ADE@1 / FDE@1" in report
    rows = _rows(report)
    assert set(rows) == {profile.run(n).label for n in NAMES}
    for name in NAMES:
        evaluation = read_json(run_dir(out, profile.run(name), 0) / "evaluation.json")
        assert metrics["runs"][name]["seeds"]["0"]["n"] == evaluation["n"]
        cells = rows[profile.run(name).label]
        assert cells[1] == "1"
        assert cells[2] == f"{evaluation['n']:,} ({evaluation['coverage_contexts']:,})"
        assert cells[3] == f"{evaluation['log_likelihood_per_step']:.3f}"
        assert evaluation["log_likelihood_per_step"] == pytest.approx(
            evaluation["log_likelihood"] / 12)
        ade = f"{evaluation['ade_1']:.3f} / {evaluation['fde_1']:.3f}"
        best = f"{evaluation['min_ade_20']:.3f} / {evaluation['min_fde_20']:.3f}"
        assert cells[5] == ade
        if name == "trajectory-cv":  # the field's reading first, the sampled one after
            assert cells[4].startswith(ade + " (deterministic") and best in cells[4]
        else:
            assert cells[4] == best
        assert cells[6] == f"{evaluation['kde_nll']:.3f}"
        assert cells[7] == (f"{evaluation['coverage']['0.95']:.3f} / "
                            f"{evaluation['final_coverage']['0.95']:.3f}")
        assert all(math.isfinite(evaluation[k]) for k in ("min_ade_20", "ade_1", "kde_nll"))
    # the figure: labelled panels with a colour bar each, one legend naming every element
    figure = out / metrics["figures"]["trajectories"]
    assert metrics["figures"]["trajectories"] == "figures/trajectories.png"
    assert figure.stat().st_size > 1000 and "](figures/trajectories.png)" in report
    panels = [a for a in seen["axes"] if a[0] == "x (m)"]
    assert 2 <= len(panels) <= 3 and all(a[1] == "y (m)" for a in panels)
    colorbars = [a for a in seen["axes"] if "log-density" in a[1]]
    assert len(colorbars) == len(panels)
    assert all("observations to t =" in a[2] for a in panels)
    assert seen["lines"] == [1] * len(panels)  # the sampled paths, one collection each
    legend = " | ".join(seen["legend"])
    for text in ("observations", "sampled paths of the flow", "joint log-density",
                 "Kalman filter: mean path", "true future path"):
        assert text in legend, text
    # resumable: a re-run trains and scores nothing
    capsys.readouterr()
    reproduce("tiny", out, progress=False, only=_trajectory_only)
    said = capsys.readouterr().err
    assert "[train]" not in said and "[evaluate]" not in said
    # ... and a changed profile is refused, not reported under the new settings
    changed = tmp_path / "changed.toml"
    changed.write_text('[profile]\nextends = "tiny"\n[overrides.trajectory-flow]\n'
                       'config = { train = { iterations = 3 } }\n')
    with pytest.raises(RunError, match="another configuration"):
        reproduce(changed, out, progress=False, only=_trajectory_only)
    plt.close("all")


def _metrics() -> dict:
    from .test_report import _seed, metrics

    data = metrics()

    def run(label, kind, **summary):
        base = {"seeds": [0], "n": 1406, "coverage_contexts": 300, "steps": 12,
                "log_likelihood": -29.568, "log_likelihood_per_step": -2.464,
                "min_ade_20": 2.5, "min_fde_20": 4.25, "ade_1": 6.0, "fde_1": 12.5,
                "kde_nll": 3.125, "coverage": {"0.68": 0.6, "0.95": 0.875, "0.997": 0.97},
                "final_coverage": {"0.68": 0.7, "0.95": 0.9375, "0.997": 1.0},
                "train_time_s": 20.0}
        return {"label": label, "table": "trajectory", "published": None, "ceiling": False,
                "best": False, "variant": "", "dataset": "bimodal",
                "config": {"task": {"kind": "trajectory"}, "model": {"kind": kind}},
                "summary": {**base, **summary},
                "seeds": {"0": _seed(calibration={"levels": [0.5], "observed": [0.5]})}}

    data["runs"].update({
        "trajectory-flow": run("the flow", "flow"),
        "trajectory-cv": run("constant velocity", "cv", min_ade_20=7.0, min_fde_20=9.0),
        "trajectory-cv-kalman": run("Kalman", "cv-kalman", log_likelihood_per_step=-43.66)})
    return data


def test_the_section_shows_the_summaries():
    report = render_report(_metrics())
    rows = _rows(report)
    assert rows["the flow"] == ["the flow", "1", "1,406 (300)", "-2.464", "2.500 / 4.250",
                                "6.000 / 12.500", "3.125", "0.875 / 0.938"]
    assert rows["constant velocity"][4] == ("6.000 / 12.500 (deterministic; sampled from its "
                                            "fitted spread: 7.000 / 9.000)")
    assert rows["Kalman"][3] == "-43.660"
    assert "on 300 held-out pairs per model" in report
    assert "n/a" not in report.split("## Joint")[1].split("## Figures")[0]
    # the section comes after the paper's tables
    assert report.index("## Table II") < report.index("## Joint 12-step beliefs")


def test_non_finite_sampled_metrics_are_named_not_printed():
    data = copy.deepcopy(_metrics())
    data["runs"]["trajectory-flow"]["summary"].update(min_ade_20=float("nan"),
                                                      kde_nll=float("nan"))
    report = render_report(data)
    row = _rows(report)["the flow"]
    assert row[4] == "n/a / 4.250" and row[6] == "n/a" and "nan" not in report
    assert "*n/a* (the flow): a sample-based metric is not finite" in report


def test_no_trajectory_runs_no_section():
    from .test_report import metrics

    assert "Joint" not in render_report(metrics())
