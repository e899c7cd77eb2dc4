"""One system, every estimator: simulate it, train a flow over its full state, build its
particle filter, UKF and EKF, and score all of them on the same held-out pairs against the
particle filter (the Bayes-optimal yardstick at enough particles).

``compare`` is what ``examples/pendulum.py`` and ``examples/bearing_only.py`` run and what
``benchmarks/systems.py`` measures at full size.
"""

from __future__ import annotations

__all__ = ["ESTIMATORS", "compare", "comparison_table", "main"]

import argparse
import time
from pathlib import Path

from flowbelief.config import RunConfig
from flowbelief.files import read_json
from flowbelief.runs.pipeline import evaluate_run, train_run
from flowbelief.systems import make_system
from flowbelief.systems.simulate import simulate_system

ESTIMATORS = ("flow", "pf", "ukf", "ekf")


def _config(data: Path, kind: str, task: dict, iterations: int, seed: int,
            preset: dict | None, particles: int) -> RunConfig:
    if kind == "flow":
        model = dict((preset or {}).get("model", {"kind": "flow",
                                                 "conditioner": {"kind": "gru"}}))
    else:
        model = {"kind": kind, "options": {"particles": particles} if kind == "pf" else {}}
    train = {**(preset or {}).get("train", {}), "iterations": iterations, "seed": seed}
    return RunConfig.from_dict({"data": {"path": str(data)}, "task": task, "model": model,
                                "train": train})


def compare(source: str, out: str | Path, *, parameters: dict | None = None,
            trajectories: int = 2000, iterations: int = 1500, seed: int = 0,
            task: dict | None = None, schedule: dict | None = None, particles: int = 4096,
            estimators: tuple[str, ...] = ESTIMATORS, preset: dict | None = None,
            coverage_contexts: int = 2000, progress: bool = False,
            reuse: bool = False) -> dict:
    """Simulate ``source`` (a system's name or ``PATH.py:CLASS``) and score ``estimators``
    on its held-out test pairs, each against the particle filter (paired, clustered by
    trajectory).

    Args:
        task: the task table (default: the filter task over the full state).
        schedule: the ``Schedule``'s options (default: every 2nd step observed).
        preset: a run table (``model``, ``train``) for the flow.
        reuse: keep the runs in ``out`` already scored (``evaluation.json``): a rerun of
            an interrupted comparison resumes.

    Returns:
        ``{kind: {"log_likelihood", "se", "coverage", "minus_pf", "minus_pf_se",
        "seconds"}}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    system = make_system(source, parameters)
    data = out / "data.h5"
    if not (reuse and data.exists()):
        simulate_system(source, trajectories, data, seed=seed, parameters=parameters,
                        **(schedule or {"every": 2}))
    task = task or {"kind": "filter", "target": list(system.state_names)}
    order = ["pf", *[k for k in estimators if k != "pf"]]
    results: dict = {}
    for kind in order:
        start = time.perf_counter()
        done = out / kind / "evaluation.json"
        if reuse and done.exists():
            scores = read_json(done)
        else:
            config = _config(data, kind, task, iterations, seed, preset, particles)
            train_run(config, out / kind, progress=progress, force=True)
            scores = evaluate_run(out / kind, against=None if kind == "pf" else out / "pf",
                                  coverage_contexts=coverage_contexts)
        against = scores.get("against") or {}
        results[kind] = {"log_likelihood": scores["log_likelihood"],
                         "se": scores.get("log_likelihood_se"),
                         "coverage": scores.get("coverage"),
                         "minus_pf": against.get("difference", 0.0 if kind == "pf" else None),
                         "minus_pf_se": against.get("difference_se"),
                         "pairs": scores.get("n"),
                         "seconds": round(time.perf_counter() - start, 1)}
    return results


def comparison_table(results: dict) -> list[str]:
    """The lines of a table of ``compare``'s results."""
    lines = ["estimator  log-lik (nats)   - pf (paired)      coverage 0.68/0.95/0.997  time"]
    for kind, r in results.items():
        cov = " / ".join(f"{v:.3f}" for v in (r["coverage"] or {}).values())
        gap = ("" if r["minus_pf_se"] is None
               else f"{r['minus_pf']:+.3f} +- {r['minus_pf_se']:.3f}")
        se = f" +- {r['se']:.3f}" if r["se"] is not None else ""
        lines.append(f"{kind:<10} {r['log_likelihood']:.3f}{se:<10} {gap:<18} "
                     f"{cov:<25} {r['seconds']:.0f} s")
    return lines


def main(source: str, description: str | None = None) -> dict:
    """An example script's command line: ``--out DIR`` ``--iterations N`` ``--trajectories
    M`` ``--particles P``; runs ``compare`` on ``source`` and prints its table."""
    parser = argparse.ArgumentParser(description=(description or source).splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("example-system"))
    parser.add_argument("--iterations", type=int, default=1500)
    parser.add_argument("--trajectories", type=int, default=1000)
    parser.add_argument("--particles", type=int, default=4096)
    args = parser.parse_args()
    results = compare(source, args.out, trajectories=args.trajectories,
                      iterations=args.iterations, particles=args.particles)
    for line in comparison_table(results):
        print(line)
    flow = results["flow"]
    print(f"flow - particle filter (paired, {flow['pairs']} pairs): {flow['minus_pf']:+.3f} "
          f"+- {flow['minus_pf_se']:.3f} nats")
    return results
