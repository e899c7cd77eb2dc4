"""Training: Adam on random mini-batches, validation on held-out trajectories, checkpoints.

``fit`` trains any ``flowbelief.contract.Trainable`` estimator (flows, MDN, CVAE) on its
``training_loss(batch)``. A run directory holds:

    config.toml     the resolved run configuration
    checkpoint.pt   everything needed to resume (model, optimizer, schedule, RNG states,
                    loss log), written atomically at every evaluation
    model.pt        the best weights so far (by validation log-likelihood)
    loss.csv        iteration, train loss, validation log-likelihood, learning rate, time
    metrics.json    the training summary, written last: its presence marks a finished run

Torch files and JSON files carry a SHA-256 of their contents (``sha256``), checked when
they are read, so a bit flip is reported instead of silently changing a weight or a score.

A run killed at any moment resumes from its last checkpoint with ``resume=True`` and ends
exactly as an uninterrupted run with the same seed would (batches come from a dedicated
``torch.Generator`` whose state is checkpointed, as is torch's global RNG for dropout).

Under ``torchrun`` (see ``flowbelief.distributed``) every rank draws the same global batch
index, computes its slice, and the gradients are summed across ranks, so ``N`` processes
train the model one process would (up to floating-point summation order; models with
dropout draw their masks per rank and differ). Only rank 0 writes the run directory and
shows the progress bar. Checkpoints do not depend on the number of processes: a run
started on 2 processes resumes on 1 or 4. The non-finite checks look at the global loss and
the summed gradients (and the ranks sum a flag), so every rank stops, or skips the batch,
together.

Training data is a ``flowbelief.data.source.BatchSource``: a ``TaskData`` (in memory) or a
``BlockTaskData`` (read from the HDF5 file block by block with a bounded cache, which also
chooses the batches' pairs).
"""

from __future__ import annotations

__all__ = ["TrainingError", "fit", "training_loss"]

import csv
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowbelief import _compat
from flowbelief.config import TrainConfig
from flowbelief.contract import Trainable
from flowbelief.data.source import BatchSource
from flowbelief.data.tasks import Batch, TaskData
from flowbelief.errors import TrainingError
from flowbelief.evaluation.scoring import target_log_prob
from flowbelief.files import atomic_path, read_checkpoint, save_torch, write_json
from flowbelief.runs import distributed
from flowbelief.runs.optimizer import adam

CHECKPOINT_FORMAT = "flowbelief-checkpoint"
CHECKPOINT_VERSION = 1
LOG_FIELDS = ("iteration", "train_loss", "val_log_likelihood", "lr", "elapsed_s")


def training_loss(model: Trainable, batch: Batch) -> torch.Tensor:
    """The scalar loss of one batch: the model's ``training_loss`` (the contract's)."""
    return model.training_loss(batch)


def _nonfinite_gradient(model: nn.Module) -> str | None:
    """The name of the first parameter whose gradient has a NaN or infinite entry.

    One fused norm over all gradients first (NaN or infinite if any entry is): the
    per-parameter search, about 6 us per tensor, runs only when that norm is not finite.
    """
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    if not grads or torch.isfinite(torch.nn.utils.get_total_norm(grads)):
        return None
    for name, parameter in model.named_parameters():
        if parameter.grad is not None and not torch.isfinite(parameter.grad).all():
            return name
    return None


def _lr_factor(config: TrainConfig, step: int) -> float:
    if config.warmup and step < config.warmup:
        return (step + 1) / config.warmup
    if config.schedule == "cosine":
        span = max(config.iterations - config.warmup, 1)
        progress = min((step - config.warmup) / span, 1.0)
        floor = config.min_lr_ratio
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))
    return 1.0


def _write_log(rows: list[dict], path: Path) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)


