"""flowbelief against the published architecture rebuilt with nflows, in one process.

Every timing alternates the reference and the contenders (``interleaved``) and reports
medians, so that all see the same machine state. The reference (``published``) is the
published architecture with nflows (its default MADE: two residual blocks, ~2,200
parameters per recurrent model, as published). Two flowbelief contenders
(``CONTENDERS``): ``flowbelief-published``, the same architecture (``flow.residual_blocks =
2``: nflows' MADE weight for weight), and ``flowbelief``, flowbelief's default flow (zuko's
MADE with one hidden layer: about half the parameters). Ratios are reference time /
flowbelief time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from benchmarks.reference import ReferenceModel, ReferenceWindows
from flowbelief.data.tasks import TaskConfig, TaskData, build_task
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.online import StreamingFilter
from flowbelief.runs.optimizer import adam
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

BATCH = 2048
CONTENDERS = {"flowbelief-published": 2, "flowbelief": 0}  # flow.residual_blocks
KINDS = ("identity", "rnn", "gru", "lstm", "transformer-encdec", "transformer")


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 2
                ) -> dict[str, float]:
    """Median milliseconds of each function, the functions taking turns."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t) * 1e3) for name, t in times.items()}


@dataclass
class Problem:
    """One task's data for both sides: flowbelief's pairs and the reference's padded windows."""

    kind: str
    train: TaskData
    test: TaskData
    windows: ReferenceWindows
    test_windows: ReferenceWindows
    features: int


def standardized_windows(model: FlowModel, data: TaskData) -> ReferenceWindows:
    """All pairs of ``data`` as padded windows, standardized as ``model`` standardizes them."""
    batch = data.batch()
    context = (batch.context - model.context_loc) / model.context_scale
    steps = torch.arange(context.shape[1])
    context = context * (steps[None] < batch.lengths[:, None])[..., None]
    target = (batch.target - model.target_loc) / model.target_scale
    return ReferenceWindows(context.contiguous(), batch.lengths, target)


def make_problem(kind: str, trajectories: int, seed: int = 0) -> tuple[Problem, FlowModel]:
    """The temporal task for ``identity``, the history task otherwise (window 5 for both
    Transformers: the published one's view, and it keeps the encoder's cost comparable); a
    flowbelief model with its standardizer fitted."""
    temporal = kind == "identity"
    vehicle = VehicleConfig() if temporal else VehicleConfig.bimodal()
    data = simulate(vehicle, trajectories, seed=seed)
    train_set, test_set = data.split((0.8, 0.2), seed=seed)
    window = 5 if kind.startswith("transformer") else None
    config = TaskConfig(kind="temporal" if temporal else "history", window=window)
    train, test = build_task(train_set, config), build_task(test_set, config)
    features = train.features.shape[-1]
    model = contender(kind, features, train.fit_standardizer(train_set))
    problem = Problem(kind, train, test, standardized_windows(model, train),
                      standardized_windows(model, test), features)
    return problem, model


def contender(kind: str, features: int, standardizer: object, seed: int = 0,
              residual_blocks: int = 0, precision: str = "float32") -> FlowModel:
    torch.manual_seed(seed)
    conditioner = ConditionerConfig(kind=kind, hidden=4, embedding=4, **(
        {"precision": precision} if kind.startswith("transformer") else {}))
    config = ModelConfig(features=features, target_dim=2, conditioner=conditioner,
                         flow=FlowConfig(hidden=(4,), residual_blocks=residual_blocks))
    return FlowModel(config, standardizer)


def contenders(problem: Problem, model: FlowModel, seed: int = 0) -> dict[str, FlowModel]:
    """Every flowbelief contender for ``problem`` (``model``'s standardizer)."""
    return {name: contender(problem.kind, problem.features, model.standardizer, seed, blocks)
            for name, blocks in CONTENDERS.items()}


def contender_step(model: FlowModel, data: TaskData, seed: int = 0) -> Callable[[], float]:
    """One flowbelief training iteration: draw, forward, backward, Adam (as ``fit`` does)."""
    optimizer = adam(model, 1e-3)
    generator = torch.Generator().manual_seed(seed)
    model.train()

    def step() -> float:
        batch = data.batch(torch.randint(len(data), (BATCH,), generator=generator))
        loss = -model.predict(batch).log_prob(batch.target).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return loss.item()
    return step


