"""Export a trained flow as two torch.export programs and serve them in a process that does
not import flowbelief: only torch and the JSON description written beside the programs.

    python examples/export_and_serve.py --out /tmp/fb-export [--iterations 1000]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import flowbelief as fb
from flowbelief.export import export_estimator

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", type=Path, default=Path("example-export"))
parser.add_argument("--iterations", type=int, default=1000)
parser.add_argument("--max-steps", type=int, default=32, help="the programs' history width")
parser.add_argument("--transforms", type=int, default=10, help="the flow's blocks")
args = parser.parse_args()
args.out.mkdir(parents=True, exist_ok=True)

data = fb.simulate(fb.VehicleConfig.bimodal(), 2000, seed=0)
fb.save_dataset(data, args.out / "bimodal.h5")
fb.train(fb.RunConfig.from_dict({
    "data": {"path": str(args.out / "bimodal.h5")},
    "task": {"kind": "history"},
    "model": {"kind": "flow", "conditioner": {"kind": "gru"},
              "flow": {"transforms": args.transforms}},
    "train": {"iterations": args.iterations, "batch_size": 512, "seed": 0},
}), args.out / "gru", progress=False, force=True)
estimator = fb.load(args.out / "gru")
paths = export_estimator(estimator, args.out / "gru", max_steps=args.max_steps,
                        progress=print)
print("description:", json.dumps(json.loads(paths["description"].read_text())["context"]))

# flowbelief's own answer, for the check below
trajectory = data[0]
times, observations = trajectory.times[:8], trajectory.observations[:8]
truth = trajectory.states[8, :2]
expected = float(estimator.belief(times, observations).log_prob(truth[None]).detach())

# the server: torch and the description only
SERVER = r'''
import json, sys
import torch

prefix, payload = sys.argv[1], json.loads(sys.argv[2])
spec = json.load(open(prefix + ".json"))
assert spec["context"]["columns"][-1] == payload["time_column"]   # observations, then time
log_prob = torch.export.load(prefix + ".log_prob.pt2").module()
sample = torch.export.load(prefix + ".sample.pt2").module()
steps = spec["context"]["max_steps"]
rows = [[*z, t] for t, z in zip(payload["times"], payload["observations"])]
context = torch.zeros(1, steps, spec["context"]["features"])       # pad to max_steps
context[0, : len(rows)] = torch.tensor(rows)
lengths = torch.tensor([len(rows)])
with torch.no_grad():
    logp = log_prob(context, lengths, torch.tensor([[payload["point"]]]))
    draws = sample(context, lengths, torch.randn(20, 1, spec["target"]["dim"]))
print(json.dumps({"log_prob": float(logp[0, 0]), "samples": draws[:, 0].tolist()}))
'''
payload = json.dumps({"times": times.tolist(), "observations": observations.tolist(),
                      "point": truth.tolist(), "time_column": estimator.time_name})
served = subprocess.run([sys.executable, "-c", SERVER, str(args.out / "gru"), payload],
                        capture_output=True, text=True, check=True)
answer = json.loads(served.stdout)
print(f"log-density of the true position: served {answer['log_prob']:.5f}, "
      f"flowbelief {expected:.5f}")
assert abs(answer["log_prob"] - expected) < 1e-3, (answer["log_prob"], expected)
print(f"{len(answer['samples'])} sampled positions, the first: "
      f"{[round(v, 2) for v in answer['samples'][0]]}")