def fit(
    model: Trainable,
    train: BatchSource,
    val: TaskData | None,
    config: TrainConfig,
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    model_extra: dict | None = None,
    callback: Callable[[int, float], None] | None = None,
    summary_extra: dict | None = None,
) -> dict:
    """Train ``model`` on ``train``; validate on ``val``; checkpoint into ``run_dir``.

    Args:
        model: a trainable estimator (``flowbelief.contract.Trainable``).
        train, val: task data (validation: held-out trajectories); ``train`` may be streamed.
        config: iterations, batch size, learning rate, seed, schedule, ...
        run_dir: where to write checkpoints, logs and the best model (None: nowhere).
        resume: continue from ``run_dir/checkpoint.pt``.
        progress: show a progress bar (rank 0 only).
        model_extra: extra entries stored in ``model.pt`` beside the model's checkpoint.
        callback: called as ``callback(iteration, loss)`` after every step (an exception
            raised there interrupts training like Ctrl-C would).
        summary_extra: extra entries for the summary (e.g. what the data held).

    Returns:
        The training summary (also ``run_dir/metrics.json``).

    Raises:
        TrainingError: a non-finite loss or gradient (with ``on_nonfinite = "stop"``, or
            after ``max_skips`` skipped batches) or a bad checkpoint. Nothing non-finite is
            ever applied to the weights, so the checkpoints on disk stay good.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir) if run_dir is not None else None
    if config.device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("train.device is 'cuda' but no CUDA device is available")
    ctx = distributed.context(config.device)
    if config.batch_size < ctx.world_size:
        raise TrainingError(f"train.batch_size = {config.batch_size} is smaller than the "
                            f"{ctx.world_size} processes; every rank needs a share")
    device = ctx.device(config.device)
    writes = run_dir is not None and ctx.main
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    model.to(device)
    distributed.broadcast_parameters(model, ctx)
    optimizer = adam(model, config.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: _lr_factor(config, s))
    val_index = None
    if val is not None:
        val_index = _validation_index(val, config)
    state = {"iteration": 0, "best_val": -math.inf, "best_iteration": 0, "rows": [],
             "skips": 0, "stale": 0, "elapsed": 0.0}
    checkpoint_path = run_dir / "checkpoint.pt" if run_dir else None
    if resume:
        if checkpoint_path is None or not checkpoint_path.exists():
            raise TrainingError(f"nothing to resume: {checkpoint_path} does not exist")
        data = read_checkpoint(checkpoint_path)
        if data.get("format") != CHECKPOINT_FORMAT:
            raise TrainingError(f"{checkpoint_path}: not a training checkpoint")
        if data.get("version") != CHECKPOINT_VERSION:
            raise TrainingError(f"{checkpoint_path}: checkpoint format version "
                                f"{data.get('version')}, this flowbelief resumes version "
                                f"{CHECKPOINT_VERSION}; start the run anew (--force)")
        if data.get("train_config") != asdict(config):
            raise TrainingError(f"{checkpoint_path}: the training configuration differs from "
                                "the checkpoint's; use the run's own config.toml or start anew")
        model.load_state_dict(data["model"])
        optimizer.load_state_dict(data["optimizer"])
        scheduler.load_state_dict(data["scheduler"])
        generator.set_state(data["generator"])
        torch.set_rng_state(data["torch_rng"])
        state = data["state"]

    def predict(batch: Batch) -> torch.distributions.Distribution:
        return model.predict(batch.to(device))

    def validate() -> float:
        model.eval()
        try:
            if not ctx.distributed:
                return float(target_log_prob(predict, val, val_index).mean())
            share = ctx.shard(val_index)
            values = target_log_prob(predict, val, share) if len(share) else np.zeros(0)
            total = distributed.all_reduce_sum(
                torch.tensor([values.sum(), values.size], device=device), ctx)
            return float(total[0] / total[1])
        finally:
            model.train()

    def save_best() -> None:
        if writes:
            save_torch({**model.checkpoint(), **(model_extra or {})}, run_dir / "model.pt")

    def save_checkpoint() -> None:
        if checkpoint_path is None or not writes:
            return
        save_torch({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                    "train_config": asdict(config), "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                    "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
                    "state": state}, checkpoint_path)
        _write_log(state["rows"], run_dir / "loss.csv")

    model.train()
    bar = tqdm(total=config.iterations, initial=state["iteration"], desc="train", unit="it",
               disable=not (progress and ctx.main) or None, file=sys.stderr,
               dynamic_ncols=True)
    start = time.perf_counter() - state["elapsed"]
    running, seen = 0.0, 0
    stopped_early = False
    while state["iteration"] < config.iterations:
        index = train.draw(config.batch_size, state["iteration"], generator, seed=config.seed)
        local = ctx.shard(index)
        batch = train.batch(local).to(device)
        loss = training_loss(model, batch)
        if ctx.distributed:
            # this rank's share of the global mean; the gradients are summed below
            loss = loss * (len(local) / config.batch_size)
            total = distributed.all_reduce_sum(loss, ctx)
        else:
            total = loss
        optimizer.zero_grad()
        problem = None
        if not torch.isfinite(total):  # the global loss: every rank sees the same value
            problem = f"the training loss became {total.item()}"
        else:
            loss.backward()
            distributed.all_reduce_gradients(model, ctx)
            broken = _nonfinite_gradient(model)  # of the summed gradients
            if ctx.distributed:
                # the ranks agree on the summed gradients; a flag they sum makes sure they
                # stop or skip together whatever a collective's rounding did
                flag = torch.tensor([0.0 if broken is None else 1.0], device=device)
                if distributed.all_reduce_sum(flag, ctx).item() > 0 and broken is None:
                    broken = "a parameter on another process"
            if broken is not None:
                problem = (f"the gradient of {broken} became NaN or infinite (loss "
                           f"{total.item()})")
        if problem is not None:
            if config.on_nonfinite == "stop" or state["skips"] >= config.max_skips:
                bar.close()
                raise TrainingError(
                    f"{problem} at iteration {state['iteration'] + 1}; stopped"
                    + (f" (after skipping {state['skips']} batches)" if state["skips"] else "")
                    + (f"; the last good checkpoint is kept in {run_dir}" if run_dir else "")
                    + ". Try a lower learning rate, gradient clipping (train.clip_grad) or "
                    + ("a larger train.max_skips." if config.on_nonfinite == "skip" else
                       "train.on_nonfinite = 'skip'."))
            state["skips"] += 1
            state["iteration"] += 1
            scheduler.step()
            bar.update(1)
            continue
        if config.clip_grad:
            nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad)
        optimizer.step()
        scheduler.step()
        state["iteration"] += 1
        running += total.item()
        seen += 1
        bar.update(1)
        if callback is not None:
            callback(state["iteration"], running / seen)
        it = state["iteration"]
        if it % config.eval_every == 0 or it == config.iterations:
            val_ll = float("nan")
            if val is not None:
                val_ll = validate()
            state["elapsed"] = time.perf_counter() - start
            state["rows"].append({"iteration": it, "train_loss": running / max(seen, 1),
                                  "val_log_likelihood": val_ll,
                                  "lr": optimizer.param_groups[0]["lr"],
                                  "elapsed_s": round(state["elapsed"], 3)})
            running, seen = 0.0, 0
            improved = val is None or val_ll > state["best_val"]
            if improved:
                state["best_val"], state["best_iteration"], state["stale"] = val_ll, it, 0
                save_best()
            else:
                state["stale"] += 1
            bar.set_postfix(loss=f"{state['rows'][-1]['train_loss']:.3f}",
                            val=f"{val_ll:.3f}", best=f"{state['best_val']:.3f}")
            if config.patience and state["stale"] >= config.patience:
                stopped_early = True
                save_checkpoint()
                break
            save_checkpoint()
    bar.close()
    summary = {"iterations": state["iteration"], "best_iteration": state["best_iteration"],
               "best_val_log_likelihood": state["best_val"] if val is not None else None,
               "final_train_loss": state["rows"][-1]["train_loss"] if state["rows"] else None,
               "skipped_batches": state["skips"], "stopped_early": stopped_early,
               "train_time_s": round(time.perf_counter() - start, 3),
               "parameters": int(sum(p.numel() for p in model.parameters())),
               **(summary_extra or {})}
    if writes:  # rank 0, last: metrics.json marks the run finished
        write_json(summary, run_dir / "metrics.json")
    distributed.barrier(ctx)  # every rank returns once the run directory is complete
    return summary


def _validation_index(val: TaskData, config: TrainConfig) -> torch.Tensor:
    """A fixed, sorted random subset of at most ``val_size`` validation pairs."""
    picker = torch.Generator().manual_seed(config.seed + 1)
    return torch.randperm(len(val), generator=picker)[: config.val_size].sort().values


__getattr__ = _compat.moved_names(__name__, {
    "FlatAdam": "flowbelief.runs.optimizer",
    "read_checkpoint": "flowbelief.files",
    "read_json": "flowbelief.files",
    "save_torch": "flowbelief.files",
    "write_json": "flowbelief.files",
})
