"""The benchmark suite's reference is the published architecture; a quick run works."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("nflows")

from nflows.transforms.made import MADE  # noqa: E402

from benchmarks import suite  # noqa: E402
from benchmarks.reference import ReferenceModel  # noqa: E402
from flowbelief.models.flows import ResidualMADE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("kind", ["rnn", "gru", "lstm"])
def test_reference_sizes(kind):
    reference = ReferenceModel(kind)
    # the published nflows MADE (two residual blocks): ~2,200 parameters, as published
    assert 2_100 <= count(reference) <= 2_300
    same = suite.contender(kind, 3, None, residual_blocks=2)
    made = [m for m in same.modules() if isinstance(m, ResidualMADE)]
    theirs = [m for m in reference.modules() if isinstance(m, MADE)]
    assert len(made) == len(theirs) == 10
    # the same MADEs, conditioner and base network; the LU maps differ in storage only:
    # flowbelief keeps full D x D lower and upper factors (10 numbers for D = 2, 4 of them
    # used), nflows the 4 used numbers and a bias (6)
    assert [count(m) for m in made] == [count(m) for m in theirs]
    assert count(same) - count(reference) == 10 * (10 - 6)
    assert count(suite.contender(kind, 3, None)) < 0.5 * count(reference)  # the default


def test_interleaved_gives_a_median_per_function():
    calls = []
    result = suite.interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")},
                               repeats=3, warmup=1)
    assert set(result) == {"a", "b"} and all(v >= 0 for v in result.values())
    assert calls == ["a", "b"] + ["a", "b"] * 3  # warm-up, then taking turns


def test_reference_windows_match_flowbelief_batches():
    problem, model = suite.make_problem("gru", 60)
    batch = problem.train.batch(torch.arange(5))
    w = problem.windows
    scaled = (batch.context - model.context_loc) / model.context_scale
    for i in range(5):
        n = int(batch.lengths[i])
        torch.testing.assert_close(w.context[i, :n], scaled[i, :n])
        assert torch.all(w.context[i, n:] == 0)
    torch.testing.assert_close(w.targets[:5], (batch.target - model.target_loc)
                               / model.target_scale)


@pytest.mark.slow
def test_quick_suite_runs(tmp_path):
    out = tmp_path / "bench"
    subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--out", str(out),
                    "--kinds", "identity,lstm", "--skip", "quality,memory,data"],
                   cwd=ROOT, check=True, capture_output=True, timeout=600)
    results = json.loads((out / "benchmarks.json").read_text())
    for key in ("flowbelief", "flowbelief-published", "published"):
        assert results["train_iteration"]["lstm"][key] > 0
    assert "self cpu" in (out / "profile.txt").read_text().lower()
    for architecture in ("published", "default"):  # the train loop end to end, and the step
        row = results["loop"][architecture]
        assert row["loop_ms"] > 0 and row["step_ms"] > 0, row
        assert row["loop_over_step"] == row["loop_ms"] / row["step_ms"]
    assert results["loop"]["published"]["nflows_ms"] > 0


def test_many_track_benchmark_runs_small():
    from benchmarks import tracks

    result = tracks.run(tracks=4, repeats=1, conditioner="gru")
    for name in ("one track, update", "4 tracks, one call", "4 separate filters"):
        assert result[name]["median_ms"] > 0 and result[name]["tracks_per_s"] > 0
    assert result["speed-up of one call"] > 0


def test_trajectory_benchmark_runs_small():
    from benchmarks import trajectories

    result = trajectories.run(iterations=3, repeats=1)
    for name in ("20 paths of 12 steps, one history", "log-density of one path",
                 "20 one-step samples (2-D), one history"):
        assert result[name]["median_ms"] > 0
    assert result["train, trajectory"]["ms_per_iteration"] > 0


def test_ablation_table_pairs_gains_by_seed(tmp_path):
    from benchmarks import ablation

    def rows(gaps):
        return [{"seed": s, "gap": g, "gap_se": 0.001, "pairs": 10,
                 "log_likelihood_std": 1.0, "coverage": {"0.68": 0.68}, "train_time_s": 60}
                for s, g in enumerate(gaps)]

    path = tmp_path / "abl.json"
    path.write_text(json.dumps({"paper": rows([-0.3, -0.2, -0.4]),
                                "inputs": rows([-0.2, -0.2, -0.2])}))
    table = ablation.summarize(path).splitlines()
    assert len(table) == 4
    assert "| -0.300 ± 0.100 | n/a |" in table[2]
    # gains paired by seed: +0.1, 0, +0.2
    assert "| -0.200 ± 0.000 | +0.100 ± 0.100 |" in table[3]


def test_defaults_table_collects_score_files_and_pairs_gains_by_seed(tmp_path):
    from benchmarks import defaults

    assert ("history", "gap", 0) in defaults.runs((0,))
    assert ("known", "gap", 0) not in defaults.runs((0,))  # a gap-flow is for the history task
    # evaluate_run's scores (a recorded history run's) with train_time_s, as run() writes them
    recorded = json.loads((ROOT / "tests" / "evaluation" / "scores_recorded.json").read_text())
    for name, gap in (("history-old-s0", -0.3), ("history-old-s1", -0.1),
                      ("history-new-s0", -0.1), ("history-new-s1", -0.05)):
        scores = {**recorded["history-lstm-against"],
                  "coverage": {"0.68": 0.68, "0.95": 0.95, "0.997": 1.0},
                  "log_likelihood_std": 1.0, "train_time_s": 60}
        scores["against"] = {**scores["against"], "difference": gap, "difference_se": 0.01,
                             "n": 20000}
        (tmp_path / f"{name}.json").write_text(json.dumps(scores))
    target = tmp_path / "defaults.json"
    defaults.collect(tmp_path, target)
    table = defaults.summarize(target).splitlines()
    assert len(table) == 4
    assert "| 2 | -0.200 ± 0.141 |  |" in table[2]
    # gains paired by seed: +0.2 and +0.05
    assert "| 2 | -0.075 ± 0.035 | +0.125 ± 0.106 |" in table[3]


def test_gap_mixture_benchmark_runs_small(tmp_path):
    from click.testing import CliRunner

    import flowbelief as fb
    from flowbelief.cli import main
    from flowbelief.vehicle.model import VehicleConfig
    from flowbelief.vehicle.simulator import simulate

    data = tmp_path / "b.h5"
    fb.save_dataset(simulate(VehicleConfig.bimodal(), 120, seed=4), data)
    for name, flags in (("known", ["--known-time", "--iterations", "10"]),
                        ("pf", ["--model", "pf"])):
        result = CliRunner().invoke(main, ["train", "--data", str(data), "--task", "history",
                                           *flags, "--out", str(tmp_path / name), "-q"])
        assert result.exit_code == 0, result.output
    out = tmp_path / "gap.json"
    subprocess.run([sys.executable, "-m", "benchmarks.gap_mixture", "--data", str(data),
                    "--pf", str(tmp_path / "pf"), str(tmp_path / "known"), "--out", str(out),
                    "--coverage-contexts", "50"], cwd=ROOT, check=True, capture_output=True,
                   timeout=300)
    result = json.loads(out.read_text())
    run = result["runs"][str(tmp_path / "known")]
    assert result["pairs"] > 0 and run["gap_to_pf"] < 0.5 and run["gap_to_pf_se"] > 0
