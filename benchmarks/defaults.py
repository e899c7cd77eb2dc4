"""The default recipe against the paper's, at the default budget (3,000 iterations).

For each history variant (``history``: next kept point; ``known``: target time known;
``filter``: the current position) and seed, trains through the CLI

* ``old``: the former defaults, the paper's sizes and optimizer (LSTM(4) with a 4-value
  embedding, MADEs of 4 hidden units, Adam 1e-3 at a constant rate);
* ``new``: today's defaults (LSTM(16), embedding 16, MADEs of 16, Adam 3e-3 with a cosine
  decay);
* ``gap`` (history only): today's defaults as a ``gap-flow``;

all with the derived inputs, batch 2,048 and 3,000 iterations, and scores each against its
task's particle filter on the same 20,000 held-out pairs (``evaluate_run(max_pairs=20000,
subset_seed=0, against=PF)``; the particle filter is scored once per task and reused).

    python -m benchmarks.defaults --data b100k.h5 --pf history=runs/history-pf \\
        --pf known=runs/known-pf --pf filter=runs/filter-pf --out runs/defaults
    python -m benchmarks.defaults --summarize benchmarks/results/defaults.json

Runs whose scores exist are skipped (resumable); ``--collect FILE`` writes every score to one
JSON file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
from pathlib import Path

import numpy as np

from benchmarks.ablation import PAPER_OPTIMIZER, PAPER_SIZES

TASKS = {"history": ["--task", "history"], "known": ["--task", "history", "--known-time"],
         "filter": ["--task", "filter"]}
RECIPES = {  # name: (description, flags)
    "old": ("the paper's sizes and optimizer (LSTM(4), MADE 4, Adam 1e-3 constant)",
            [*PAPER_SIZES, *PAPER_OPTIMIZER]),
    "new": ("the defaults (LSTM(16), MADE 16, Adam 3e-3 cosine)", []),
    "gap": ("the defaults as a gap-flow", ["--model", "gap-flow"]),
}


def runs(seeds: tuple[int, ...]) -> list[tuple[str, str, int]]:
    """Every (task, recipe, seed) of the comparison."""
    return [(task, recipe, seed) for seed in seeds for task in TASKS for recipe in RECIPES
            if recipe != "gap" or task == "history"]


def run(data: Path, pfs: dict[str, Path], out: Path, seeds: tuple[int, ...],
        iterations: int = 3000, pairs: int = 20_000) -> None:
    """Train and score every run that has no scores yet."""
    from flowbelief.evaluation.scores import as_scores
    from flowbelief.runs.pipeline import evaluate_run

    out.mkdir(parents=True, exist_ok=True)
    for task, recipe, seed in runs(seeds):
        name = out / f"{task}-{recipe}-s{seed}"
        scores = name.with_suffix(".json")
        if scores.exists():
            continue
        if not (name / "metrics.json").exists():
            subprocess.run(["flowbelief", "train", "--data", str(data), *TASKS[task],
                            *RECIPES[recipe][1], "--iterations", str(iterations), "--seed",
                            str(seed), "--force", "-q", "--out", str(name)], check=True)
        result = as_scores(evaluate_run(name, max_pairs=pairs, subset_seed=0,
                                        coverage_contexts=500, against=pfs[task], write=False))
        result = dataclasses.replace(result, train_time_s=json.loads(
            (name / "metrics.json").read_text())["train_time_s"])
        tmp = scores.with_suffix(".tmp")
        tmp.write_text(json.dumps(result.to_dict(), indent=1, default=float))
        tmp.replace(scores)


def collect(out: Path, target: Path) -> None:
    """``{task: {recipe: [{seed, gap, gap_se, n, coverage, log_likelihood_std,
    train_time_s}]}}`` from the score files in ``out``."""
    from flowbelief.evaluation.scores import Scores  # imports torch: not for --summarize

    table: dict = {}
    for path in sorted(out.glob("*-s[0-9]*.json")):
        task, recipe, seed = path.stem.rsplit("-", 2)
        result = Scores.from_dict(json.loads(path.read_text()))
        table.setdefault(task, {}).setdefault(recipe, []).append({
            "seed": int(seed[1:]), "gap": result.against.difference.mean,
            "gap_se": result.against.difference.se, "n": result.against.n,
            "coverage": result.coverage.to_dict(),
            "log_likelihood_std": result.log_likelihood_std.mean,
            "train_time_s": result.train_time_s})
    target.write_text(json.dumps(table, indent=1) + "\n")


def summarize(path: Path) -> str:
    """A Markdown table: each task's gap per recipe (mean ± std over seeds) and the gain of
    the defaults over the paper's recipe, paired by seed."""
    table = json.loads(Path(path).read_text())
    lines = ["| task | recipe | seeds | gap to the particle filter (nats) | gain over the "
             "paper's recipe (paired by seed) |", "|---|---|---|---|---|"]
    for task, recipes in table.items():
        old = {r["seed"]: r["gap"] for r in recipes.get("old", [])}
        for recipe in [name for name in RECIPES if name in recipes]:
            rows = recipes[recipe]
            gaps = np.array([r["gap"] for r in rows])
            spread = f" ± {gaps.std(ddof=1):.3f}" if len(gaps) > 1 else ""
            gains = np.array([r["gap"] - old[r["seed"]] for r in rows if r["seed"] in old])
            gain = "" if recipe == "old" or not gains.size else \
                f"{gains.mean():+.3f}" + (f" ± {gains.std(ddof=1):.3f}" if gains.size > 1 else "")
            lines.append(f"| {task} | {RECIPES[recipe][0]} | {len(rows)} | "
                         f"{gaps.mean():.3f}{spread} | {gain} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path)
    p.add_argument("--pf", action="append", default=[], metavar="TASK=RUN",
                   help="each task's particle-filter run")
    p.add_argument("--out", type=Path, default=Path("runs/defaults"))
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--collect", type=Path, metavar="FILE")
    p.add_argument("--summarize", type=Path, metavar="FILE")
    args = p.parse_args()
    if args.summarize:
        print(summarize(args.summarize))
        return
    if args.collect:
        collect(args.out, args.collect)
        return
    pfs = dict(item.split("=", 1) for item in args.pf)
    missing = set(TASKS) - set(pfs)
    if args.data is None or missing:
        p.error(f"--data and --pf for {', '.join(sorted(missing)) or 'every task'} are needed")
    run(args.data, {k: Path(v) for k, v in pfs.items()}, args.out,
        tuple(int(s) for s in args.seeds.split(",")))


if __name__ == "__main__":
    main()
