"""Screening of levers for the Bayes-limit work, outside the library's pipeline.

Transforms a task's pairs (reference-relative targets, extra context features, a relative
query) and trains a stock FlowModel on them; scores every model and the particle filter
on the same held-out pairs (paired differences, standard errors clustered by trajectory).

    python -m benchmarks.bayes_proto --task history --iterations 3000 --levers ref,deltas
    python -m benchmarks.bayes_proto --summarize results/bayes/screen.jsonl

Levers: ``ref`` (the target relative to the last observation), ``deltas`` (step
differences as features), ``std`` (every feature standardized, time included), ``gap``
(a known target time as the time ahead of the last observation). Together they are what
``flowbelief.data.inputs.InputConfig()`` does inside the models.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import flowbelief as fb
from flowbelief.config import ModelSpec, TrainConfig
from flowbelief.data.tasks import Standardizer, TaskConfig, TaskData, build_task
from flowbelief.evaluation.metrics import clustered_mean_and_se
from flowbelief.evaluation.scoring import target_log_prob
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.runs.estimator import build_model
from flowbelief.runs.training import fit

OUT = Path("results/bayes")


def dataset(n: int, seed: int) -> fb.TrajectoryDataset:
    path = Path(f"/tmp/bayes-data/bimodal-{n}-{seed}.h5")
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fb.save_dataset(fb.simulate(fb.VehicleConfig.bimodal(), n, seed=seed), path)
    return fb.load_dataset(path)


def task_config(task: str) -> TaskConfig:
    if task == "known-time":
        return TaskConfig(kind="history", known_time=True)
    return TaskConfig(kind=task)


def transform(data: TaskData, ds: fb.TrajectoryDataset, levers: set[str]) -> TaskData:
    """The pairs with the levers applied (physical units; the target shift is exact)."""
    feats = data.features.double()
    o = data.observation_dim
    last = data.starts + data.lengths - 1
    targets = data.targets.double()
    query = None if data.query is None else data.query.double()
    if "ref" in levers:
        targets = targets - feats[last, :o]
    if "gap" in levers and query is not None:
        query = query - feats[last, -1:]
    if "deltas" in levers:
        ids = torch.as_tensor(ds.trajectory_ids)
        prev = torch.cat([feats[:1], feats[:-1]])
        same = torch.cat([torch.tensor([False]), ids[1:] == ids[:-1]])
        deltas = torch.where(same[:, None], feats - prev, torch.zeros_like(feats))
        feats = torch.cat([feats, deltas], 1)
    return TaskData(config=data.config, features=feats.float(), starts=data.starts,
                    lengths=data.lengths, targets=targets.float(),
                    query=None if query is None else query.float(),
                    trajectory=data.trajectory, target_time=data.target_time,
                    target_index=data.target_index, feature_names=data.feature_names,
                    observation_dim=o, skipped=data.skipped)


def standardizer(data: TaskData, levers: set[str], base: Standardizer) -> Standardizer:
    if "std" not in levers:
        f = data.features.shape[1]
        loc, scale = np.zeros(f), np.ones(f)
        k = base.context_loc.shape[0]
        loc[:k], scale[:k] = base.context_loc, base.context_scale
        if f > k:  # deltas: their own moments
            d = data.features[:, k:].double().numpy()
            loc[k:], scale[k:] = d.mean(0), d.std(0)
    else:
        d = data.features.double().numpy()
        loc, scale = d.mean(0), d.std(0)
    t = data.targets.double().numpy()
    tl, ts = (t.mean(0), t.std(0)) if ("ref" in levers or "std" in levers) else \
        (base.target_loc, base.target_scale)
    ql, qs = base.query_loc, base.query_scale
    if data.query is not None and ("gap" in levers or "std" in levers):
        q = data.query.double().numpy()
        ql, qs = q.mean(0), q.std(0)
    return Standardizer(tl, ts, loc, np.where(scale > 0, scale, 1.0), ql, qs)


def clustered_se(values: np.ndarray, groups: np.ndarray) -> float:
    """Standard error of the mean of ``values``, clustered by ``groups``."""
    return clustered_mean_and_se(values, groups)[1]


def logp(model: torch.nn.Module, data: TaskData) -> np.ndarray:
    """``(P,)`` each held-out target's log-density under ``model`` (eval mode)."""
    return target_log_prob(model.eval().predict, data)


