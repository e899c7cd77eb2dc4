"""``report.md`` from a ``reproduce`` directory's metrics: what it says about reused runs,
negative KL estimates, and how runs and settings are listed (no Python reprs)."""

import copy
import re

import pytest

from flowbelief.experiments.report import render_report


def _calibration():
    return {"levels": [0.5, 1.0], "observed": [0.5, 1.0]}


# a seed's evaluation: the temporal task's block (6 KL points), as reproduce stores it
TEMPORAL = {"log_likelihood_t13": -6.0, "log_likelihood_t13_se": 0.5,
            "log_likelihood_t13_std": -1.0, "n_t13": 12, "kl_t13_mean": 0.5, "kl_t13_std": 0.3,
            "kl_noise_floor_mean": 0.1, "kl_noise_floor_std": 0.2, "kl_points": 6,
            "kl_draws": 2}


def _seed(**changes):
    """One seed's evaluation (a complete score dict), with ``changes``."""
    base = {"n": 100, "log_likelihood": -3.0, "log_likelihood_se": 0.1,
            "log_likelihood_std": 1.0, "log_likelihood_std_se": 0.1,
            "log_likelihood_is_bound": False,
            "coverage": {"0.68": 0.7, "0.95": 0.95, "0.997": 1.0}, "coverage_contexts": 50,
            "calibration": _calibration(), **TEMPORAL, "training": {"train_time_s": 2.0}}
    return {**base, **changes}


def _run(label, table, kind, *, ceiling=False, summary=None, config=None):
    base = {"seeds": [0], "log_likelihood": -3.0, "log_likelihood_std": 1.0,
            "log_likelihood_std_se": 0.1, "log_likelihood_se": 0.1, "n": 100,
            "coverage": {"0.68": 0.7, "0.95": 0.95, "0.997": 1.0}, "train_time_s": 2.0}
    return {"label": label, "table": table, "published": None, "ceiling": ceiling,
            "best": False, "variant": "", "dataset": "d",
            "config": config or {"task": {"kind": "history"}, "model": {"kind": kind}},
            "summary": {**base, **(summary or {})},
            "seeds": {"0": _seed()}}


def metrics(kl=0.5, floor=(0.1, 0.2), reused=None):
    """A small reproduce metrics dict: one temporal run, a flow and the particle filter."""
    temporal = _run("UKF", "I", "ukf", config={
        "task": {"kind": "temporal"}, "model": {"kind": "ukf"},
        "train": {"iterations": 2, "schedule": "cosine", "hidden": [8, 8], "amp": False}},
        summary={"kl_t13_mean": kl, "kl_t13_std": 0.3, "kl_noise_floor_mean": floor[0],
                 "kl_noise_floor_std": floor[1], "log_likelihood_t13": -6.0,
                 "log_likelihood_t13_se": 0.5})
    result = {
        "profile": "tiny", "description": "test profile", "elapsed_s": 12.0,
        "command": "flowbelief reproduce --profile tiny",
        "environment": {"cpus": 2, "processor": "x86_64", "platform": "Linux",
                        "torch_threads": 1, "packages": {"torch": "2.0"}, "python": "3.11"},
        "datasets": {"bimodal": {"scenario": "bimodal", "trajectories": 300}},
        "evaluation": {"kl_draws": 2, "max_test_pairs": 200},
        "runs": {"temporal-ukf": temporal,
                 "history-lstm": _run("flow + LSTM", "II", "flow",
                                      summary={"log_likelihood_std": 0.5}),
                 "history-pf": _run("particle filter (Bayes-optimal ceiling)", "II", "pf",
                                    ceiling=True, summary={"log_likelihood_std": 2.0})},
        "figures": {}}
    if reused is not None:
        result["reused"] = reused
    return result


def fresh():
    return {name: {"0": {"trained": False, "scored": False}}
            for name in ("temporal-ukf", "history-lstm", "history-pf")}


def intro(report):
    return next(line for line in report.splitlines() if line.startswith("This invocation"))


def test_a_fresh_run_claims_no_reuse():
    report = render_report(metrics(reused=fresh()))
    assert "reused" not in report.lower()
    assert "every run was trained and scored by this invocation" in intro(report)


