"""Online use: feed observations one at a time to a streaming filter (O(1) per update for a
recurrent model), for one track and for many tracks at once.

    python examples/online_streaming.py --out /tmp/fb-stream [--iterations 1000]
"""

import argparse
import time
from pathlib import Path

import numpy as np

import flowbelief as fb

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", type=Path, default=Path("example-stream"))
parser.add_argument("--iterations", type=int, default=1000)
args = parser.parse_args()
args.out.mkdir(parents=True, exist_ok=True)

data = fb.simulate(fb.VehicleConfig.bimodal(), 2000, seed=0)
fb.save_dataset(data, args.out / "bimodal.h5")
fb.train(fb.RunConfig.from_dict({
    "data": {"path": str(args.out / "bimodal.h5")},
    "task": {"kind": "filter"},                       # the position now, given all so far
    "model": {"kind": "flow", "conditioner": {"kind": "gru"}},
    "train": {"iterations": args.iterations, "batch_size": 512, "seed": 0},
}), args.out / "filter", progress=False, force=True)
estimator = fb.load(args.out / "filter")

# one track: an observation arrives, the belief over the current position comes back
trajectory = data[1]
stream = estimator.stream(samples=200)
inside, started = 0, time.perf_counter()
for t, z, truth in zip(trajectory.times, trajectory.observations, trajectory.states[:, :2],
                       strict=True):
    belief = stream.update(t, z)
    inside += bool(belief.hpd_contains(truth[None], 0.95))
per_update = (time.perf_counter() - started) / len(trajectory.times) * 1e3
print(f"{len(trajectory.times)} updates, {per_update:.2f} ms each (update + HPD check)")
print(f"true position inside the 95% region at {inside} of {len(trajectory.times)} steps")
print("last belief's mean:", belief.mean.numpy().round(2), "true:", truth.round(2))

# many tracks: one call updates every track seen at that time (any subset, in any order)
cars = [data[i] for i in range(len(data)) if len(data[i].times) >= 10][:100]
names = [f"car{i}" for i in range(len(cars))]
tracks = estimator.stream(tracks=names)
events = sorted((float(t), i, k) for i, car in enumerate(cars) for k, t in
                enumerate(car.times[:10]))
calls = 0
for t in sorted({t for t, _, _ in events}):
    now = [(i, k) for s, i, k in events if s == t]
    tracks.update(t, np.stack([cars[i].observations[k] for i, k in now]),
                  track=[names[i] for i, _ in now])
    calls += 1
print(f"{len(events)} observations of {len(cars)} tracks in {calls} calls;",
      "updates per track:", sorted(set(tracks.count())))
beliefs = tracks.belief()                             # a batch: one belief per track
print(beliefs)
