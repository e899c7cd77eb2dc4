"""Many-track streaming: one ``update`` for 1 track, and 1,000 tracks in one call against
1,000 separate filters (one thread).

Trains a tiny run of an LSTM flow (the default conditioner; the weights do not matter for
timing), then times, taking turns: a one-track filter's update (alone, and with
``log_prob`` at one point), one ``update`` of a 1,000-track filter with ``log_prob`` at one
point per track, and the same 1,000 updates made by 1,000 one-track filters.

    python -m benchmarks.tracks [--tracks 1000] [--repeats 30] [--json FILE]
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


def run(tracks: int = 1000, repeats: int = 30, conditioner: str = "lstm") -> dict:
    """Median seconds per call of each way of updating, and tracks per second."""
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "b.h5"
        fb.save_dataset(fb.simulate(fb.VehicleConfig.bimodal(), 300, seed=0), data)
        config = fb.RunConfig.from_dict({
            "data": {"path": str(data)}, "task": {"kind": "history"},
            "model": {"conditioner": {"kind": conditioner}},
            "train": {"iterations": 5, "batch_size": 64, "eval_every": 5}})
        fb.train(config, Path(tmp) / "run", progress=False)
        estimator = fb.load(Path(tmp) / "run")
    trajectories = fb.simulate(fb.VehicleConfig.bimodal(), tracks, seed=1)
    steps = min(len(t.times) for t in trajectories)
    times = np.stack([t.times[:steps] for t in trajectories], 1)  # [T, N]
    obs = np.stack([t.observations[:steps] for t in trajectories], 1)  # [T, N, 2]
    points = torch.as_tensor(obs[:, :, :2], dtype=torch.float32)  # a point per track

    one, one_more = estimator.stream(), estimator.stream()
    many = estimator.stream(tracks=tracks)
    separate = [estimator.stream() for _ in range(tracks)]
    clock = {"k": 0}

    def step() -> int:
        k = clock["k"] % steps
        if k == 0:
            one.reset()
            one_more.reset()
            many.reset()
            for f in separate:
                f.reset()
        return k

    def update_one() -> None:
        k = step()
        one.update(times[k, 0], obs[k, 0])

    def update_one_log_prob() -> None:
        k = step()
        one_more.update(times[k, 0], obs[k, 0]).log_prob(points[k, 0])

    def update_many() -> None:
        k = step()
        many.update(times[k], obs[k]).log_prob(points[k])

    def update_separate() -> None:
        k = step()
        for i, f in enumerate(separate):
            f.update(times[k, i], obs[k, i]).log_prob(points[k, i])

    functions = {"one track, update": update_one,
                 "one track, update + log_prob": update_one_log_prob,
                 f"{tracks} tracks, one call": update_many,
                 f"{tracks} separate filters": update_separate}
    spent: dict[str, list[float]] = {name: [] for name in functions}
    for r in range(repeats + 2):  # two warm-up rounds, then the functions take turns
        for name, fn in functions.items():
            start = time.perf_counter()
            fn()
            if r >= 2:
                spent[name].append(time.perf_counter() - start)
        clock["k"] += 1
    results = {"conditioner": conditioner, "tracks": tracks, "repeats": repeats,
               "threads": 1, "torch": torch.__version__}
    for name, values in spent.items():
        median = float(np.median(values))
        count = tracks if name.startswith(str(tracks)) else 1
        results[name] = {"median_ms": median * 1e3, "tracks_per_s": count / median}
    results["speed-up of one call"] = (results[f"{tracks} separate filters"]["median_ms"]
                                       / results[f"{tracks} tracks, one call"]["median_ms"])
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tracks", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--conditioner", default="lstm", choices=["rnn", "gru", "lstm"])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run(args.tracks, args.repeats, args.conditioner)
    for name, r in results.items():
        if isinstance(r, dict):
            print(f"{name:>30}: median {r['median_ms']:9.3f} ms per call, "
                  f"{r['tracks_per_s']:12,.0f} tracks/s")
    print(f"{'one call over separate filters':>30}: {results['speed-up of one call']:.1f}x")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