def reference_step(model: ReferenceModel, windows: ReferenceWindows) -> Callable[[], float]:
    """One reference training iteration, the published way (randperm + gather)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()

    def step() -> float:
        context, lengths, target = windows.batch(BATCH)
        loss = -model.log_prob(target, model.embed(context, lengths)).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.item()
    return step


def train_iteration(problem: Problem, models: dict[str, FlowModel], repeats: int) -> dict:
    fns = {name: contender_step(model, problem.train) for name, model in models.items()}
    fns["published"] = reference_step(ReferenceModel(problem.kind), problem.windows)
    return interleaved(fns, repeats)


def bfloat16_iteration(problem: Problem, model: FlowModel, repeats: int) -> dict:
    """A Transformer's training iteration at the published architecture in float32 and
    with ``conditioner.precision = "bfloat16"``, beside the reference's (ms)."""
    fns = {precision: contender_step(contender(problem.kind, problem.features,
                                               model.standardizer, 0, 2, precision),
                                     problem.train)
           for precision in ("float32", "bfloat16")}
    fns["published"] = reference_step(ReferenceModel(problem.kind), problem.windows)
    return interleaved(fns, repeats)


def one_context(problem: Problem, index: int = 0):
    """Held-out pair ``index``: flowbelief's batch and the reference's window, lengths."""
    batch = problem.test.batch(torch.tensor([index]))
    lengths = problem.test_windows.lengths[index:index + 1]
    return batch, problem.test_windows.context[index:index + 1, : int(lengths[0])], lengths


def grid_and_samples(problem: Problem, models: dict[str, FlowModel], repeats: int) -> dict:
    """``log_prob`` on a 200 x 200 grid and 1,000 samples, one context embedded once."""
    batch, ref_context, ref_lengths = one_context(problem)
    axis = torch.linspace(-3, 3, 200)
    grid = torch.cartesian_prod(axis, axis)
    first = next(iter(models.values()))  # the contenders share one standardizer
    physical = grid * first.target_scale + first.target_loc
    references = {"published": ReferenceModel(problem.kind).eval()}

    def ours_grid(model):
        return model.belief(batch.context, batch.lengths, single=True).log_prob(physical)

    def ours_samples(model):
        return model.belief(batch.context, batch.lengths, single=True).sample(1000)

    def ref_grid(ref):
        with torch.no_grad():
            embedding = ref.embed(ref_context, ref_lengths)
            return ref.log_prob(grid, embedding.expand(len(grid), -1))

    def ref_samples(ref):
        with torch.no_grad():
            return ref.sample(1000, ref.embed(ref_context, ref_lengths))

    out = {}
    for model in models.values():
        model.eval()
    grid_fns = {name: lambda m=m: ours_grid(m) for name, m in models.items()}
    sample_fns = {name: lambda m=m: ours_samples(m) for name, m in models.items()}
    for name, ref in references.items():
        grid_fns[name] = lambda ref=ref: ref_grid(ref)
        sample_fns[name] = lambda ref=ref: ref_samples(ref)
    out["grid_log_prob_40000"] = interleaved(grid_fns, repeats)
    out["samples_1000"] = interleaved(sample_fns, repeats)
    return out


@torch.inference_mode()
def held_out_log_prob(model: FlowModel, data: TaskData, n: int, chunk: int) -> Tensor:
    """``[n]`` flowbelief log-densities (physical units) of the first ``n`` pairs."""
    out = []
    for part in torch.arange(n).split(chunk):
        batch = data.batch(part)
        out.append(model.predict(batch).log_prob(batch.target))
    return torch.cat(out)


@torch.no_grad()
def reference_log_prob(model: ReferenceModel, windows: ReferenceWindows, n: int, chunk: int
                       ) -> Tensor:
    """``[n]`` reference log-densities (standardized units) of the first ``n`` windows."""
    out = []
    for start in range(0, n, chunk):
        lengths = windows.lengths[start:start + chunk][: n - start]
        context = windows.context[start:start + len(lengths), : int(lengths.max())]
        out.append(model.log_prob(windows.targets[start:start + len(lengths)],
                                  model.embed(context, lengths)))
    return torch.cat(out)


def evaluation(problem: Problem, models: dict[str, FlowModel], windows: int,
               chunk: int = 10_000) -> dict:
    """Held-out log-likelihood of ``windows`` pairs, in chunks."""
    n = min(windows, len(problem.test))
    fns = {}
    for name, model in models.items():
        model.eval()
        fns[name] = lambda m=model: held_out_log_prob(m, problem.test, n, chunk)
    reference = ReferenceModel(problem.kind).eval()
    fns["published"] = lambda: reference_log_prob(reference, problem.test_windows, n, chunk)
    result = interleaved(fns, repeats=3, warmup=1)
    result["windows"] = n
    return result


