"""The benchmark suite: flowbelief against the published architecture rebuilt with nflows.

    pip install -e .[bench]
    python -m benchmarks [--quick] [--out results/benchmarks] [--skip quality,memory]

Prints a table (reference time, flowbelief time, ratio) and writes ``OUT/benchmarks.json``
and ``OUT/profile.txt`` (where one training iteration spends its time). Runs on 2 threads
(``torch.set_num_threads(2)``), the streaming latency on one. Run nothing else meanwhile.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

from benchmarks import data as data_benchmark
from benchmarks import loop, suite, tracks
from benchmarks.records import machine

SECTIONS = ("train", "loop", "inference", "evaluation", "streaming", "data", "quality",
            "memory")


def _row(label: str, result: dict, suffix: str = "") -> list[str]:
    """Reference time, then each contender's time and ratio (``suffix``: e.g. "-compiled")."""
    ref = result["published"]
    cells = [label, f"{ref:.2f}"]
    for name in suite.CONTENDERS:
        ours = result[name + suffix]
        cells += [f"{ours:.2f}", f"{ref / ours:.2f}x"]
    return cells


def _table(rows: list[list[str]]) -> str:
    header = ["", "nflows, published (ms)", "flowbelief, same arch. (ms)", "ratio",
              "flowbelief default (ms)", "ratio"]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True))
             for r in [header, *rows]]
    return "\n".join(lines)


