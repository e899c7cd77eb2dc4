"""Every estimator on each shipped system: the flow over the full state, the particle
filter (the yardstick), the UKF and the EKF, scored on the same held-out pairs.

    python -m benchmarks.systems [--systems pendulum,bearing-only,linear-gaussian]
        [--trajectories 1000] [--iterations 1500] [--particles 4096] [--seeds 0]
        [--out benchmarks/results/systems]

Writes ``OUT/SYSTEM.json`` per system as it finishes (a finished system is skipped on a
rerun: resumable) and ``OUT/systems.md``. The particle filter's Monte-Carlo error is
measured by rerunning it with other seeds (``--pf-seeds``) on the same pairs. Run nothing
else meanwhile.
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

from benchmarks.records import command, machine
from flowbelief.config import RunConfig
from flowbelief.experiments.systems import compare, comparison_table
from flowbelief.files import read_json, write_json
from flowbelief.runs.pipeline import evaluate_run, train_run


def _pf_seeds(out: Path, seeds: list[int], particles: int) -> list[float]:
    """The PF's mean log-likelihood with other seeds, on the same pairs (its MC error)."""
    values = []
    table = tomllib.loads((out / "pf" / "config.toml").read_text())
    for seed in seeds:
        table["model"] = {"kind": "pf", "options": {"particles": particles, "seed": seed}}
        run = out / f"pf-seed{seed}"
        if not (run / "evaluation.json").exists():
            train_run(RunConfig.from_dict(table), run, progress=False, force=True)
            evaluate_run(run, coverage_contexts=10)
        values.append(read_json(run / "evaluation.json")["log_likelihood"])
    return values


ORDER = ("linear-gaussian", "pendulum", "bearing-only")


def _ll(result: dict) -> str:
    value, se = result["log_likelihood"], result["se"]
    if abs(value) >= 1e4:
        return f"{value:.2g}"
    return f"{value:.3f} ± {se:.3f}" if se is not None and abs(value) < 100 else f"{value:.0f}"


def summarize(path: Path) -> str:
    """The docs' table from the records in the folder ``path``."""
    lines = ["| system | flow | pf (seeds 0 / 1 / 2) | ukf | ekf | flow - pf | "
             "coverage 0.68 / 0.95: flow, pf |", "|---|---|---|---|---|---|---|"]
    for name in ORDER:
        record = read_json(Path(path) / f"{name}.json")
        r = record["results"]
        pf = [r["pf"]["log_likelihood"], *record["pf_other_seeds"]]
        pfs = " / ".join(f"{v:.3f}" if abs(v) < 100 else f"{v:,.0f}" for v in pf)
        flow = r["flow"]
        gap = (f"{flow['minus_pf']:+.3f} ± {flow['minus_pf_se']:.3f}"
               if abs(r["pf"]["log_likelihood"]) < 100 else "(the pf fails)")
        cover = ", ".join(" / ".join(f"{r[k]['coverage'][c]:.3f}" for c in ("0.68", "0.95"))
                          for k in ("flow", "pf"))
        lines.append(f"| {name} | {_ll(flow)} | {pfs} | {_ll(r['ukf'])} | {_ll(r['ekf'])} | "
                     f"{gap} | {cover} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--summarize", type=Path, default=None,
                        help="print the docs' table from the records in this folder")
    parser.add_argument("--systems", default="pendulum,bearing-only,linear-gaussian")
    parser.add_argument("--trajectories", type=int, default=1000)
    parser.add_argument("--iterations", type=int, default=1500)
    parser.add_argument("--particles", type=int, default=4096)
    parser.add_argument("--pf-seeds", default="1,2")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/systems"))
    parser.add_argument("--work", type=Path, default=Path("/tmp/flowbelief-systems"))
    args = parser.parse_args()
    if args.summarize is not None:
        print(summarize(args.summarize))
        return
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.systems.split(","):
        target = args.out / f"{name}.json"
        if target.exists():
            print(f"{name}: done before ({target})")
            continue
        start = time.perf_counter()
        results = compare(name, args.work / name, trajectories=args.trajectories,
                          iterations=args.iterations, particles=args.particles, reuse=True)
        seeds = [int(s) for s in args.pf_seeds.split(",") if s]
        others = _pf_seeds(args.work / name, seeds, args.particles)
        record = {"system": name, "trajectories": args.trajectories,
                  "iterations": args.iterations, "particles": args.particles,
                  "results": results, "pf_other_seeds": others,
                  "seconds": round(time.perf_counter() - start, 1),
                  "machine": machine(),
                  "command": command("benchmarks.systems", args, ("summarize",))}
        write_json(record, target)
        print("\n".join([name, *comparison_table(results),
                         f"pf with seeds {seeds}: {others}"]))


if __name__ == "__main__":
    main()
