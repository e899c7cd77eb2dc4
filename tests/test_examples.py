"""Every script in ``examples/`` runs to the end (small sizes) and prints its results."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SMALL = {  # the scripts' own options, cut down for the suite
    "simulate_train_evaluate.py": (["--trajectories", "600"], "flow - particle filter"),
    "own_csv.py": ([], "flow - cv-kalman"),
    "online_streaming.py": ([], "updates per track: [10]"),
    "export_and_serve.py": (["--max-steps", "12", "--transforms", "3"], "served"),
    "pendulum.py": (["--trajectories", "60", "--particles", "256"], "flow - particle filter"),
    "bearing_only.py": (["--trajectories", "60", "--particles", "256"],
                        "flow - particle filter"),
    "own_map.py": (["--trajectories", "20", "--particles", "128"], "paired difference"),
}


def test_every_example_is_listed():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SMALL)


@pytest.mark.parametrize("script", sorted(SMALL))
def test_example_runs(script, tmp_path):
    extra, expected = SMALL[script]
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--out", str(tmp_path), "--iterations", "20",
         *extra], capture_output=True, text=True, timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    assert expected in result.stdout, result.stdout
