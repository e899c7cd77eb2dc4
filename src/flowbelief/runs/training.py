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

Training data may be a ``TaskData`` (in memory) or a ``StreamingTaskData`` (read from the
HDF5 file block by block with a bounded cache, which also chooses the batches' pairs).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowbelief.config import TrainConfig
from flowbelief.contract import Trainable
from flowbelief.data.blocks import StreamingTaskData
from flowbelief.data.hdf5 import atomic_path
from flowbelief.data.tasks import Batch, TaskData
from flowbelief.evaluation.scoring import target_log_prob
from flowbelief.runs import distributed

__all__ = ["TrainingError", "adam", "fit", "read_checkpoint", "read_json", "save_torch",
           "write_json"]

CHECKPOINT_FORMAT = "flowbelief-checkpoint"
CHECKPOINT_VERSION = 1
CHECKSUM = "sha256"  # the key under which torch and JSON files carry their content digest
LOG_FIELDS = ("iteration", "train_loss", "val_log_likelihood", "lr", "elapsed_s")


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. the loss became NaN); the last good checkpoint is kept."""


def _feed(digest: object, value: object) -> None:
    """Feed ``value`` (nested dicts, lists, tensors, plain scalars) into a hash, canonically."""
    if isinstance(value, torch.Tensor):
        flat = torch.empty(value.numel(), dtype=value.dtype).copy_(value.detach().reshape(-1))
        digest.update(f"T{value.dtype}{tuple(value.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}".encode())
        for key, item in value.items():
            _feed(digest, key)
            _feed(digest, item)
    elif isinstance(value, list | tuple):
        digest.update(f"{type(value).__name__[0]}{len(value)}".encode())
        for item in value:
            _feed(digest, item)
    else:
        digest.update(f"{type(value).__name__}:{value!r};".encode())


def _content_digest(data: dict) -> str:
    """SHA-256 of a checkpoint's contents (every tensor's bytes, every value), ignoring
    its own ``sha256`` entry."""
    digest = hashlib.sha256()
    _feed(digest, {k: v for k, v in data.items() if k != CHECKSUM})
    return digest.hexdigest()


def _damaged_checksum(data: dict) -> bool:
    """Whether a file without a ``sha256`` entry has one under a damaged name.

    Files written before checksums were added have none and are read unverified; a bit
    flip in the entry's name must not pass for such a file.
    """
    return any(isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v) for v in data.values())


def write_json(data: dict, path: Path) -> Path:
    """Write ``data`` as indented JSON with a ``sha256`` of its contents, atomically."""
    body = {k: v for k, v in data.items() if k != CHECKSUM}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**body, CHECKSUM: digest}, indent=2, sort_keys=True) + "\n")
    return path


def read_json(path: Path) -> dict:
    """Read a JSON object written by ``write_json`` and check its ``sha256``.

    Raises:
        ValueError: the file is missing, not JSON, or its contents do not match their
            checksum; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    try:
        data = json.loads(path.read_bytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    expected = data.pop(CHECKSUM, None)
    if expected is not None and hashlib.sha256(
            json.dumps(data, sort_keys=True).encode()).hexdigest() != expected:
        raise ValueError(f"{path}: corrupted (its contents do not match their sha256 checksum)")
    if expected is None and _damaged_checksum(data):
        raise ValueError(f"{path}: corrupted (its sha256 entry is damaged)")
    return data


def save_torch(data: dict, path: Path) -> Path:
    """``torch.save`` ``data`` with a ``sha256`` of its contents to a temporary file, then
    rename (never a half-written file; ``read_checkpoint`` detects later corruption)."""
    with atomic_path(path) as tmp:
        torch.save({**data, CHECKSUM: _content_digest(data)}, tmp)
    return path


def read_checkpoint(path: Path) -> dict:
    """Load a checkpoint with weights-only deserialization (no code runs from the file) and
    verify its ``sha256`` (torch's loader does not check the archive's CRCs).

    Files written before checksums were added carry none and are read unverified.

    Raises:
        TrainingError: the file is missing, truncated, corrupted or not a flowbelief
            checkpoint; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise TrainingError(f"{path}: no such checkpoint")
    try:
        with warnings.catch_warnings():  # a damaged file can make torch warn before it fails
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means a bad file
        text = str(error).strip().splitlines()
        raise TrainingError(f"{path}: not a readable checkpoint ({type(error).__name__}: "
                            f"{text[0][:200] if text else ''})") from None
    if not isinstance(data, dict) or "format" not in data:
        raise TrainingError(f"{path}: not a flowbelief checkpoint")
    expected = data.pop(CHECKSUM, None)
    if expected is not None and _content_digest(data) != expected:
        raise TrainingError(f"{path}: corrupted (its contents do not match their sha256 "
                            "checksum)")
    if expected is None and _damaged_checksum(data):
        raise TrainingError(f"{path}: corrupted (its sha256 entry is damaged)")
    return data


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


class FlatAdam(torch.optim.Adam):
    """Adam (default betas) over all of a model's trainable parameters as one flat buffer.

    The parameters and their gradients become views into two contiguous tensors, so a step
    is one fused kernel over one tensor: the same element-wise algorithm as per-parameter
    Adam (tested), without its per-tensor cost (about 1.5 ms a step for the ~200 tensors of
    the published flow). Gradients are zeroed in place, never set to None, so the views
    stay valid; a parameter that gets no gradient in a step takes a zero one (per-parameter
    Adam would skip it). Make it after moving the model to its device. ``load_state_dict``
    also takes a per-parameter Adam's state of the same model (earlier checkpoints).
    """

    def __init__(self, model: nn.Module, lr: float) -> None:
        params = [p for p in model.parameters() if p.requires_grad]
        self.sizes = [p.numel() for p in params]
        flat = torch.cat([p.detach().reshape(-1) for p in params]) if params \
            else torch.zeros(0)
        grad = torch.zeros_like(flat)
        offset = 0
        with torch.no_grad():
            for p, n in zip(params, self.sizes, strict=True):
                p.set_(flat.untyped_storage(), offset, p.shape)
                p.grad = grad[offset:offset + n].view(p.shape)
                offset += n
        self.flat = nn.Parameter(flat)
        self.flat.grad = grad
        super().__init__([self.flat], lr=lr, fused=True)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Zero every gradient in place (``set_to_none`` is ignored: see the class)."""
        self.flat.grad.zero_()

    def load_state_dict(self, state_dict: dict) -> None:
        groups = state_dict["param_groups"]
        ids = [i for group in groups for i in group["params"]]
        if len(ids) == 1 or len(ids) != len(self.sizes):
            super().load_state_dict(state_dict)
            return
        # a per-parameter Adam's state: the same moments, concatenated in parameter order
        states = state_dict["state"]
        steps = {float(states[i]["step"]) for i in ids if i in states}
        moments = {}
        for key in ("exp_avg", "exp_avg_sq"):
            moments[key] = torch.cat([
                states[i][key].reshape(-1) if i in states else torch.zeros(n)
                for i, n in zip(ids, self.sizes, strict=True)]).to(self.flat)
        flat_state = {"step": torch.tensor(max(steps), dtype=torch.float32), **moments} \
            if steps else {}
        super().load_state_dict({"state": {0: flat_state} if flat_state else {},
                                 "param_groups": [{**groups[0], "params": [0]}]})


def adam(model: nn.Module, lr: float) -> FlatAdam:
    """The optimizer of ``fit``: ``FlatAdam`` (Adam, default betas, one fused step)."""
    return FlatAdam(model, lr)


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
    train: TaskData | StreamingTaskData,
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
        if isinstance(train, StreamingTaskData):
            index = train.sample(config.batch_size, state["iteration"], generator,
                                 seed=config.seed)
        else:
            index = torch.randint(len(train), (config.batch_size,), generator=generator)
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

