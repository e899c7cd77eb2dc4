"""``Scores``: every score dict read and given back key for key (recorded evaluations of each
task kind and estimator family, older runs' subsets, live ones in their key order); the
generic text table line for line as the command line's; malformed dicts named; a new
metric is one field."""

import copy
import dataclasses
import json
from pathlib import Path

import pytest

from flowbelief import registry
from flowbelief.config import RunConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.evaluation.render_scores import render
from flowbelief.evaluation.scores import (
    Block,
    Estimate,
    Forecast,
    Scores,
    ScoresError,
    as_scores,
    metric,
    slots,
    summary_keys,
)
from flowbelief.runs.pipeline import evaluate_run, train_run
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

# `flowbelief evaluate --json` of tiny runs (the tiny reproduce profile's, scored with
# --coverage-contexts 40 --kl-draws 2; history-lstm also --against history-pf), and one
# evaluation.json that reproduce wrote (with its training record)
RECORDED = json.loads((Path(__file__).parent / "scores_recorded.json").read_text())


def reference_lines(result: dict) -> str:
    """The command line's table (cli.py's evaluate on main, copied verbatim; click.echo
    collects the lines, registry is flowbelief.registry)."""
    echoed = []

    class click:  # noqa: N801 - stands in for the module
        @staticmethod
        def echo(text):
            echoed.append(text + "\n")

    bound = " (a lower bound)" if result["log_likelihood_is_bound"] else ""
    rows = [
        ("data", result["data"]),
        ("model", f"{result['model']}" + ("" if not registry.kind(result["model"]).learned else
                                           f" / {result['conditioner']}")
         + f" on the {result['task']} task"),
        ("targets scored", f"{result['n']}"),
        (f"log-likelihood, standardized{bound}",
         f"{result['log_likelihood_std']:.4f} +- {result['log_likelihood_std_se']:.4f}"),
        (f"log-likelihood, physical (nats){bound}",
         f"{result['log_likelihood']:.4f} +- {result['log_likelihood_se']:.4f}"),
    ]
    if result.get("short_trajectories"):
        rows.append(("trajectories too short for the task (skipped)",
                     f"{result['short_trajectories']} of {result['trajectories']}"))
    rows += [(f"HPD coverage at {k} (nominal)", f"{v:.3f}")
             for k, v in result["coverage"].items()]
    if "energy_score" in result:
        rows += [("energy score (lower is better)",
                  f"{result['energy_score']:.4f} +- {result['energy_score_se']:.4f}"),
                 ("RMSE of the mean / of the most likely sample",
                  f"{result['rmse_mean']:.4f} / {result['rmse_mode']:.4f}"),
                 ("minADE / minFDE, best of 20",
                  f"{result['min_ade_20']:.4f} / {result['min_fde_20']:.4f}"),
                 (f"sharpness: mean 0.95 HPD volume ({result['sharpness_units']})",
                  f"{result['sharpness_hpd95']:.4g} +- {result['sharpness_hpd95_se']:.2g}")]
        if result.get("nonfinite_samples"):
            rows.append(("non-finite samples (replaced by finite draws of their belief)",
                         f"{result['nonfinite_samples']:.2%}"))
    if "ade_1" in result:
        rows += [(f"log-likelihood per step ({result['steps']} steps, nats)",
                  f"{result['log_likelihood_per_step']:.4f}"),
                 ("ADE / FDE of the mean path (K = 1)",
                  f"{result['ade_1']:.4f} / {result['fde_1']:.4f}"),
                 ("ADE / FDE of the most likely sampled path",
                  f"{result['ade_1_mode']:.4f} / {result['fde_1_mode']:.4f}"),
                 ("KDE NLL from samples (nats per step)",
                  f"{result['kde_nll']:.4f} +- {result['kde_nll_se']:.4f}")]
        rows += [(f"final position's HPD coverage at {k} (KDE)", f"{v:.3f}")
                 for k, v in result["final_coverage"].items()]
    if "kl_t13_mean" in result:
        rows += [("KL at t = 13 s (mean +- std over draws)",
                  f"{result['kl_t13_mean']:.4f} +- {result['kl_t13_std']:.4f}"),
                 ("KL noise floor (data vs data)",
                  f"{result['kl_noise_floor_mean']:.4f} +- {result['kl_noise_floor_std']:.4f}"),
                 ("log-likelihood at t = 13 s, physical",
                  f"{result['log_likelihood_t13']:.4f} +- {result['log_likelihood_t13_se']:.4f}")]
    if "against" in result:
        other = result["against"]
        rows += [(f"against {other['run']} ({other['model']}), its log-likelihood (nats)",
                  f"{other['log_likelihood']:.4f}"),
                 ("paired difference, this minus that (nats)",
                  f"{other['difference']:+.4f} +- {other['difference_se']:.4f} (SE clustered "
                  f"by trajectory, {other['n']} pairs)")]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"{key:<{width}}  {value}")
    if result.get("by_step"):
        click.echo("\nby step ahead:")
        click.echo(f"{'step':>5} {'mean path error':>16} {'best of 20':>11} {'KDE NLL':>8}")
        for row in result["by_step"]:
            click.echo(f"{row['step']:>5} {row['displacement_mean']:>16.3f} "
                       f"{row['min_displacement_20']:>11.3f} {row['kde_nll']:>8.3f}")
    if result.get("by_horizon"):
        click.echo("\nby time ahead of the last observation (s):")
        click.echo(f"{'ahead':>10} {'pairs':>7} {'log-lik. (nats)':>20} {'cov. 0.95':>9} "
                   f"{'energy':>8} {'RMSE':>8} {'minFDE20':>8}")
        for row in result["by_horizon"]:
            sampled = (f"{row['coverage_0.95']:>9.3f} {row['energy_score']:>8.3f} "
                       f"{row['rmse_mean']:>8.3f} {row['min_fde_20']:>8.3f}"
                       if row["n_sampled"] else f"{'(none sampled)':>35}")
            click.echo(f"{row['ahead_s']:>10} {row['n']:>7} "
                       f"{row['log_likelihood']:>10.3f} +- {row['log_likelihood_se']:<6.3f} "
                       f"{sampled}")
    return "".join(echoed)


