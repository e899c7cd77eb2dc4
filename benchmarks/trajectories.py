"""Joint trajectory beliefs: training time per iteration and the time to sample 20 paths of
12 steps for one history (the pedestrian protocol's best-of-20), one thread.

Builds the ``trajectory-best`` model (LSTM(32) + MAF K=10 with 64 hidden units, a 24-value
joint target: 12 steps of x, y) on a synthetic pedestrian set in the ETH/UCY layout, times
training steps at the preset's batch (512), then, taking turns: 20 paths for one history,
the log-density of one path, and (for comparison) 20 samples of a one-step (2-D) belief of
the same conditioner and flow sizes.

    python -m benchmarks.trajectories [--iterations 60] [--repeats 30] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import flowbelief as fb
from flowbelief.presets import preset


def _release(root: Path) -> Path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.data.eth_ucy_files import make_release

    return make_release(root, scenes=("zara1",), pedestrians=80, seed=0)


def run(iterations: int = 60, repeats: int = 30) -> dict:
    """Median milliseconds of each operation (one thread)."""
    torch.set_num_threads(1)
    from flowbelief.data import eth_ucy

    results: dict = {"threads": 1, "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        splits = eth_ucy.read_scene(_release(tmp / "release"), "zara1")
        for split, data in splits.items():
            fb.save_dataset(data, tmp / f"{split}.h5")
        base = preset("trajectory-best")
        runs = {}
        for name, task in (("trajectory", base["task"]),
                           ("one step", {"kind": "history", "window": 8, "min_history": 8,
                                         "horizon": 1})):
            values = {**base, "task": task,
                      "data": {"path": str(tmp / "train.h5"), "val_path": str(tmp / "val.h5"),
                               "test_path": str(tmp / "test.h5")},
                      "train": {**base["train"], "iterations": iterations,
                                "eval_every": 10 * iterations}}
            config = fb.RunConfig.from_dict(values)
            summary = fb.train(config, tmp / name.replace(" ", "-"), progress=False)
            runs[name] = fb.load(tmp / name.replace(" ", "-"))
            results[f"train, {name}"] = {"ms_per_iteration": summary["train_time_s"] /
                                         iterations * 1e3, "iterations": iterations,
                                         "batch": config.train.batch_size}
        trajectory = splits["test"][int(np.argmax(splits["test"].lengths))]
        times, obs = trajectory.times[:8], trajectory.observations[:8]
        joint = runs["trajectory"].belief(times, obs)
        single = runs["one step"].belief(times, obs)
        path = torch.as_tensor(trajectory.observations[8:20].reshape(1, -1),
                               dtype=torch.float32)
        functions = {
            "20 paths of 12 steps, one history": lambda: joint.sample(20),
            "log-density of one path": lambda: joint.log_prob(path),
            "20 one-step samples (2-D), one history": lambda: single.sample(20),
        }
        spent: dict[str, list[float]] = {k: [] for k in functions}
        with torch.inference_mode():
            for r in range(repeats + 3):
                for name, fn in functions.items():
                    start = time.perf_counter()
                    fn()
                    if r >= 3:
                        spent[name].append(time.perf_counter() - start)
        for name, values in spent.items():
            results[name] = {"median_ms": float(np.median(values)) * 1e3,
                             "p90_ms": float(np.quantile(values, 0.9)) * 1e3}
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run(args.iterations, args.repeats)
    for name, r in results.items():
        if isinstance(r, dict):
            print(f"{name:>40}: " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else
                                              f"{k} {v}" for k, v in r.items()))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