@torch.inference_mode()
def mixture_logp(model: torch.nn.Module, data: TaskData, hist: TaskData, levers: set[str],
                 keep: float = 0.1, dt: float = 0.1, horizon: float = 15.0) -> np.ndarray:
    """A known-time model's log-density of the unknown-time pairs ``hist`` (transformed like
    the known-time data), through the exact gap law: the next kept state is ``g`` steps on
    with probability ``keep (1 - keep)^(g - 1)``, given that it exists (``t <= horizon``)."""
    model.eval()
    out = []
    feats = hist.features.double()
    for part in torch.arange(len(hist)).split(256):
        batch = hist.batch(part)
        last = (hist.starts[part] + hist.lengths[part] - 1)
        t_last = feats[last, data.observation_dim]  # the raw time column
        emb = model.embed(batch.context, batch.lengths)  # [B, E]
        steps = torch.round((horizon - t_last) / dt).long()  # gaps 1..steps are possible
        g = torch.arange(1, int(steps.max()) + 1, dtype=torch.float64)
        valid = g[None] <= steps[:, None]  # [B, G]
        logw = torch.where(valid, (g - 1) * np.log1p(-keep) + np.log(keep), -torch.inf)
        logw = logw - torch.logsumexp(logw, 1, keepdim=True)
        query = t_last[:, None] + g[None] * dt  # [B, G] target times
        if "gap" in levers:
            query = query - t_last[:, None]
        qn = (query - model.query_loc.double()) / model.query_scale.double()
        b, n = qn.shape
        ctx = torch.cat([emb[:, None].expand(b, n, -1), qn[..., None].float()], -1)
        dist = model.distribution(ctx.reshape(b * n, -1))
        target = batch.target[:, None].expand(b, n, -1).reshape(b * n, -1)
        lp = dist.log_prob(target).double().reshape(b, n)
        out.append(torch.logsumexp(torch.where(valid, lp + logw, -torch.inf), 1))
    return torch.cat(out).numpy()


