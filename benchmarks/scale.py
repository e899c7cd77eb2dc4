"""Scale benchmark: peak memory and throughput as the dataset grows (files larger than RAM).

    python -m benchmarks.scale --sizes 1e5 1e6 1e7 --dir /scratch/scale [--json FILE]
    python -m benchmarks.scale --sizes 1e4 1e5            # quick check (a minute or two)

For every size, each step runs in a fresh process so that its peak resident memory
(``ru_maxrss``) is its own:

- ``simulate``: ``simulate_file`` writes the bimodal dataset block by block (bounded
  memory; the file is kept in ``--dir`` and reused by later runs with ``--keep``);
- ``stream``: ``BlockTaskData`` opens the file (one pass counting pairs), then draws
  and gathers ``--batches`` training batches of ``--batch-size`` (batches/s; peak memory
  so far: ``stream_data_peak_mb``), then runs ``--train-iterations`` steps of a small flow
  on streamed batches (iterations/s; peak memory with training: ``stream_peak_mb``);
- ``memory`` (sizes up to ``--memory-limit`` only): the in-memory path, ``load`` +
  ``build_task`` + the same batches, for comparison.

Peak memory of ``stream`` should stay flat as the file grows; that of ``memory`` grows
with it. Figures depend on the machine (threads: ``--threads``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def simulate_step(path: Path, n: int) -> dict:
    from flowbelief.vehicle.model import VehicleConfig
    from flowbelief.vehicle.simulator import simulate_file

    start = time.perf_counter()
    simulate_file(VehicleConfig.bimodal(), n, path, seed=0)
    seconds = time.perf_counter() - start
    return {"simulate_s": seconds, "simulate_traj_per_s": n / seconds,
            "simulate_peak_mb": _peak_mb(), "file_mb": path.stat().st_size / 2**20}


def _batches(data: object, batches: int, batch_size: int) -> float:
    import torch

    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for it in range(batches):
        data.batch(data.draw(batch_size, it, generator, seed=0))
    return batches / (time.perf_counter() - start)


def _train(data: object, standardizer: object, iterations: int, batch_size: int) -> float:
    import torch

    from flowbelief.config import ModelSpec, TrainConfig
    from flowbelief.models.conditioners import ConditionerConfig
    from flowbelief.models.flows import FlowConfig
    from flowbelief.runs.estimator import build_model
    from flowbelief.runs.training import fit

    torch.manual_seed(0)
    spec = ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=16),
                     flow=FlowConfig(transforms=3, hidden=(32,)))
    model = build_model(spec, data, standardizer)
    config = TrainConfig(iterations=iterations, batch_size=batch_size,
                         eval_every=iterations)
    start = time.perf_counter()
    fit(model, data, None, config, progress=False)
    return iterations / (time.perf_counter() - start)


def stream_step(path: Path, batches: int, batch_size: int, train_iterations: int,
                cache_blocks: int, prefetch: bool = False) -> dict:
    from flowbelief.data.blocks import BlockTaskData
    from flowbelief.data.tasks import TaskConfig

    base = _peak_mb()
    start = time.perf_counter()
    data = BlockTaskData(path, TaskConfig(kind="history"), cache_blocks=cache_blocks,
                             prefetch=prefetch)
    opened = time.perf_counter() - start
    out = {"stream_open_s": opened, "pairs": len(data), "blocks": data.num_blocks,
           "stream_batches_per_s": _batches(data, batches, batch_size),
           "stream_data_peak_mb": _peak_mb()}
    if train_iterations:
        out["stream_train_it_per_s"] = _train(data, data.fit_standardizer(),
                                              train_iterations, batch_size)
    out.update(stream_peak_mb=_peak_mb(), stream_import_mb=base, block_loads=data.loads)
    return out


def memory_step(path: Path, batches: int, batch_size: int) -> dict:
    from flowbelief.data import hdf5 as datasets
    from flowbelief.data.tasks import TaskConfig, build_task

    start = time.perf_counter()
    data = build_task(datasets.load(path), TaskConfig(kind="history"))
    return {"memory_open_s": time.perf_counter() - start,
            "memory_batches_per_s": _batches(data, batches, batch_size),
            "memory_peak_mb": _peak_mb()}


def _child(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    path = Path(args.path)
    if args.child == "simulate":
        result = simulate_step(path, args.n)
    elif args.child == "stream":
        result = stream_step(path, args.batches, args.batch_size, args.train_iterations,
                             args.cache_blocks, prefetch=args.prefetch)
    else:
        result = memory_step(path, args.batches, args.batch_size)
    print(json.dumps(result))


def _run_child(step: str, path: Path, n: int, args: argparse.Namespace) -> dict:
    command = [sys.executable, "-m", "benchmarks.scale", "--child", step, "--path", str(path),
               "--n", str(n), "--batches", str(args.batches), "--batch-size",
               str(args.batch_size), "--train-iterations", str(args.train_iterations),
               "--cache-blocks", str(args.cache_blocks), "--threads", str(args.threads)]
    if args.prefetch:
        command.append("--prefetch")
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"{step} at n = {n} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=float, default=[1e5, 1e6, 1e7],
                        help="numbers of trajectories")
    parser.add_argument("--dir", type=Path, default=Path("results/scale"),
                        help="where the dataset files go (1e7 trajectories: about 12 GB)")
    parser.add_argument("--keep", action="store_true", help="reuse existing files")
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=2048)
    parser.add_argument("--train-iterations", type=int, default=50)
    parser.add_argument("--cache-blocks", type=int, default=8)
    parser.add_argument("--memory-limit", type=float, default=1e6,
                        help="run the in-memory comparison up to this many trajectories")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--prefetch", action="store_true",
                        help="read streamed blocks ahead on a background thread")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--child", choices=["simulate", "stream", "memory"],
                        help=argparse.SUPPRESS)
    parser.add_argument("--path", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return
    args.dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes:
        n = int(size)
        path = args.dir / f"bimodal_{n}.h5"
        row = {"trajectories": n}
        if not (args.keep and path.exists()):
            row.update(_run_child("simulate", path, n, args))
        row.update(_run_child("stream", path, n, args))
        if n <= args.memory_limit:
            row.update(_run_child("memory", path, n, args))
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = ["trajectories", "pairs", "simulate_peak_mb", "stream_data_peak_mb",
            "stream_peak_mb", "memory_peak_mb",
            "stream_batches_per_s", "memory_batches_per_s", "stream_train_it_per_s",
            "simulate_traj_per_s", "stream_open_s"]
    print("\n" + " | ".join(keys))
    for row in rows:
        print(" | ".join(f"{row[k]:.1f}" if isinstance(row.get(k), float) else
                         str(row.get(k, "-")) for k in keys))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