def test_a_rerun_names_what_it_reused():
    reused = fresh()
    reused["temporal-ukf"]["0"] = {"trained": True, "scored": True}
    reused["history-lstm"]["0"] = {"trained": True, "scored": False}
    report = render_report(metrics(reused=reused))
    line = intro(report)
    assert "2 of the 3 trained runs" in line and "reused, not retrained" in line
    assert "`temporal-ukf` (seed 0)" in line and "`history-lstm` (seed 0)" in line
    assert "history-pf" not in line
    assert "scored again by this invocation: `history-lstm` (seed 0)" in line
    rows = {row.split("|")[1].strip(): row for row in report.splitlines()
            if row.startswith("| `")}
    assert "| reused |" in rows["`temporal-ukf`"]
    assert "| reused, scored again |" in rows["`history-lstm`"]
    assert "| trained and scored |" in rows["`history-pf`"]

    everything = {name: {"0": {"trained": True, "scored": True}} for name in reused}
    assert "all 3 trained runs" in intro(render_report(metrics(reused=everything)))


def test_seeds_of_one_run_can_differ():
    reused = fresh()
    reused["history-lstm"] = {"0": {"trained": True, "scored": True},
                              "1": {"trained": False, "scored": False}}
    report = render_report(metrics(reused=reused))
    assert "`history-lstm` (seed 0)" in intro(report)
    assert "seed 0: reused; seed 1: trained and scored" in report


def test_metrics_without_a_reuse_record_claim_nothing():
    report = render_report(metrics())
    assert "reused" not in intro(report).lower()
    assert "by this invocation" not in intro(report)