def summarize(path: Path) -> str:
    """The ablation table (markdown) of a ``screen.jsonl``: the gap to the particle filter
    per task and configuration, mean ± std over seeds, with each run's paired SE."""
    rows: dict[tuple, list[dict]] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r["name"].startswith("smoke"):
            continue
        key = (r["task"], "+".join(r["levers"]) or "none (published inputs)",
               r["args"]["iterations"])
        rows.setdefault(key, []).append(r)
    out = ["| task | levers | iterations | seeds | gap to PF (nats, mean ± std over seeds) | "
           "paired SE (one seed) | log-lik. (standardized) | training (min, 1 thread) |",
           "|---|---|---|---|---|---|---|---|"]
    mixtures = []
    for (task, levers, iters), runs in sorted(rows.items()):
        gaps = np.array([r["gap_to_pf"] for r in runs])
        spread = f" ± {gaps.std(ddof=1):.3f}" if len(gaps) > 1 else ""
        out.append(f"| {task} | {levers} | {iters:,} | {len(runs)} | {gaps.mean():+.3f}{spread}"
                   f" | {runs[0]['gap_se']:.3f} | {np.mean([r['std_units'] for r in runs]):.3f}"
                   f" | {np.mean([r['train_seconds'] for r in runs]) / 60:.1f} |")
        mixtures += [(iters, r["mixture"]) for r in runs if "mixture" in r]
    for iters, m in mixtures:
        out.append(f"| history, via the known-time flow and the exact gap law | all | {iters:,}"
                   f" | 1 | {m['gap_to_pf']:+.3f} | {m['gap_se']:.3f} | {m['std_units']:.3f}"
                   " | (the known-time run) |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="history")
    p.add_argument("--levers", default="")
    p.add_argument("--trajectories", type=int, default=100_000)
    p.add_argument("--test-trajectories", type=int, default=2_000)
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=2048)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--conditioner", default="lstm")
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--embedding", type=int, default=16)
    p.add_argument("--family", default="nsf")
    p.add_argument("--transforms", type=int, default=4)
    p.add_argument("--flow-hidden", default="32,32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None)
    p.add_argument("--mixture", action="store_true",
                   help="known-time task: also score the unknown-time pairs via the gap law")
    p.add_argument("--summarize", type=Path, default=None,
                   help="print the ablation table of a screen.jsonl and exit")
    args = p.parse_args()
    if args.summarize is not None:
        print(summarize(args.summarize))
        return
    torch.set_num_threads(1)
    levers = set(filter(None, args.levers.split(",")))
    name = args.name or f"{args.task}-{'+'.join(sorted(levers)) or 'base'}-{args.iterations}"
    OUT.mkdir(parents=True, exist_ok=True)

    train_ds = dataset(args.trajectories, seed=1)
    test_ds = dataset(args.test_trajectories, seed=987)
    cfg = task_config(args.task)
    train_raw = build_task(train_ds, cfg)
    test_raw = build_task(test_ds, cfg)
    base = train_raw.fit_standardizer(train_ds)

    pf_file = OUT / f"pf-{args.task}-{args.test_trajectories}.npy"
    if not pf_file.exists():
        t0 = time.time()
        pf = build_model(ModelSpec(kind="pf"), train_raw, base,
                         train_ds.metadata.get("vehicle"), dataset=train_ds)
        np.save(pf_file, logp(pf, test_raw))
        print(f"pf scored in {time.time() - t0:.0f} s", flush=True)
    pf_lp = np.load(pf_file)

    train = transform(train_raw, train_ds, levers)
    test = transform(test_raw, test_ds, levers)
    # validation: 5,000 pairs of other trajectories
    val_ds = dataset(500, seed=555)
    val = transform(build_task(val_ds, cfg), val_ds, levers)
    std = standardizer(train, levers, base)
    hidden = tuple(int(h) for h in args.flow_hidden.split(","))
    mc = ModelConfig(
        features=train.feature_dim, target_dim=train.target_dim, query_dim=train.query_dim,
        conditioner=ConditionerConfig(kind=args.conditioner, hidden=args.hidden,
                                      embedding=args.embedding),
        flow=FlowConfig(family=args.family, transforms=args.transforms, hidden=hidden))
    torch.manual_seed(args.seed)
    model = FlowModel(mc, std)
    tc = TrainConfig(iterations=args.iterations, batch_size=args.batch_size, lr=args.lr,
                     seed=args.seed, schedule="cosine", eval_every=max(args.iterations // 10, 1),
                     val_size=5000)
    t0 = time.time()
    fit(model, train, val, tc, run_dir=None, progress=False)
    seconds = time.time() - t0
    lp = logp(model, test)
    diff = lp - pf_lp
    offset = float(np.log(base.target_scale).sum())
    result = {
        "name": name, "task": args.task, "levers": sorted(levers), "args": vars(args),
        "train_seconds": seconds, "pairs": len(lp),
        "nats": float(lp.mean()), "nats_se": clustered_se(lp, test.trajectory),
        "std_units": float(lp.mean()) + offset,
        "pf_nats": float(pf_lp.mean()), "pf_std_units": float(pf_lp.mean()) + offset,
        "gap_to_pf": float(diff.mean()), "gap_se": clustered_se(diff, test.trajectory),
    }
    if args.mixture and args.task == "known-time":
        hcfg = TaskConfig(kind="history")
        hist = transform(build_task(test_ds, hcfg), test_ds, levers)
        hist_pf = np.load(OUT / f"pf-history-{args.test_trajectories}.npy")
        hist_base = build_task(train_ds, hcfg).fit_standardizer(train_ds)
        mlp = mixture_logp(model, test, hist, levers)
        mdiff = mlp - hist_pf
        result["mixture"] = {
            "nats": float(mlp.mean()), "nats_se": clustered_se(mlp, hist.trajectory),
            "std_units": float(mlp.mean()) + float(np.log(hist_base.target_scale).sum()),
            "gap_to_pf": float(mdiff.mean()), "gap_se": clustered_se(mdiff, hist.trajectory)}
    print(json.dumps(result), flush=True)
    with open(OUT / "screen.jsonl", "a") as f:
        f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