def rendered(scores: Scores) -> str:
    lines = render(scores, learned=registry.kind(scores.run.model).learned)
    return "".join(line + "\n" for line in lines)


def variants() -> dict[str, dict]:
    """Dicts that scoring writes beside the recorded ones: a horizon none of whose pairs was
    sampled, non-finite draws, no skipped trajectories named, and older runs' subsets (the
    first evaluations had no forecasting metrics, no skipped counts, no settings)."""
    out = {}
    history = copy.deepcopy(RECORDED["history-lstm-against"])
    row = history["by_horizon"][1]
    for key in ("coverage_0.95", "energy_score", "rmse_mean", "min_fde_20"):
        del row[key]
    row["n_sampled"] = 0
    history["nonfinite_samples"] = 0.0125
    out["none-sampled-nonfinite"] = history
    first = {k: v for k, v in RECORDED["temporal-cvae"].items()
             if k in ("n", "log_likelihood", "log_likelihood_se", "log_likelihood_std",
                      "log_likelihood_std_se", "log_likelihood_is_bound", "coverage",
                      "coverage_contexts", "calibration", "data", "model", "task",
                      "conditioner") or "t13" in k or k.startswith("kl_")}
    out["first-format"] = first
    forecast = {k: v for k, v in RECORDED["trajectory-flow"].items()
                if k not in ("nonfinite_samples", "data_fingerprint", "split", "settings",
                             "evaluation_file")}
    out["before-nonfinite"] = forecast
    out["eth-ucy"] = {**RECORDED["trajectory-flow"], "model_fingerprint": "sha256:ab",
                      "test_fingerprint": "sha256:cd"}
    out["benchmarks-defaults"] = {**RECORDED["history-lstm-against"], "train_time_s": 2.5}
    return out


ALL = {**RECORDED, **variants()}


@pytest.mark.parametrize("name", sorted(ALL))
def test_every_recorded_dict_round_trips(name):
    data = ALL[name]
    scores = Scores.from_dict(data)
    assert scores.to_dict() == data
    assert json.dumps(scores.to_dict(), sort_keys=True) == json.dumps(data, sort_keys=True)
    assert as_scores(scores) is scores and as_scores(data) == scores


@pytest.mark.parametrize("name", sorted(ALL))
def test_the_table_is_the_command_lines(name):
    assert rendered(Scores.from_dict(ALL[name])) == reference_lines(ALL[name])


