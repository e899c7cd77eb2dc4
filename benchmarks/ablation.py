"""What bought what: from the paper's LSTM recipe to the history-best preset, one change at a
time, 3 seeds each, every run scored against the particle filter on the same held-out pairs.

Each step is the previous one plus one change (through the command line, so the runs are
ordinary run directories):

0. ``paper``: the paper's LSTM flow (published inputs, LSTM(4), MAF K = 10 with the
   published MADE, ``flow.residual_blocks = 2``), Adam 1e-3 constant, 10,000 iterations of
   2,048 pairs;
1. ``inputs``: + the derived inputs (step deltas, target relative to the last observation,
   relative time: ``--inputs derived``);
2. ``lr``: + Adam 3e-3 with a cosine decay;
3. ``size``: + the preset's sizes (LSTM(16), zuko's MADE with 16 hidden units);
4. ``iterations``: + 40,000 iterations (the ``known-time-best`` recipe's training, on the
   history task: the old ``history-best``, ``model.kind = "flow"``);
5. ``gap-flow``: + the flow at the known target time mixed over the fitted gap law
   (``history-best``; from the ``known-time-best`` runs, ``benchmarks.gap_mixture``).

    python -m benchmarks.ablation --data b100k.h5 --pf runs/history-pf --out runs/ablation
    python -m benchmarks.ablation --summarize benchmarks/results/ablation.json

Runs whose scores exist are skipped (resumable); ``--collect FILE`` writes every step's
scores to one JSON file: ``OUT/STEP-sSEED.json`` (``evaluate --against --json``) with the
run directory ``OUT/STEP-sSEED`` beside it, for the steps above and for ``iterations``
(runs of the former ``history-best`` placed there), and ``--extra gap-flow=FILE.json``
(``benchmarks.gap_mixture``'s output).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SEEDS = (0, 1, 2)
# the paper's sizes and optimizer as train flags (flowbelief's defaults are 16 / 16 / 16 and
# Adam 3e-3 cosine); benchmarks.defaults and benchmarks.pedestrians use them too
PAPER_SIZES = ["--set", "model.conditioner.hidden=4", "--set", "model.conditioner.embedding=4",
               "--set", "model.flow.hidden=[4]"]
PAPER_OPTIMIZER = ["--lr", "1e-3", "--schedule", "constant"]
PAPER = ["--task", "history", "--conditioner", "lstm", "--inputs", "published", *PAPER_SIZES,
         "--set", "model.flow.residual_blocks=2", *PAPER_OPTIMIZER, "--iterations", "10000"]
LR = ["--lr", "3e-3", "--set", "train.schedule=cosine"]
SIZE = ["--set", "model.conditioner.hidden=16", "--set", "model.conditioner.embedding=16",
        "--set", "model.flow.hidden=[16]", "--set", "model.flow.residual_blocks=0"]
STEPS = {  # name: (description, flags over PAPER)
    "paper": ("the paper's LSTM recipe (published inputs and MADE, lr 1e-3, 10,000 it.)", []),
    "inputs": ("+ derived inputs", ["--inputs", "derived"]),
    "lr": ("+ Adam 3e-3, cosine decay", ["--inputs", "derived", *LR]),
    "size": ("+ LSTM(16), MADE with 16 hidden units", ["--inputs", "derived", *LR, *SIZE]),
}
LATER = {
    "iterations": "+ 40,000 iterations (the direct flow: the former history-best)",
    "gap-flow": "+ the known-time flow mixed over the fitted gap law (history-best)",
}


def run(data: Path, pf: Path, out: Path) -> None:
    """Train and score every step and seed that has no scores yet."""
    for seed in SEEDS:
        for step, (_, flags) in STEPS.items():
            name = out / f"{step}-s{seed}"
            scores = name.with_suffix(".json")
            if scores.exists():
                continue
            if (name / "checkpoint.pt").exists():
                train = ["flowbelief", "train", "--resume", "--out", str(name)]
            else:
                train = ["flowbelief", "train", "--data", str(data), *PAPER, *flags,
                         "--seed", str(seed), "--out", str(name)]
            subprocess.run(train, check=True)
            result = subprocess.run(["flowbelief", "evaluate", str(name), "--against", str(pf),
                                     "--json"], check=True, capture_output=True, text=True)
            scores.write_text(result.stdout)


def collect(out: Path, extra: list[str], target: Path) -> None:
    """One JSON file of every step's per-seed scores: ``{step: [{seed, gap, gap_se,
    log_likelihood_std, coverage, train_time_s}]}``."""
    from flowbelief.evaluation.scores import Scores  # imports torch: not for --summarize

    table: dict[str, list[dict]] = {}
    for step in [*STEPS, *LATER]:
        for seed in SEEDS:
            path = out / f"{step}-s{seed}.json"
            if not path.exists():
                continue
            r = Scores.from_dict(json.loads(path.read_text()))
            metrics = json.loads((out / f"{step}-s{seed}" / "metrics.json").read_text())
            table.setdefault(step, []).append({
                "seed": seed, "gap": r.against.difference.mean,
                "gap_se": r.against.difference.se, "pairs": r.n,
                "log_likelihood_std": r.log_likelihood_std.mean,
                "coverage": r.coverage.to_dict(),
                "train_time_s": metrics.get("train_time_s")})
    for item in extra:  # benchmarks.gap_mixture's output
        step, _, path = item.partition("=")
        mixed = json.loads(Path(path).read_text())
        table[step] = [{
            "seed": r["seed"], "gap": r["gap_to_pf"], "gap_se": r["gap_to_pf_se"],
            "pairs": mixed["pairs"], "log_likelihood_std": r["log_likelihood_std"],
            "coverage": r["coverage"],
            "train_time_s": json.loads((Path(run) / "metrics.json").read_text()).get(
                "train_time_s") if (Path(run) / "metrics.json").exists() else None}
            for run, r in mixed["runs"].items()]
    target.write_text(json.dumps(table, indent=1) + "\n")


def summarize(path: Path) -> str:
    """The ablation table (markdown): each step's gap to the particle filter over the seeds
    and its gain over the step before (paired by seed), mean ± std."""
    table = json.loads(path.read_text())
    out = ["| step | change | seeds | gap to the particle filter (nats, mean ± std) | gain over "
           "the step before (nats, mean ± std over seeds) | coverage at 0.68 | training, one "
           "thread (min) |", "|---|---|---|---|---|---|---|"]
    names = {**{k: v[0] for k, v in STEPS.items()}, **LATER}
    before = None
    for number, step in enumerate(names):
        rows = sorted(table.get(step, []), key=lambda r: r["seed"])
        if not rows:
            continue
        gaps = np.array([r["gap"] for r in rows])
        gain = "n/a"
        if before is not None:
            prior = {r["seed"]: r["gap"] for r in before}
            paired = np.array([r["gap"] - prior[r["seed"]] for r in rows if r["seed"] in prior])
            if paired.size:
                gain = f"{paired.mean():+.3f} ± {paired.std(ddof=1) if paired.size > 1 else 0:.3f}"
        minutes = [r["train_time_s"] / 60 for r in rows if r.get("train_time_s")]
        cover = [r["coverage"]["0.68"] for r in rows]
        out.append(f"| {number} | {names[step]} | {len(rows)} | {gaps.mean():+.3f} ± "
                   f"{gaps.std(ddof=1) if len(gaps) > 1 else 0:.3f} | {gain} | "
                   f"{min(cover):.3f}-{max(cover):.3f} | "
                   + (f"{min(minutes):.1f}-{max(minutes):.1f}" if minutes else "n/a") + " |")
        before = rows
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path)
    p.add_argument("--pf", type=Path, help="a particle-filter run of the history task")
    p.add_argument("--out", type=Path, help="where the run directories go")
    p.add_argument("--collect", type=Path, help="write every step's scores to this JSON file")
    p.add_argument("--extra", action="append", default=[],
                   help="STEP=FILE.json: per-seed scores of a later step (iterations, gap-flow)")
    p.add_argument("--summarize", type=Path, help="print the table of a collected file")
    args = p.parse_args()
    if args.summarize:
        print(summarize(args.summarize))
        return
    if args.out is None:
        sys.exit("--out is needed (and --data and --pf to train)")
    if args.data is not None:
        if args.pf is None:
            sys.exit("--pf is needed to score the runs")
        run(args.data, args.pf, args.out)
    if args.collect:
        collect(args.out, args.extra, args.collect)


if __name__ == "__main__":
    main()
