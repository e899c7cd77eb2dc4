"""Imported data without a known model: synthetic pedestrians, flows against ``cv-kalman``.

Pedestrians walk straight at 1.1-1.5 m/s in a random direction and turn once (by 30-90
degrees either way, over 2 s, at a random time); they are observed every 0.4 s with 0.1 m
of noise. The tracks go through a CSV file and ``flowbelief import``, as a user's would;
the target is the next observation (no true states). Flows with the derived inputs (the
default) and with the published ones are scored against the fitted constant-velocity
Kalman filter on the same held-out pairs (paired differences, trajectory-clustered SE):
the default GRU flow with the derived inputs and with the published ones, and the
``history-best`` preset's model at ``--iterations`` (a ``gap-flow``; every point is kept here,
so its gap law has one gap and it is the known-time flow 0.4 s ahead), and the same preset
as a direct flow (``model.kind = "flow"``, the preset before the gap-flow).

    python -m benchmarks.pedestrians --tracks 4000 --iterations 3000 --out results/pedestrians
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from benchmarks.ablation import PAPER_SIZES
from flowbelief.evaluation.scores import Scores


def tracks(count: int, seed: int, steps: tuple[int, int] = (20, 40), dt: float = 0.4,
           noise: float = 0.1) -> list[np.ndarray]:
    """``count`` tracks, each ``(T, 3)``: time, observed x, observed y."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        n = int(rng.integers(*steps, endpoint=True))
        speed = rng.uniform(1.1, 1.5)
        heading = rng.uniform(-np.pi, np.pi)
        turn_at = rng.uniform(0.2, 0.8) * n * dt
        turn = np.deg2rad(rng.uniform(30, 90)) * rng.choice([-1, 1])
        t = np.arange(n) * dt
        # heading ramps linearly by ``turn`` over the 2 s after ``turn_at``
        angle = heading + turn * np.clip((t - turn_at) / 2.0, 0, 1)
        step = speed * dt * np.stack([np.cos(angle), np.sin(angle)], 1)
        position = rng.uniform(-20, 20, 2) + np.cumsum(step, 0) - step[0]
        out.append(np.column_stack([t, position + rng.normal(0, noise, position.shape)]))
    return out


def write_csv(path: Path, data: list[np.ndarray]) -> None:
    with open(path, "w") as f:
        f.write("track,t,px,py\n")
        for m, track in enumerate(data):
            for t, x, y in track:
                f.write(f"p{m},{t:.2f},{x:.4f},{y:.4f}\n")


def flowbelief(*args: str) -> str:
    result = subprocess.run([sys.executable, "-m", "flowbelief", *args], check=True,
                            capture_output=True, text=True)
    return result.stdout


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tracks", type=int, default=4000)
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/pedestrians"))
    args = p.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    csv, h5 = out / "tracks.csv", out / "tracks.h5"
    if not h5.exists():
        write_csv(csv, tracks(args.tracks, args.seed))
        flowbelief("import", str(csv), "--out", str(h5), "--id-col", "track", "--time-col", "t",
                   "--obs-cols", "px,py")
    common = ["--data", str(h5), "--task", "history", "--set", "task.min_history=3", "-q"]
    small = PAPER_SIZES  # the GRU flows: the paper's sizes
    runs = {
        "cv-kalman": ["--model", "cv-kalman"],
        "flow-derived": ["--conditioner", "gru", *small, "--inputs", "derived",
                         "--iterations", str(args.iterations), "--schedule", "cosine",
                         "--lr", "3e-3"],
        "flow-preset": ["--preset", "history-best", "--iterations", str(args.iterations)],
        "flow-preset-direct": ["--preset", "history-best", "--set", "model.kind=flow",
                               "--iterations", str(args.iterations)],
        "flow-published": ["--conditioner", "gru", *small, "--inputs", "published",
                           "--iterations", str(args.iterations), "--schedule", "cosine",
                           "--lr", "3e-3"],
    }
    for name, extra in runs.items():
        if not (out / name / "metrics.json").exists():
            flowbelief("train", *common, *extra, "--seed", str(args.seed), "--out",
                       str(out / name))
    results = {}
    for name in runs:
        against = [] if name == "cv-kalman" else ["--against", str(out / "cv-kalman")]
        results[name] = Scores.from_dict(json.loads(flowbelief("evaluate", str(out / name),
                                                               "--json", *against)))
    summary = {name: {"log_likelihood": r.log_likelihood.mean, "se": r.log_likelihood.se,
                      "coverage": r.coverage.to_dict(), "n": r.n,
                      **({"vs_cv_kalman": r.against.difference.mean,
                          "vs_cv_kalman_se": r.against.difference.se}
                         if r.against is not None else {})}
               for name, r in results.items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