def test_the_blocks_are_typed():
    scores = Scores.from_dict(RECORDED["history-lstm-against"])
    assert scores.log_likelihood == Estimate(RECORDED["history-lstm-against"]["log_likelihood"],
                                             RECORDED["history-lstm-against"]["log_likelihood_se"])
    assert scores.coverage.p95 == RECORDED["history-lstm-against"]["coverage"]["0.95"]
    assert scores.against.difference.se == RECORDED["history-lstm-against"]["against"][
        "difference_se"]
    assert scores.by_horizon[0].n == RECORDED["history-lstm-against"]["by_horizon"][0]["n"]
    assert scores.temporal is None and scores.trajectory is None
    assert scores.run.settings.max_pairs is None
    temporal = Scores.from_dict(RECORDED["temporal-flow"])
    assert temporal.temporal.kl_t13.mean == RECORDED["temporal-flow"]["kl_t13_mean"]
    assert temporal.by_horizon is None and temporal.against is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        temporal.n = 3
    reproduced = Scores.from_dict(RECORDED["reproduce-history-best"])
    assert reproduced.training["train_time_s"] >= 0


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """Evaluations of tiny runs, as evaluate_run gives them now (in their key order): the
    temporal task (the UKF, KL at 13 s; the CVAE, a bound), the history task (cv-kalman
    against the UKF, by horizon), the trajectory task (cv, by step)."""
    root = tmp_path_factory.mktemp("live")
    datasets.save(simulate(VehicleConfig(), 400, seed=2), root / "u.h5")
    datasets.save(simulate(VehicleConfig.bimodal(), 80, seed=3), root / "b.h5")
    tiny = {"iterations": 2, "batch_size": 32, "eval_every": 2, "val_size": 50}
    runs = {
        "temporal-ukf": ("u.h5", {"kind": "temporal"}, {"kind": "ukf"}),
        "temporal-cvae": ("u.h5", {"kind": "temporal"},
                          {"kind": "cvae", "conditioner": {"kind": "identity"},
                           "options": {"importance": 4, "layers": 1}}),
        "history-ukf": ("b.h5", {"kind": "history"}, {"kind": "ukf"}),
        "history-cv-kalman": ("b.h5", {"kind": "history"}, {"kind": "cv-kalman"}),
        "trajectory-cv": ("b.h5", {"kind": "trajectory", "steps": 4, "window": 4,
                                   "min_history": 2}, {"kind": "cv"})}
    for name, (data, task, model) in runs.items():
        config = RunConfig.from_dict({"data": {"path": str(root / data)}, "task": task,
                                      "model": model, "train": tiny})
        train_run(config, root / name, progress=False)
    options = {"coverage_contexts": 30, "coverage_samples": 40, "kl_draws": 2, "write": False}
    out = {name: evaluate_run(root / name, **options) for name in runs if name != "history-ukf"}
    out["history-cv-kalman"] = evaluate_run(root / "history-cv-kalman",
                                            against=root / "history-ukf", **options)
    return out


def key_order(value):
    if isinstance(value, dict):
        return [(k, key_order(v)) for k, v in value.items()]
    if isinstance(value, list):
        return [key_order(v) for v in value]
    return None


@pytest.mark.parametrize("name", ["temporal-ukf", "temporal-cvae", "history-cv-kalman",
                                  "trajectory-cv"])
def test_live_evaluations_round_trip_in_their_key_order(live, name):
    result = live[name]
    scores = Scores.from_dict(result)
    assert scores.to_dict() == result
    assert key_order(scores.to_dict()) == key_order(result)
    # the table is the old one plus the SBC and TARP rows (test_calibration checks those)
    assert scores.sbc is not None and scores.tarp is not None
    assert rendered(dataclasses.replace(scores, sbc=None, tarp=None)) == reference_lines(result)
    lines = rendered(scores).splitlines()
    assert any(line.startswith("SBC, worst of ") for line in lines)
    assert any(line.startswith("TARP: max |ECP - alpha| ") for line in lines)
    kinds = {"temporal-ukf": "temporal", "temporal-cvae": "temporal",
             "history-cv-kalman": "by_horizon", "trajectory-cv": "trajectory"}
    block = kinds[name]
    assert getattr(scores, block) is not None, block
    assert scores.log_likelihood_is_bound is (name == "temporal-cvae")