def test_runs_and_settings_are_not_python_reprs():
    report = render_report(metrics(reused=fresh()))
    assert "{'" not in report and "': " not in report and "True" not in report
    rows = [line for line in report.splitlines() if line.startswith("| `temporal-ukf`")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[:5] == ["`temporal-ukf`", "UKF", "0", "2 s", "trained and scored"]
    assert cells[5] == ('`task.kind = "temporal"`, `model.kind = "ukf"`, '
                        '`train.iterations = 2`, `train.schedule = "cosine"`, '
                        '`train.hidden = [8, 8]`, `train.amp = false`')
    assert "Evaluation settings: `kl_draws = 2`, `max_test_pairs = 200`" in report
    header = report.splitlines().index(
        "| run | model | seeds | training per seed | this invocation | "
        "configuration overrides |")
    assert report.splitlines()[header + 1] == "|---|---|---|---|---|---|"


def test_the_runs_table_gives_training_times_in_one_unit_and_scoring_overrides():
    data = metrics(reused=fresh())
    data["runs"]["history-lstm"]["seeds"] = {
        str(s): _seed(training={"train_time_s": t})
        for s, t in enumerate((13_000.0, 14_000.0, 3_000.0))}
    data["runs"]["history-lstm"]["evaluation"] = {"coverage_contexts": 10000}
    del data["runs"]["history-pf"]["seeds"]["0"]["training"]
    data["runs"]["temporal-ukf"]["seeds"]["0"]["training"] = {"iterations": 0,
                                                              "trained": False}
    rows = {line.split(" | ")[0]: [c.strip() for c in line.strip("|").split("|")]
            for line in render_report(data).splitlines() if line.startswith("| `")}
    lstm = rows["| `history-lstm`"]
    assert lstm[3] == "0.8-3.9 h"  # seconds to hours, one unit for the range
    assert lstm[5].endswith("`evaluation.coverage_contexts = 10000`")
    assert rows["| `history-pf`"][3] == "n/a"  # no training recorded: no claim
    assert rows["| `temporal-ukf`"][3] == "not trained"  # a filter has nothing to learn
    assert "evaluation." not in rows["| `history-pf`"][5]


def test_a_run_without_overrides_and_a_pipe_in_a_value():
    data = metrics(reused=fresh())
    data["runs"]["history-lstm"]["config"] = {}
    data["runs"]["history-pf"]["config"] = {"model": {"kind": "a|b"}}
    report = render_report(data)
    assert "none (the defaults)" in report
    assert '`model.kind = "a\\|b"`' in report  # a pipe would split the table's cell


@pytest.mark.parametrize("kl, floor, shown", [
    (-0.5, (0.1, 0.2), ["UKF -0.500"]),
    (0.5, (-0.9, 0.4), ["the noise floor -0.900"]),
    (-0.5, (-0.9, 0.4), ["UKF -0.500", "the noise floor -0.900"]),
])
def test_negative_kl_gets_a_note(kl, floor, shown):
    report = render_report(metrics(kl, floor))
    notes = [line for line in report.splitlines() if line.startswith("*Negative KL")]
    assert len(notes) == 1
    for text in shown:
        assert text in notes[0]
    assert "finite samples (6 points each side)" in notes[0]
    assert f"is {floor[0]:.3f} ± {floor[1]:.3f} here" in notes[0]
    assert "6 held-out points against 6 model samples" in report


def test_no_note_without_a_negative_kl():
    report = render_report(metrics(0.5, (0.1, 0.2)))
    assert "Negative KL" not in report


def test_the_note_without_a_noise_floor():
    data = metrics(-0.5)
    summary = data["runs"]["temporal-ukf"]["summary"]
    del summary["kl_noise_floor_mean"], summary["kl_noise_floor_std"]
    note = next(line for line in render_report(data).splitlines()
                if line.startswith("*Negative KL"))
    assert "no noise floor was computed" in note


def test_the_kl_point_count_falls_back_when_unknown():
    data = copy.deepcopy(metrics())
    for key in TEMPORAL:  # scored without the temporal task's block
        data["runs"]["temporal-ukf"]["seeds"]["0"].pop(key)
    assert re.search(r"k = 1, 1,000 held-out points", render_report(data))


def _ablation_metrics():
    """Three steps against the particle filter, 3 / 3 / 2 seeds, with known gaps."""
    result = metrics()
    gaps = {"history-lstm": {"0": 0.30, "1": 0.26, "2": 0.28},
            "step-one": {"0": 0.20, "1": 0.20, "2": 0.16},
            "step-two": {"0": 0.05, "1": 0.03}}
    for name, seeds in gaps.items():
        run = result["runs"].get(name) or _run(name, "ablation", "flow")
        run["against"] = "history-pf"
        run["summary"]["gap_to_ceiling_seeds"] = seeds
        run["summary"]["gap_to_ceiling_se_seeds"] = {s: 0.002 + 0.001 * int(s) for s in seeds}
        run["seeds"] = {s: _seed(coverage={"0.68": 0.68 + 0.01 * int(s), "0.95": 0.95,
                                           "0.997": 1.0},
                                 training={"train_time_s": 60.0 * (1 + int(s))})
                        for s in seeds}
        result["runs"][name] = run
    result["ablation"] = {"title": "", "steps": [
        {"run": "history-lstm", "change": "the paper's recipe"},
        {"run": "step-one", "change": "+ one"}, {"run": "step-two", "change": "+ two"}]}
    return result


def test_the_ablation_table_pairs_each_step_with_the_one_before():
    report = render_report(_ablation_metrics())
    section = report.split("## What bought what")[1].split("##")[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "`" in line]
    assert len(rows) == 3
    assert "particle filter (Bayes-optimal ceiling)" in section
    # step 0: gap 0.280 ± 0.020, no gain; SE 0.002-0.004; coverage and time ranges
    assert rows[0] == ("| 0 | `history-lstm` | the paper's recipe | 3 | 0.280 ± 0.020 | "
                       "0.002-0.004 | n/a | 0.680-0.700 | 1.0-3.0 min |")
    # step 1: per-seed gains 0.10, 0.06, 0.12 -> 0.093 ± 0.031
    assert "| 0.187 ± 0.023 | 0.002-0.004 | 0.093 ± 0.031 |" in rows[1]
    # step 2 ran 2 seeds: gains 0.15 and 0.17 over those seeds only, and it says so
    assert "| 2 | 0.040 ± 0.014 |" in rows[2] and "| 0.160 ± 0.014 (2 seeds) |" in rows[2]


def test_no_ablation_table_without_two_scored_steps():
    result = _ablation_metrics()
    del result["runs"]["step-one"]["summary"]["gap_to_ceiling_seeds"]
    del result["runs"]["step-two"]["summary"]["gap_to_ceiling_seeds"]
    assert "What bought what" not in render_report(result)
    result.pop("ablation")
    assert "What bought what" not in render_report(result)


def test_the_report_sums_the_compute_of_every_run():
    result = metrics()
    times = {"temporal-ukf": (0.0, 4.0), "history-lstm": (5400.0, 60.0),
             "history-pf": (0.0, 1800.0)}
    for name, (train, score) in times.items():
        result["runs"][name]["seeds"]["0"].update(training={"train_time_s": train},
                                                  evaluation_time_s=score)
    line = intro(render_report(result))
    assert ("Over all 3 runs (one per seed), whichever invocation or shard ran them: 1.5 h of "
            "training and 31.1 min of scoring, the longest training 1.5 h") in line
    assert "CPU time" not in line  # not recorded for these runs: no claim
    result["runs"]["history-lstm"]["seeds"]["0"]["training"]["train_cpu_time_s"] = 5040.0
    assert "1.5 h of training (1.4 h of CPU time: core-seconds, without waits for a core) " \
        "and 31.1 min of scoring" in intro(render_report(result))
    bare = metrics()
    for run in bare["runs"].values():
        run["seeds"]["0"].pop("training")
    assert "Over all" not in intro(render_report(bare))  # nothing recorded: no claim


def test_coverage_names_the_contexts_it_was_counted_on():
    """One count for a whole table goes in its caption, with the standard error it gives;
    rows counted on different numbers of contexts name their own count in the cell."""
    data = metrics()
    for run in data["runs"].values():
        run["summary"]["coverage_contexts"] = 2000
    report = render_report(data)
    assert "Coverage: of 2,000 held-out contexts per seed (its standard error at 0.68: 0.010 " \
           "from 2,000), mean over seeds." in report
    assert "highest-density regions, of 2,000 held-out contexts per seed" in report  # table I
    assert report.count("Coverage:") == 2  # tables I (one sentence) and II
    lstm = next(line for line in report.splitlines() if line.startswith("| flow + LSTM"))
    assert "| 0.700 / 0.950 / 1.000 |" in lstm  # the count is in the caption, not the cell
    data["runs"]["history-lstm"]["summary"]["coverage_contexts"] = 10000
    report = render_report(data)
    assert "each of the held-out contexts per seed in brackets (its standard error at 0.68: " \
           "0.010 from 2,000, 0.005 from 10,000)" in report
    rows = {line.split(" | ")[0]: line for line in report.splitlines() if line.startswith("| ")}
    assert "0.700 / 0.950 / 1.000 (10,000) |" in rows["| flow + LSTM"]
    assert "0.700 / 0.950 / 1.000 (2,000) |" in rows["| particle filter (Bayes-optimal ceiling)"]
    assert "0.700 / 0.950 / 1.000 |" in rows["| UKF"]  # table I: one count, in its caption


def test_the_calibration_table_shows_sbc_and_tarp_of_the_runs_that_have_them():
    import numpy as np

    from flowbelief.evaluation.calibration import calibration_entries, sbc_ranks, tarp_fractions

    assert "Calibration: SBC and TARP" not in render_report(metrics())  # older evaluations
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(300, 2))
    truth = mu + rng.normal(size=mu.shape)
    draws = mu[None] + 0.6 * rng.normal(size=(100, 300, 2))
    entries = calibration_entries(sbc_ranks(draws, truth), tarp_fractions(draws, truth), 100)
    data = metrics()
    data["runs"]["history-lstm"]["seeds"]["0"].update(entries)
    report = render_report(data)
    assert "## Calibration: SBC and TARP" in report
    row = next(line for line in report.splitlines()
               if line.startswith("| flow + LSTM | 1 | ") and "underdispersed" in line)
    assert f"{entries['tarp']['max_deviation']:.3f}" in row and "(dim " in row
