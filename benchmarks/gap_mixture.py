"""The history task (next kept point, time unknown) through known-time flows mixed over the
fitted gap law (``gap-flow``), against the particle filter on the same held-out pairs.

A run trained with ``--known-time`` (e.g. ``--preset known-time-best``) learned
``p(x | h, t)`` on exactly the history task's pairs; ``GapFlow.from_known_time`` mixes it
over the gap law fitted on the run's training split, without retraining.

    python -m benchmarks.gap_mixture --data b100k.h5 --pf runs/history-pf \\
        runs/known-time-best-s0 runs/known-time-best-s1 --out gap-mixture.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

import flowbelief as fb
from flowbelief.data.tasks import build_task
from flowbelief.evaluation.metrics import clustered_mean_and_se
from flowbelief.evaluation.scores import Scores
from flowbelief.evaluation.scoring import score, target_log_prob
from flowbelief.files import write_json
from flowbelief.models.gap_flow import GapFlow, GapLaw
from flowbelief.runs.pipeline import data_part
from flowbelief.vehicle.model import VehicleConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("known", nargs="+", type=Path, help="runs trained with --known-time")
    p.add_argument("--pf", type=Path, required=True, help="a particle-filter history run")
    p.add_argument("--data", type=Path, required=True, help="the runs' data file")
    p.add_argument("--out", type=Path, required=True, help="where the JSON result goes")
    p.add_argument("--coverage-contexts", type=int, default=2000)
    args = p.parse_args()
    torch.set_num_threads(1)

    pf = fb.load(args.pf)
    config = dataclasses.replace(pf.config, data=dataclasses.replace(pf.config.data,
                                                                     path=str(args.data)))
    train, test = data_part(config, "train"), data_part(config, "test")
    vehicle = train.metadata.get("vehicle")
    law = GapLaw.fit(train, end=VehicleConfig.from_dict(vehicle).horizon if vehicle else None)
    pairs = build_task(test, config.task)
    cache = args.out.with_suffix(".pf.npz")
    if cache.exists():
        pf_lp = np.load(cache)["log_prob"]
    else:
        t0 = time.time()
        pf_lp = target_log_prob(pf.predict, pairs)
        np.savez(cache, log_prob=pf_lp)
        print(f"particle filter scored in {time.time() - t0:.0f} s", flush=True)
    result = {"data": str(args.data), "pairs": len(pairs), "gap_law_step": law.step,
              "gap_law_gaps": law.gaps, "particle_filter": float(pf_lp.mean()), "runs": {}}
    for run in args.known:
        est = fb.load(run)
        mixed = GapFlow.from_known_time(est.model, law).eval()
        t0 = time.time()
        with torch.inference_mode():
            lp = target_log_prob(mixed.predict, pairs)
        seconds = time.time() - t0
        gap, gap_se = clustered_mean_and_se(lp - pf_lp, pairs.trajectory)
        with torch.inference_mode():
            scores = Scores.from_dict(score(mixed.predict, pairs, est.standardizer,
                                            log_probs=lp,
                                            coverage_contexts=args.coverage_contexts))
        result["runs"][str(run)] = {
            "seed": est.config.train.seed, "log_likelihood": float(lp.mean()),
            "log_likelihood_std": scores.log_likelihood_std.mean,
            "gap_to_pf": gap, "gap_to_pf_se": gap_se, "coverage": scores.coverage.to_dict(),
            "scoring_seconds": seconds}
        print(json.dumps({str(run): result["runs"][str(run)]}), flush=True)
    write_json(result, args.out)


if __name__ == "__main__":
    main()
