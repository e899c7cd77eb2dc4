"""Simulate the bimodal vehicle, train a flow, and score it against the particle filter
(the Bayes-optimal belief) on the same held-out pairs.

    python examples/simulate_train_evaluate.py --out /tmp/fb-example [--iterations 2000]
"""

import argparse
from pathlib import Path

import flowbelief as fb

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", type=Path, default=Path("example-runs"))
parser.add_argument("--trajectories", type=int, default=3000)
parser.add_argument("--iterations", type=int, default=1000)
args = parser.parse_args()
args.out.mkdir(parents=True, exist_ok=True)

data_file = args.out / "bimodal.h5"
fb.save_dataset(fb.simulate(fb.VehicleConfig.bimodal(), args.trajectories, seed=0), data_file)


def config(model: dict) -> "fb.RunConfig":
    return fb.RunConfig.from_dict({
        "data": {"path": str(data_file)},
        "task": {"kind": "history"},                  # the next kept position, time unknown
        "model": model,
        "train": {"iterations": args.iterations, "batch_size": 512, "seed": 0},
    })


fb.train(config({"kind": "flow", "conditioner": {"kind": "lstm"}}), args.out / "flow",
         progress=False, force=True)
fb.train(config({"kind": "pf"}), args.out / "pf", progress=False, force=True)  # no training

scores = fb.evaluate(args.out / "flow", against=args.out / "pf")
pf = scores["against"]
print(f"held-out pairs:           {scores['n']}")
print(f"flow log-likelihood:      {scores['log_likelihood']:.3f} +- "
      f"{scores['log_likelihood_se']:.3f} nats")
print(f"particle filter:          {pf['log_likelihood']:.3f} nats")
print(f"flow - particle filter:   {pf['difference']:+.3f} +- {pf['difference_se']:.3f} "
      "(paired, SE clustered by trajectory)")
print("HPD coverage 0.68/0.95/0.997:",
      " / ".join(f"{v:.3f}" for v in scores["coverage"].values()))
print(f"energy score {scores['energy_score']:.3f}, minADE@20 {scores['min_ade_20']:.3f} m")
