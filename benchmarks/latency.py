"""Streaming latency: one ``update`` + ``log_prob`` at one point + 100 samples, one thread.

Trains a tiny run of each recurrent conditioner at the published sizes (the weights do not
matter for timing), then times updates along a held-out trajectory, the eager and the
compiled filter (``stream(compile=True)``) taking turns.

    python -m benchmarks.latency [--repeats 200] [--no-compile] [--json FILE]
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


def run(repeats: int, compiled: bool = True) -> dict:
    torch.set_num_threads(1)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "b.h5"
        fb.save_dataset(fb.simulate(fb.VehicleConfig.bimodal(), 300, seed=0), data)
        trajectory = fb.load_dataset(data)[0]
        point = trajectory.states[:1, :2]
        for kind in ("rnn", "gru", "lstm"):
            config = fb.RunConfig.from_dict({
                "data": {"path": str(data)}, "task": {"kind": "history"},
                "model": {"conditioner": {"kind": kind}},
                "train": {"iterations": 5, "batch_size": 64, "eval_every": 5}})
            fb.train(config, Path(tmp) / kind, progress=False)
            estimator = fb.load(Path(tmp) / kind)
            streams = {kind: estimator.stream()}
            if compiled:
                start = time.perf_counter()
                streams[f"{kind}-compiled"] = estimator.stream(compile=True)
                results[f"{kind}-compiled"] = {"compile_s": time.perf_counter() - start}
            times: dict[str, list[float]] = {name: [] for name in streams}
            for r in range(repeats):  # the filters take turns, update by update
                k = r % len(trajectory.times)
                for name, stream in streams.items():
                    if k == 0:
                        stream.reset()
                    start = time.perf_counter()
                    belief = stream.update(trajectory.times[k], trajectory.observations[k])
                    belief.log_prob(point)
                    belief.sample(100)
                    times[name].append(time.perf_counter() - start)
            for name, t in times.items():
                results.setdefault(name, {}).update(
                    median_ms=float(np.median(t) * 1e3), p90_ms=float(np.quantile(t, 0.9) * 1e3))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--no-compile", action="store_true",
                        help="leave out the compiled filters (stream(compile=True))")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run(args.repeats, compiled=not args.no_compile)
    for name, r in results.items():
        extra = f" (compiling took {r['compile_s']:.0f} s)" if "compile_s" in r else ""
        print(f"{name:>14}: median {r['median_ms']:.2f} ms, p90 {r['p90_ms']:.2f} ms per "
              f"update{extra}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
