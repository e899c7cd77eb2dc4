"""Streaming latency: one ``update`` + ``log_prob`` at one point + 100 samples, one thread.

Trains a tiny run of each recurrent conditioner at the published sizes (the weights do not
matter for timing), then times updates along a held-out trajectory.

    python -m benchmarks.latency [--repeats 200] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import flowbelief as fb


def run(repeats: int) -> dict:
    torch.set_num_threads(1)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "b.h5"
        fb.save_dataset(fb.simulate(fb.VehicleConfig.bimodal(), 300, seed=0), data)
        for kind in ("rnn", "gru", "lstm"):
            config = fb.RunConfig.from_dict({
                "data": {"path": str(data)}, "task": {"kind": "history"},
                "model": {"conditioner": {"kind": kind}},
                "train": {"iterations": 5, "batch_size": 64, "eval_every": 5}})
            fb.train(config, Path(tmp) / kind, progress=False)
            estimator = fb.load(Path(tmp) / kind)
            trajectory = fb.load_dataset(data)[0]
            point = trajectory.states[:1, :2]
            stream = estimator.stream()
            times = []
            for r in range(repeats):
                k = r % len(trajectory.times)
                if k == 0:
                    stream.reset()
                start = time.perf_counter()
                belief = stream.update(trajectory.times[k], trajectory.observations[k])
                belief.log_prob(point)
                belief.sample(100)
                times.append(time.perf_counter() - start)
            results[kind] = {"median_ms": float(np.median(times) * 1e3),
                             "p90_ms": float(np.quantile(times, 0.9) * 1e3)}
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run(args.repeats)
    for kind, r in results.items():
        print(f"{kind:>5}: median {r['median_ms']:.2f} ms, p90 {r['p90_ms']:.2f} ms per update")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