def streaming(problem: Problem, models: dict[str, FlowModel], updates: int,
              compiled: bool = True) -> dict:
    """One update + ``log_prob`` at one point + 100 samples, one thread.

    flowbelief carries the recurrent state; the reference (as published) re-embeds the
    whole history at every update. With ``compiled``, also each contender's compiled filter
    (``StreamingFilter(compile=True)``, ``"<name>-compiled"``) and its compile time
    (``"<name>-compile_s"``).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # the longest context of the first held-out trajectory, raw and standardized
        mine = np.flatnonzero(problem.test.trajectory == problem.test.trajectory[0])
        longest = int(mine[np.argmax(problem.test.lengths[mine].numpy())])
        steps = int(problem.test.lengths[longest])
        first = int(problem.test.starts[longest])
        raw = problem.test.features[first:first + steps]
        scaled = problem.test_windows.context[longest]
        streams, compile_s = {}, {}
        for name, model in models.items():
            model.eval()
            estimator = _StreamingView(model, problem.test)
            streams[name] = StreamingFilter(estimator)
            if compiled:
                start = time.perf_counter()
                fast = streams[f"{name}-compiled"] = StreamingFilter(estimator, compile=True)
                compile_s[f"{name}-compile_s"] = time.perf_counter() - start
                _check_compiled(fast, StreamingFilter(estimator), raw, problem.test.targets[:50])
        point = problem.test.targets[:1]
        references = {"published": ReferenceModel(problem.kind).eval()}
        counter: dict = {}

        def ours(name):
            stream = streams[name]
            k = counter.setdefault(name, 0) % steps
            if k == 0:
                stream.reset()
            counter[name] += 1
            belief = stream.update(float(raw[k, -1]), raw[k, :-1].numpy())
            belief.log_prob(point)
            belief.sample(100)

        def ref(r):
            k = counter.setdefault(id(r), 0) % steps + 1
            counter[id(r)] += 1
            with torch.no_grad():
                embedding = r.embed(scaled[None, :k], torch.tensor([k]))
                r.log_prob(torch.zeros(1, 2), embedding)
                r.sample(100, embedding)

        fns = {name: lambda name=name: ours(name) for name in streams}
        for name, r in references.items():
            fns[name] = lambda r=r: ref(r)
        return {**interleaved(fns, repeats=updates, warmup=5), **compile_s}
    finally:
        torch.set_num_threads(threads)


def _check_compiled(fast: StreamingFilter, eager: StreamingFilter, raw: Tensor,
                    points: Tensor) -> None:
    """Stop the benchmark if the compiled filter's beliefs are not the eager ones."""
    for k in range(len(raw)):
        a = fast.update(float(raw[k, -1]), raw[k, :-1].numpy()).log_prob(points)
        b = eager.update(float(raw[k, -1]), raw[k, :-1].numpy()).log_prob(points)
        if not torch.allclose(a, b, rtol=1e-4, atol=1e-4):
            raise RuntimeError(f"the compiled filter's log_prob differs from the eager one by "
                               f"{float((a - b).abs().max()):.3g} at update {k}")
    fast.reset()


class _StreamingView:
    """The minimal estimator a ``StreamingFilter`` needs, around a bare model."""

    def __init__(self, model: FlowModel, data: TaskData) -> None:
        self.model = model
        self.task = data.config
        self.standardizer = model.standardizer
        self.device = torch.device("cpu")

    def belief(self, *args, **kwargs):  # pragma: no cover - recurrent models never call it
        raise NotImplementedError


def quality(kind: str, trajectories: int, iterations: int, seeds: int) -> dict:
    """Held-out standardized log-likelihood after the same iterations with the same seeds."""
    problem, base = make_problem(kind, trajectories)
    test = problem.test_windows
    scores: dict[str, list[float]] = {name: [] for name in [*CONTENDERS, "published"]}
    for seed in range(seeds):
        for name, model in contenders(problem, base, seed=seed).items():
            step = contender_step(model, problem.train, seed=seed)
            for _ in range(iterations):
                step()
            scores[name].append(_held_out(model, problem))
        torch.manual_seed(seed)
        ref = ReferenceModel(kind, seed=seed)
        ref_step = reference_step(ref, problem.windows)
        for _ in range(iterations):
            ref_step()
        ref.eval()
        scores["published"].append(float(reference_log_prob(ref, test, len(test), 20_000).mean()))
    return {name: {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1
                   else 0.0, "runs": v} for name, v in scores.items()}


def _held_out(model: FlowModel, problem: Problem) -> float:
    """Mean held-out log-likelihood in standardized units."""
    model.eval()
    lp = held_out_log_prob(model, problem.test, len(problem.test), 20_000)
    return float(lp.mean()) + model.standardized_offset()


def profile_iteration(problem: Problem, model: FlowModel, rows: int = 15,
                      iterations: int = 5) -> str:
    """Where flowbelief training iterations spend their time (torch.profiler table)."""
    step = contender_step(model, problem.train)
    for _ in range(3):
        step()
    with torch.profiler.profile() as prof:
        for _ in range(iterations):
            step()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
