"""Your own trajectories from a CSV file: import them, train a flow and the fitted
constant-velocity Kalman filter, and compare the two on the same held-out pairs.

    python examples/own_csv.py --out /tmp/fb-own [--iterations 1500]

The CSV here is made up (pedestrians walking straight, then turning once, observed every
0.4 s with 0.1 m noise); point ``--csv`` at your own file with columns track, t, px, py.
"""

import argparse
from pathlib import Path

import numpy as np

import flowbelief as fb

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", type=Path, default=Path("example-own"))
parser.add_argument("--csv", type=Path, help="your own file (default: a generated one)")
parser.add_argument("--iterations", type=int, default=1500)
args = parser.parse_args()
args.out.mkdir(parents=True, exist_ok=True)

csv = args.csv
if csv is None:  # 600 walkers: straight at 1.1-1.5 m/s, one turn of 30-90 degrees
    csv, rng = args.out / "walkers.csv", np.random.default_rng(0)
    with open(csv, "w") as f:
        f.write("track,t,px,py\n")
        for m in range(600):
            heading, speed = rng.uniform(0, 2 * np.pi), rng.uniform(1.1, 1.5)
            turn_at = rng.integers(5, 20)
            turn = np.radians(rng.uniform(30, 90)) * rng.choice([-1, 1])
            position = rng.uniform(-10, 10, 2)
            for k in range(25):
                if k == turn_at:
                    heading += turn
                position = position + 0.4 * speed * np.array([np.cos(heading), np.sin(heading)])
                x, y = position + rng.normal(0, 0.1, 2)
                f.write(f"walker{m},{0.4 * k:.1f},{x:.3f},{y:.3f}\n")

data = fb.read_trajectories(csv, fb.ImportConfig(id_col="track", time_col="t",
                                                 obs_cols=("px", "py")))
fb.save_dataset(data, args.out / "walkers.h5")
print(f"imported {len(data)} trajectories from {csv}")


def config(model: dict) -> "fb.RunConfig":
    return fb.RunConfig.from_dict({
        "data": {"path": str(args.out / "walkers.h5")},
        "task": {"kind": "history", "window": 8},     # the next observation, from 8 points
        "model": model,
        "train": {"iterations": args.iterations, "batch_size": 512, "seed": 0},
    })


fb.train(config({"kind": "cv-kalman"}), args.out / "cv", progress=False, force=True)
fb.train(config({"kind": "flow", "conditioner": {"kind": "gru"}}), args.out / "flow",
         progress=False, force=True)
scores = fb.evaluate(args.out / "flow", against=args.out / "cv")
cv = scores["against"]
print(f"flow: {scores['log_likelihood']:.3f} nats, cv-kalman: {cv['log_likelihood']:.3f} nats")
print(f"flow - cv-kalman (paired, {cv['n']} pairs): {cv['difference']:+.3f} +- "
      f"{cv['difference_se']:.3f} nats")
print("flow HPD coverage 0.68/0.95/0.997:",
      " / ".join(f"{v:.3f}" for v in scores["coverage"].values()))
