"""Data benchmark: simulate 100,000 trajectories, write them, build the history task.

    python -m benchmarks.data [--trajectories 100000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def run(trajectories: int) -> dict:
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        ds = simulate(VehicleConfig.bimodal(), trajectories, seed=0)
        results["simulate_s"] = time.perf_counter() - start
        start = time.perf_counter()
        datasets.save(ds, Path(tmp) / "d.h5")
        results["write_s"] = time.perf_counter() - start
        results["simulate_and_write_s"] = results["simulate_s"] + results["write_s"]
        start = time.perf_counter()
        ds = datasets.load(Path(tmp) / "d.h5")
        results["read_s"] = time.perf_counter() - start
    start = time.perf_counter()
    task = build_task(ds, TaskConfig(kind="history"))
    results["history_task_s"] = time.perf_counter() - start
    index = np.random.default_rng(0).integers(0, len(task), 2048)
    start = time.perf_counter()
    for _ in range(20):
        task.batch(index)
    results["batch_2048_ms"] = (time.perf_counter() - start) / 20 * 1e3
    results.update(trajectories=trajectories, points=ds.num_points, pairs=len(task))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trajectories", type=int, default=100_000)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run(args.trajectories)
    for key, value in results.items():
        print(f"{key:>22}: {value:.3f}" if isinstance(value, float) else f"{key:>22}: {value}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