def peak_memory(trajectories: int, iterations: int) -> dict:
    """Peak RSS of a fresh process that simulates, builds the history task and trains."""
    code = f"""
import resource, time, torch
torch.set_num_threads(2)
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate
from flowbelief.data.tasks import TaskConfig, build_task
from benchmarks.suite import contender, contender_step
ds = simulate(VehicleConfig.bimodal(), {trajectories}, seed=0)
task = build_task(ds, TaskConfig(kind="history"))
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
model = contender("lstm", task.features.shape[-1], task.fit_standardizer(ds))
step = contender_step(model, task)
start = time.perf_counter()
for _ in range({iterations}):
    step()
elapsed = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(before / 1024, peak / 1024, len(task), elapsed / {iterations} * 1e3)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    return {"trajectories": trajectories, "pairs": int(out[2]),
            "peak_rss_mib_before_training": float(out[0]), "peak_rss_mib": float(out[1]),
            "iteration_ms": float(out[3]), "iterations": iterations}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    parser.add_argument("--out", type=Path, default=Path("results/benchmarks"))
    parser.add_argument("--skip", default="", help=f"comma-separated sections of {SECTIONS}")
    parser.add_argument("--kinds", default=",".join(suite.KINDS))
    args = parser.parse_args()
    skip = {s for s in args.skip.split(",") if s}
    unknown = skip - set(SECTIONS)
    if unknown:
        parser.error(f"unknown sections {sorted(unknown)}; choose from {SECTIONS}")
    kinds = [k for k in args.kinds.split(",") if k]
    bad = set(kinds) - set(suite.KINDS)
    if bad:
        parser.error(f"unknown kinds {sorted(bad)}; choose from {suite.KINDS}")
    torch.set_num_threads(2)
    quick = args.quick
    trajectories = 2_000 if quick else 100_000
    repeats = 3 if quick else 15
    results: dict = {"machine": machine(), "quick": quick}
    rows, profile = [], ""
    problems = {}
    for kind in kinds:
        print(f"[{kind}] preparing data ...", file=sys.stderr, flush=True)
        problems[kind] = suite.make_problem(kind, trajectories // (10 if kind == "identity"
                                                                 else 1))
    if "train" not in skip:
        results["train_iteration"] = {}
        for kind, (problem, model) in problems.items():
            print(f"[{kind}] training iterations ...", file=sys.stderr, flush=True)
            n = max(2, repeats // 3) if kind.startswith("transformer") else repeats
            result = suite.train_iteration(problem, suite.contenders(problem, model), n)
            results["train_iteration"][kind] = result
            rows.append(_row(f"train iteration, {kind}", result))
            if kind.startswith("transformer"):
                results.setdefault("bfloat16_iteration", {})[kind] = \
                    suite.bfloat16_iteration(problem, model, n)
        for kind, iterations in (("lstm", 5), ("transformer-encdec", 2)):
            if kind in problems:
                problem, model = problems[kind]
                profile += (f"One flowbelief training iteration ({kind}, batch 2048), "
                            f"{iterations} iterations:\n\n"
                            + suite.profile_iteration(problem, model, iterations=iterations)
                            + "\n\n")
    if "loop" not in skip:
        print("[lstm] the train loop end to end ...", file=sys.stderr, flush=True)
        results["loop"] = loop.run(2_000 if quick else 20_000, threads=1,
                                   repeats=5 if quick else 100,
                                   iterations=(5, 65) if quick else (loop.SHORT, loop.LONG))
    for kind in ("lstm", "transformer-encdec"):
        if kind not in problems:
            continue
        problem, model = problems[kind]
        if "inference" not in skip:
            print(f"[{kind}] grid and samples ...", file=sys.stderr, flush=True)
            out = suite.grid_and_samples(problem, suite.contenders(problem, model), repeats)
            results.setdefault("inference", {})[kind] = out
            rows.append(_row(f"log_prob 200x200 grid, {kind}", out["grid_log_prob_40000"]))
            rows.append(_row(f"1,000 samples, {kind}", out["samples_1000"]))
        if "evaluation" not in skip:
            print(f"[{kind}] evaluation ...", file=sys.stderr, flush=True)
            out = suite.evaluation(problem, suite.contenders(problem, model),
                                   10_000 if quick else 100_000)
            results.setdefault("evaluation", {})[kind] = out
            rows.append(_row(f"evaluate {out['windows']:,} windows, {kind}", out))
    if "streaming" not in skip:
        for kind in ("rnn", "gru", "lstm"):
            if kind in problems:
                print(f"[{kind}] streaming ...", file=sys.stderr, flush=True)
                problem, model = problems[kind]
                out = suite.streaming(problem, suite.contenders(problem, model),
                                      updates=50 if quick else 300, compiled=not quick)
                results.setdefault("streaming", {})[kind] = out
                rows.append(_row(f"streaming update (1 thread), {kind}", out))
                if "flowbelief-compiled" in out:
                    rows.append(_row(f"the same, compiled, {kind}", out, "-compiled"))
        print("[lstm] many tracks ...", file=sys.stderr, flush=True)
        results["tracks"] = tracks.run(tracks=100 if quick else 1000,
                                       repeats=3 if quick else 30)
    if "data" not in skip:
        print("[data] simulate and build ...", file=sys.stderr, flush=True)
        results["data"] = data_benchmark.run(trajectories)
    if "quality" not in skip:
        results["quality"] = {}
        for kind in ("rnn", "gru", "lstm"):
            if kind in kinds:
                print(f"[{kind}] quality ...", file=sys.stderr, flush=True)
                results["quality"][kind] = suite.quality(
                    kind, 2_000 if quick else 20_000, 20 if quick else 300, 2 if quick else 3)
    if "memory" not in skip:
        print("[memory] peak RSS of training ...", file=sys.stderr, flush=True)
        results["memory"] = peak_memory(trajectories, 5 if quick else 50)

    args.out.mkdir(parents=True, exist_ok=True)
    report = [f"machine: {results['machine']}", "", _table(rows)]
    for kind, out in results.get("bfloat16_iteration", {}).items():
        report += ["", f"train iteration, {kind} (published architecture): float32 "
                   f"{out['float32']:.1f} ms, conditioner.precision = bfloat16 "
                   f"{out['bfloat16']:.1f} ms ({out['published'] / out['bfloat16']:.2f}x the "
                   f"reference's {out['published']:.1f} ms)"]
    if "loop" in results:
        report += ["", "flowbelief train, per iteration (1 thread, batch 2,048, "
                   f"{results['loop']['trajectories']:,} trajectories):"]
        for architecture in loop.ARCHITECTURES:
            row = results["loop"][architecture]
            line = (f"  {architecture}: the loop {row['loop_ms']:.2f} ms, the step alone "
                    f"{row['step_ms']:.2f} ms ({row['loop_over_step']:.2f}x)")
            if "nflows_ms" in row:
                line += (f", the nflows reference's step {row['nflows_ms']:.2f} ms "
                         f"({row['nflows_over_loop']:.2f}x slower than the loop)")
            report.append(line + f"; 40,000 iterations {row['40000_iterations_min']:.1f} min")
    if "data" in results:
        d = results["data"]
        report += ["", f"data: simulate {d['trajectories']:,} trajectories {d['simulate_s']:.2f} s,"
                   f" write {d['write_s']:.2f} s, history task ({d['pairs']:,} pairs) "
                   f"{d['history_task_s']:.2f} s, one batch of 2048 {d['batch_2048_ms']:.2f} ms"]
    for kind, out in results.get("streaming", {}).items():
        seconds = [f"{out[f'{name}-compile_s']:.0f} s ({name})" for name in suite.CONTENDERS
                   if f"{name}-compile_s" in out]
        if seconds:
            report.append(f"compiled filters, {kind}: compiling took " + ", ".join(seconds))
    if "tracks" in results:
        t = results["tracks"]
        n = t["tracks"]
        report += ["", f"streaming, {n} tracks (LSTM, 1 thread): one call "
                   f"{t[f'{n} tracks, one call']['median_ms']:.2f} ms "
                   f"({t[f'{n} tracks, one call']['tracks_per_s']:,.0f} tracks/s), {n} "
                   f"separate filters {t[f'{n} separate filters']['median_ms']:.1f} ms "
                   f"({t['speed-up of one call']:.0f}x); one track's update "
                   f"{t['one track, update']['median_ms']:.2f} ms"]
    if "quality" in results:
        report += ["", "held-out log-likelihood (standardized), same iterations and seeds:"]
        for kind, q in results["quality"].items():
            report.append(f"  {kind}: " + ", ".join(
                f"{name} {v['mean']:.3f} ± {v['std']:.3f}" for name, v in q.items()))
    if "memory" in results:
        m = results["memory"]
        report += ["", f"peak memory, training the LSTM on {m['trajectories']:,} trajectories "
                   f"({m['pairs']:,} pairs): {m['peak_rss_mib']:.0f} MiB "
                   f"({m['peak_rss_mib_before_training']:.0f} MiB before training)"]
    text = "\n".join(report)
    print(text)
    (args.out / "benchmarks.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out / "report.txt").write_text(text + "\n")
    if profile:
        (args.out / "profile.txt").write_text(profile)
    print(f"\nwrote {args.out / 'benchmarks.json'}", file=sys.stderr)


if __name__ == "__main__":
    main()
