"""Localization in a known map: which conditioner reads a laser scan best (the step-encoder
ablation of the localization issue), scored on the same held-out pairs.

    python -m benchmarks.localization [--map corridor] [--trajectories 2000] [--horizon 8]
        [--iterations 3000] [--variants lstm16,lstm16-mlp32,lstm32,localization-best]
        [--out benchmarks/results/localization]

Each variant (a conditioner of ``VARIANTS`` at ``--iterations``, or a preset by its name,
trained as the preset says) is a flow over the full pose (x, y, heading) on the filter
task, trained on the same simulated data and scored on its test split, paired against the
first variant.
Writes ``OUT/MAP-VARIANT.json`` as each finishes (a finished one is skipped on a rerun:
resumable) and prints the table. Run nothing else meanwhile: the training times are part of
the record.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarks.records import command, machine
from flowbelief.config import RunConfig
from flowbelief.files import read_json, write_json
from flowbelief.presets import preset
from flowbelief.runs.pipeline import evaluate_run, train_run
from flowbelief.systems.simulate import simulate_system

VARIANTS = {  # the conditioner of each variant
    "lstm16": {"kind": "lstm", "hidden": 16},
    "lstm16-mlp32": {"kind": "lstm", "hidden": 16, "step_encoder": "mlp", "step_width": 32},
    "lstm32": {"kind": "lstm", "hidden": 32},
    "lstm32-mlp64": {"kind": "lstm", "hidden": 32, "step_encoder": "mlp", "step_width": 64},
    "lstm16-ring32": {"kind": "lstm", "hidden": 16, "step_encoder": "ring", "step_width": 32,
                      "ring_size": 36},
}


def _table(data: Path, name: str, iterations: int) -> dict:
    """The run table of a variant: a conditioner of ``VARIANTS`` at the ablation's training,
    or a preset (``localization-best``) as it is."""
    if name in VARIANTS:
        return {"data": {"path": str(data)},
                "task": {"kind": "filter", "target": ["x", "y", "heading"]},
                "model": {"kind": "flow", "conditioner": VARIANTS[name]},
                "train": {"iterations": iterations, "batch_size": 256, "seed": 0}}
    table = preset(name)
    return {**table, "data": {"path": str(data)},
            "task": {**table["task"], "target": ["x", "y", "heading"]}}


def _run(table: dict, run: Path, against: Path | None) -> dict:
    """Train (unless scored before) and score one variant."""
    if not (run / "evaluation.json").exists():
        train_run(RunConfig.from_dict(table), run, progress=False, force=True)
        evaluate_run(run, against=against, coverage_contexts=2000)
    return read_json(run / "evaluation.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="corridor")
    parser.add_argument("--trajectories", type=int, default=2000)
    parser.add_argument("--horizon", type=float, default=8.0)
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--variants", default="lstm16,lstm16-mlp32,lstm32")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/localization"))
    parser.add_argument("--work", type=Path, default=Path("/tmp/flowbelief-localization"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work / args.map
    work.mkdir(parents=True, exist_ok=True)
    data = work / "data.h5"
    if not data.exists():
        simulate_system("localization", args.trajectories, data, parameters={"map": args.map},
                        every=1, horizon=args.horizon)
    names = args.variants.split(",")
    first = work / names[0]
    for name in names:
        target = args.out / f"{args.map}-{name}.json"
        if target.exists():
            print(f"{name}: done before ({target})")
            continue
        start = time.perf_counter()
        table = _table(data, name, args.iterations)
        scores = _run(table, work / name, None if name == names[0] else first)
        summary = read_json(work / name / "metrics.json")
        record = {"map": args.map, "variant": name, "model": table["model"],
                  "train": table["train"],
                  "trajectories": args.trajectories, "horizon": args.horizon,
                  "iterations": args.iterations, "log_likelihood": scores["log_likelihood"],
                  "se": scores.get("log_likelihood_se"), "coverage": scores.get("coverage"),
                  "against_first": scores.get("against"), "pairs": scores.get("n"),
                  "train_time_s": summary.get("train_time_s"),
                  "best_iteration": summary.get("best_iteration"),
                  "seconds": round(time.perf_counter() - start, 1),
                  "machine": machine(),
                  "command": command("benchmarks.localization", args)}
        write_json(record, target)
        against = record["against_first"] or {}
        gap = (f"{against['difference']:+.3f} +- {against['difference_se']:.3f} vs {names[0]}"
               if against else "")
        cover = " / ".join(f"{v:.3f}" for v in (record["coverage"] or {}).values())
        print(f"{name:<14} {record['log_likelihood']:.3f} +- {record['se']:.3f}  {gap}  "
              f"coverage {cover}  train {record['train_time_s']} s", flush=True)


if __name__ == "__main__":
    main()
