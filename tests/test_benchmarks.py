"""The benchmark suite's reference is the published architecture; a quick run works."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("nflows")

from benchmarks import suite  # noqa: E402
from benchmarks.reference import ReferenceModel  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("kind", ["rnn", "gru", "lstm"])
def test_reference_sizes(kind):
    ours = suite.contender(kind, 3, None)
    # the same conditioner and flow sizes: parameter counts agree exactly
    assert count(ReferenceModel(kind, residual_blocks=0)) == count(ours)
    # the published nflows MADE (two gated residual blocks): ~2,200 parameters, as published
    assert 2_100 <= count(ReferenceModel(kind, residual_blocks=2)) <= 2_300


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
    for key in ("flowbelief", "published", "equal"):
        assert results["train_iteration"]["lstm"][key] > 0
    assert "self cpu" in (out / "profile.txt").read_text().lower()
