"""The training loop end to end against the model step alone, and the nflows reference.

``flowbelief train`` per iteration (``fit``: batch drawing, derived inputs, the step, the
non-finite checks, the schedule, the progress bookkeeping) is timed as the difference of two
runs of ``LONG`` and ``SHORT`` iterations through ``train_run`` on the same file (no
validation inside the timed span), so start-up and the final writes cancel. Beside it, the
same model's bare step (``benchmarks.suite.contender_step``: draw, forward, backward, Adam)
and, for the published architecture, the nflows reference's step, interleaved.

    python -m benchmarks.loop [--trajectories 20000] [--threads 1] [--json FILE]

Architectures: ``published`` (the paper's LSTM(4), embedding 4, MADE 4 with nflows' two
residual blocks, the published inputs: what ``benchmarks.suite`` calls
flowbelief-published), ``published-gru`` and ``published-rnn`` (the same with its GRU and
RNN), and ``default`` (flowbelief's defaults: LSTM(16), embedding 16, MADE 16, derived
inputs; the presets' sizes). Batch 2,048.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.reference import ReferenceModel
from benchmarks.suite import BATCH, contender_step, reference_step, standardized_windows
from flowbelief.config import RunConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.inputs import InputConfig
from flowbelief.runs.estimator import build_model
from flowbelief.runs.pipeline import train_run, training_data
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

SHORT, LONG = 20, 620
PUBLISHED = {"flow": {"hidden": [4], "residual_blocks": 2},
             "inputs": InputConfig.published().to_dict()}
ARCHITECTURES = {  # name: (the model's settings, the nflows reference's kind or None)
    "published": ({"conditioner": {"kind": "lstm", "hidden": 4, "embedding": 4}, **PUBLISHED},
                  "lstm"),
    "published-gru": ({"conditioner": {"kind": "gru", "hidden": 4, "embedding": 4},
                       **PUBLISHED}, "gru"),
    "published-rnn": ({"conditioner": {"kind": "rnn", "hidden": 4, "embedding": 4},
                       **PUBLISHED}, "rnn"),
    "default": ({"conditioner": {"kind": "lstm"}}, None),
}


def run_config(path: Path, architecture: str, iterations: int) -> RunConfig:
    """A history run of ``architecture`` on ``path`` with no validation while it trains."""
    return RunConfig.from_dict({
        "data": {"path": str(path)}, "task": {"kind": "history"},
        "model": ARCHITECTURES[architecture][0],
        "train": {"iterations": iterations, "batch_size": BATCH, "seed": 0,
                  "eval_every": 10**6, "log_every": 10**6, "val_size": 100}})


def loop_ms(path: Path, architecture: str, runs: Path,
            iterations: tuple[int, int] = (SHORT, LONG)) -> float:
    """Milliseconds per ``fit`` iteration: the difference of a long and a short run (of
    ``iterations``) over the difference of their iterations."""
    seconds = {}
    short, long = iterations
    for iterations in (short, long):
        start = time.perf_counter()
        train_run(run_config(path, architecture, iterations), runs / f"{architecture}-"
                  f"{iterations}", progress=False, force=True)
        seconds[iterations] = time.perf_counter() - start
    return (seconds[long] - seconds[short]) / (long - short) * 1e3


def step_ms(path: Path, architecture: str, repeats: int) -> dict[str, float]:
    """Median milliseconds of the bare step of the same model on the same pairs (and of
    the nflows reference's, for the published architecture), interleaved."""
    data = training_data(run_config(path, architecture, LONG))
    torch.manual_seed(0)
    model = build_model(data.config.model, data.train, data.standardizer, data.vehicle,
                        dataset=data.trajectories)
    fns = {"step": contender_step(model, data.train)}
    reference = ARCHITECTURES[architecture][1]
    if reference is not None:
        fns["nflows"] = reference_step(ReferenceModel(reference),
                                       standardized_windows(model, data.train))
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) * 1e3 for name, t in times.items()}


def run(trajectories: int, threads: int, repeats: int,
        iterations: tuple[int, int] = (SHORT, LONG)) -> dict:
    """Loop and step times of each architecture, on one simulated bimodal file."""
    torch.set_num_threads(threads)
    results: dict = {"threads": threads, "batch": BATCH, "trajectories": trajectories,
                     "iterations": list(iterations)}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bimodal.h5"
        datasets.save(simulate(VehicleConfig.bimodal(), trajectories, seed=0), path)
        for architecture in ARCHITECTURES:
            print(f"[{architecture}] loop and step ...", file=sys.stderr, flush=True)
            row = {"loop_ms": loop_ms(path, architecture, Path(tmp) / "runs", iterations),
                   **{f"{k}_ms": v for k, v in step_ms(path, architecture, repeats).items()}}
            row["loop_over_step"] = row["loop_ms"] / row["step_ms"]
            if "nflows_ms" in row:
                row["nflows_over_loop"] = row["nflows_ms"] / row["loop_ms"]
            row["40000_iterations_min"] = row["loop_ms"] * 40_000 / 60e3
            results[architecture] = row
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    results = run(args.trajectories, args.threads, args.repeats)
    for architecture in ARCHITECTURES:
        row = results[architecture]
        line = (f"{architecture}: train loop {row['loop_ms']:.2f} ms/iteration, step alone "
                f"{row['step_ms']:.2f} ms ({row['loop_over_step']:.2f}x)")
        if "nflows_ms" in row:
            line += (f", nflows reference step {row['nflows_ms']:.2f} ms "
                     f"({row['nflows_over_loop']:.2f}x the loop's speed)")
        print(line + f"; 40,000 iterations: {row['40000_iterations_min']:.1f} min")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
