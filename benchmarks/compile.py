"""Does ``torch.compile`` help the fused flow on CPU? Compile time and speed-ups, measured.

Two hot paths of the paper's flow (no conditioner, context embedded already), for zuko's
default MADE and for the published one (``flow.residual_blocks = 2``):

1. a training step's flow part: ``log_prob`` of 2,048 targets, backward (2 threads);
2. serving one belief: ``log_prob`` at one point plus 100 samples (1 thread).

    python -m benchmarks.compile [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from benchmarks.suite import interleaved
from flowbelief.models.flows import FlowConfig, build_flow
from flowbelief.models.fused import PackedFlow


def _compiled(fn, *args):
    start = time.perf_counter()
    compiled = torch.compile(fn)
    compiled(*args)
    return compiled, time.perf_counter() - start


def flow_paths(flow) -> dict:
    """Eager and compiled times (ms) and compile seconds of both hot paths of ``flow``."""
    results = {}
    torch.set_num_threads(2)
    context = torch.randn(2048, 4, requires_grad=True)
    target = torch.randn(2048, 2)

    def train(c, x):
        loss = -PackedFlow.pack(flow).distribution(c).log_prob(x).mean()
        loss.backward()
        return loss

    compiled, seconds = _compiled(train, context, target)
    times = interleaved({"eager": lambda: train(context, target),
                         "compiled": lambda: compiled(context, target)}, repeats=30)
    results["train_step_flow"] = {**times, "compile_s": seconds}

    torch.set_num_threads(1)
    with torch.no_grad():
        packed = PackedFlow.pack(flow, torch.zeros(2), torch.ones(2))
    embedding, point, noise = torch.randn(1, 4), torch.randn(1, 1, 2), torch.randn(100, 1, 2)

    def serve(e, x, z):
        dist = packed.distribution(e)
        return dist.log_prob(x), dist.transform.inv(z)

    with torch.no_grad():
        compiled, seconds = _compiled(serve, embedding, point, noise)
        times = interleaved({"eager": lambda: serve(embedding, point, noise),
                             "compiled": lambda: compiled(embedding, point, noise)},
                            repeats=300)
    results["serve_one_belief"] = {**times, "compile_s": seconds}
    return results


def run(residual_blocks: tuple[int, ...] = (0, 2)) -> dict:
    """Both hot paths for each MADE: zuko's default (0) and the published one (2)."""
    results = {}
    for blocks in residual_blocks:
        name = "default" if blocks == 0 else f"residual_blocks_{blocks}"
        paths = flow_paths(build_flow(FlowConfig(hidden=(4,), residual_blocks=blocks), 2, 4))
        results.update({f"{path}_{name}": r for path, r in paths.items()})
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = run()
    for name, r in results.items():
        print(f"{name}: eager {r['eager']:.2f} ms, compiled {r['compiled']:.2f} ms "
              f"(x{r['eager'] / r['compiled']:.2f}), compiling took {r['compile_s']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