def test_malformed_dicts_are_named():
    good = RECORDED["history-lstm-against"]
    cases = [
        ({k: v for k, v in good.items() if k != "log_likelihood_se"},
         "missing key 'log_likelihood_se'"),
        ({**good, "log_likelihod": 1.0}, "unknown key 'log_likelihod'"),
        ({**good, "n": "12"}, "'n' must be an integer, got '12'"),
        ({**good, "n": True}, "'n' must be an integer, got True"),
        ({**good, "coverage": {**good["coverage"], "0.95": None}},
         "'coverage.0.95' must be a number, got None"),
        ({**good, "by_horizon": [*good["by_horizon"][:2], {**good["by_horizon"][2], "n": 1.5}]},
         "'by_horizon[2].n' must be an integer, got 1.5"),
        ({**good, "against": {**good["against"], "extra": 1}}, "unknown key 'against.extra'"),
        ({**good, "calibration": [0.1]}, "'calibration' must be a mapping, got list"),
        ({**good, "by_horizon": {}}, "'by_horizon' must be a list, got dict"),
        ({k: v for k, v in good.items() if k != "rmse_mode"}, "missing key 'rmse_mode'"),
        ({k: v for k, v in good.items() if k != "task"}, "missing key 'task'"),
    ]
    for data, message in cases:
        with pytest.raises(ScoresError, match=message.replace("[", r"\[").replace(".", r"\.")):
            Scores.from_dict(data)
    with pytest.raises(ScoresError, match="must be a mapping, got list"):
        Scores.from_dict([good])
    assert issubclass(ScoresError, ValueError)


def test_two_fields_of_one_key_are_refused():
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Twice(Block):
        log_likelihood: Estimate = metric()
        log_likelihood_se: float = metric()

    with pytest.raises(TypeError, match="log_likelihood_se"):
        slots(Twice)
    assert len({k for s in slots(Scores) for k in s.keys()}) == len(Scores.own_keys())


def test_a_new_metric_is_one_field():
    """A metric added as one field (here to copies of ``Scores`` and of the forecasting
    block) is read, given back and shown in the table, and summarized over seeds, with no
    other change."""

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Angular(Forecast):
        heading_error: float | None = metric("heading error", "rad", False, optional=True,
                                             order=125, seeds="mean")

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class WithEcp(Scores):
        forecast: Angular | None = metric(optional=True)
        ecp_error: Estimate | None = metric("expected coverage error", "", False, optional=True,
                                       order=175, seeds=("mean", None))

    data = {**RECORDED["trajectory-flow"], "heading_error": 0.25, "ecp_error": 0.0125,
            "ecp_error_se": 0.003}
    scores = WithEcp.from_dict(data)
    assert scores.ecp_error == Estimate(0.0125, 0.003) and scores.forecast.heading_error == 0.25
    assert scores.to_dict() == data
    lines = render(scores, learned=True)
    old = render(Scores.from_dict(RECORDED["trajectory-flow"]), learned=True)
    heading = next(i for i, line in enumerate(lines) if line.startswith("heading error (rad) "))
    ecp = next(i for i, line in enumerate(lines)
               if line.startswith("expected coverage error "))
    assert lines[heading].endswith("  0.2500") and lines[ecp].endswith("  0.0125 +- 0.0030")
    assert lines[heading - 1].startswith("sharpness")  # its place: order 125
    assert lines[ecp - 1].startswith("final position's HPD coverage at 0.997")
    assert [line for i, line in enumerate(lines) if i not in (heading, ecp)] == old
    keys = summary_keys(WithEcp)
    assert "heading_error" in keys["mean"] and "ecp_error" in keys["mean"]
    assert "ecp_error_se" not in keys["first"] + keys["mean"]
    with pytest.raises(ScoresError, match="unknown key 'heading_error'"):
        Scores.from_dict(data)


def test_summary_keys_are_reproduces():
    """The keys ``reproduce`` summarizes over seeds (its lists before they were metadata)."""
    keys = summary_keys()
    assert set(keys["mean"]) == {
        "log_likelihood", "log_likelihood_std", "kl_t13_mean", "log_likelihood_t13",
        "log_likelihood_t13_std", "kl_noise_floor_mean", "log_likelihood_per_step",
        "min_ade_20", "min_fde_20", "ade_1", "fde_1", "kde_nll", "energy_score",
        "nonfinite_samples"}
    assert set(keys["first"]) == {
        "log_likelihood_se", "log_likelihood_std_se", "kl_t13_std", "kl_noise_floor_std",
        "log_likelihood_t13_se", "log_likelihood_is_bound", "n", "steps", "coverage_contexts",
        "min_ade_20_se", "min_fde_20_se", "ade_1_se", "fde_1_se", "kde_nll_se"}
    assert keys["levels"] == ["coverage", "final_coverage"]
