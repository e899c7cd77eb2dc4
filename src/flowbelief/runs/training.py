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

Under ``torchrun`` (see ``flowbelief.runs.distributed``) every rank draws the same global batch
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
from tqdm import tqdm

from flowbelief.config import TrainConfig
from flowbelief.contract import Trainable
from flowbelief.data.source import BatchSource
from flowbelief.data.tasks import Batch, TaskData
from flowbelief.errors import TrainingError
from flowbelief.evaluation.scoring import target_log_prob
from flowbelief.files import atomic_path, read_checkpoint, save_torch, write_json
from flowbelief.runs import distributed
from flowbelief.runs.binding import check_key
from flowbelief.runs.optimizer import adam

CHECKPOINT_FORMAT = "flowbelief-checkpoint"
CHECKPOINT_VERSION = 1
LOG_FIELDS = ("iteration", "train_loss", "val_log_likelihood", "lr", "elapsed_s", "it_per_s")


def training_loss(model: Trainable, batch: Batch) -> torch.Tensor:
    """The scalar loss of one batch: the model's ``training_loss`` (the contract's)."""
    return model.training_loss(batch)


def _nonfinite_gradient(model: nn.Module, flat: torch.Tensor | None = None) -> str | None:
    """The name of the first parameter whose gradient has a NaN or infinite entry.

    One check over all gradients first: ``flat``, the optimizer's one buffer that holds
    every gradient (``FlatAdam.flat.grad``), or else a fused norm over them (NaN or
    infinite if any entry is); the per-parameter search, about 6 us per tensor, runs only
    when that check fails.
    """
    if flat is not None:
        if bool(torch.isfinite(flat).all()):
            return None
    else:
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
    run_key: str | None = None,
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
        run_key: the run's key (``flowbelief.runs.binding.run_key``): stored in
            ``model.pt`` and ``checkpoint.pt``, and a checkpoint resumed from must carry it
            (None: not stored, not checked).

    Returns:
        The training summary (also ``run_dir/metrics.json``).

    Raises:
        TrainingError: a non-finite loss or gradient (with ``on_nonfinite = "stop"``, or
            after ``max_skips`` skipped batches) or a bad checkpoint. Nothing non-finite is
            ever applied to the weights, so the checkpoints on disk stay good.
    """
    trainer = _Trainer(model, config, run_dir, model_extra, run_key)
    if resume:
        trainer.resume()
    val_index = None if val is None else _validation_index(val, config)
    state = trainer.state
    model.train()
    bar = tqdm(total=config.iterations, initial=state["iteration"], desc="train", unit="it",
               disable=not (progress and trainer.ctx.main) or None, file=sys.stderr,
               dynamic_ncols=True)
    start = time.perf_counter() - state["elapsed"]
    cpu = _CpuClock(state)
    running, seen = 0.0, 0
    stopped_early = False
    while state["iteration"] < config.iterations:
        loss, problem = trainer.step(train)
        if problem is not None:
            try:
                trainer.skip(problem)
            except TrainingError:
                bar.close()
                raise
            bar.update(1)
            continue
        running += loss
        seen += 1
        bar.update(1)
        if callback is not None:
            callback(state["iteration"], running / seen)
        it = state["iteration"]
        evaluate = it % config.eval_every == 0 or it == config.iterations
        if evaluate or it % config.log_every == 0:
            val_ll = trainer.validate(val, val_index) if evaluate else None
            state["elapsed"] = time.perf_counter() - start
            cpu.update()
            trainer.log(running / max(seen, 1), seen, val_ll)
            running, seen = 0.0, 0
            if evaluate:
                trainer.record(val_ll, val is None)
                bar.set_postfix(loss=f"{state['rows'][-1]['train_loss']:.3f}",
                                val=f"{val_ll:.3f}", best=f"{state['best_val']:.3f}")
                trainer.save_checkpoint()
                if config.patience and state["stale"] >= config.patience:
                    stopped_early = True
                    break
    bar.close()
    trainer.close()
    summary = {"iterations": state["iteration"], "best_iteration": state["best_iteration"],
               "best_val_log_likelihood": state["best_val"] if val is not None else None,
               "final_train_loss": state["rows"][-1]["train_loss"] if state["rows"] else None,
               "skipped_batches": state["skips"], "stopped_early": stopped_early,
               "train_time_s": round(time.perf_counter() - start, 3),
               "train_cpu_time_s": cpu.total(),
               "parameters": int(sum(p.numel() for p in model.parameters())),
               **(summary_extra or {})}
    if trainer.writes:  # rank 0, last: metrics.json marks the run finished
        write_json(summary, trainer.run_dir / "metrics.json")
    distributed.barrier(trainer.ctx)  # every rank returns once the run directory is complete
    return summary


class _Trainer:
    """The steps of ``fit``: set-up (devices, seeds, optimizer), resuming, one optimizer
    step with the non-finite policy, validation, the best model and checkpoints.

    ``state`` (checkpointed): ``iteration``, ``best_val``, ``best_iteration``, ``rows`` (the
    loss log), ``skips``, ``stale`` (evaluations without improvement), ``elapsed`` (wall
    clock) and ``cpu_elapsed`` (the process's CPU time; None when resumed from a checkpoint
    that did not record it).
    """

    def __init__(self, model: Trainable, config: TrainConfig, run_dir: str | Path | None,
                 model_extra: dict | None, run_key: str | None = None) -> None:
        if config.device == "cuda" and not torch.cuda.is_available():
            raise TrainingError("train.device is 'cuda' but no CUDA device is available")
        self.ctx = distributed.context(config.device)
        if config.batch_size < self.ctx.world_size:
            raise TrainingError(f"train.batch_size = {config.batch_size} is smaller than the "
                                f"{self.ctx.world_size} processes; every rank needs a share")
        self.model, self.config, self.model_extra = model, config, model_extra or {}
        self.run_key = run_key
        if run_key is not None:
            self.model_extra = {**self.model_extra, "run_key": run_key}
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.device = self.ctx.device(config.device)
        self.writes = self.run_dir is not None and self.ctx.main
        self.board = None
        if config.tensorboard and self.writes:
            try:
                # optional: tensorboard is loaded only when asked for
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise TrainingError("train.tensorboard needs the tensorboard package "
                                    "(pip install tensorboard, or flowbelief[tensorboard])"
                                    ) from None
            self.board = SummaryWriter(str(self.run_dir / "tensorboard"))
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        model.to(self.device)
        distributed.broadcast_parameters(model, self.ctx)
        self.optimizer = adam(model, config.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: _lr_factor(config, s))
        self.state = {"iteration": 0, "best_val": -math.inf, "best_iteration": 0, "rows": [],
                      "skips": 0, "stale": 0, "elapsed": 0.0, "cpu_elapsed": 0.0}
        self.checkpoint_path = self.run_dir / "checkpoint.pt" if self.run_dir else None

    def resume(self) -> None:
        """Continue from ``run_dir/checkpoint.pt``: weights, optimizer, schedule, RNGs and
        state, after checking that it is this run's (its format, training configuration and
        run key).

        Raises:
            TrainingError: no checkpoint, or one of another format or configuration.
            flowbelief.runs.binding.ForeignFile: another run's checkpoint (its run key).
        """
        path = self.checkpoint_path
        if path is None or not path.exists():
            raise TrainingError(f"nothing to resume: {path} does not exist")
        data = read_checkpoint(path)
        if data.get("format") != CHECKPOINT_FORMAT:
            raise TrainingError(f"{path}: not a training checkpoint")
        if data.get("version") != CHECKPOINT_VERSION:
            raise TrainingError(f"{path}: checkpoint format version {data.get('version')}, "
                                f"this flowbelief resumes version {CHECKPOINT_VERSION}; start "
                                "the run anew (--force)")
        check_key(path, data, self.run_key)
        if data.get("train_config") != asdict(self.config):
            raise TrainingError(f"{path}: the training configuration differs from the "
                                "checkpoint's; use the run's own config.toml or start anew")
        self.model.load_state_dict(data["model"])
        self.optimizer.load_state_dict(data["optimizer"])
        self.scheduler.load_state_dict(data["scheduler"])
        self.generator.set_state(data["generator"])
        torch.set_rng_state(data["torch_rng"])
        self.state = {"cpu_elapsed": None, **data["state"]}  # older checkpoints lack it

    def step(self, train: BatchSource) -> tuple[float, str | None]:
        """One optimizer step on the next batch of ``train``.

        Returns:
            The global batch loss and None; or, where the loss or a summed gradient is not
            finite, the loss and the problem (nothing is applied to the weights).
        """
        config, ctx, model = self.config, self.ctx, self.model
        index = train.draw(config.batch_size, self.state["iteration"], self.generator,
                           seed=config.seed)
        local = ctx.shard(index)
        batch = train.batch(local).to(self.device)
        loss = training_loss(model, batch)
        if ctx.distributed:
            # this rank's share of the global mean; the gradients are summed below
            loss = loss * (len(local) / config.batch_size)
            total = distributed.all_reduce_sum(loss, ctx)
        else:
            total = loss
        self.optimizer.zero_grad()
        if not torch.isfinite(total):  # the global loss: every rank sees the same value
            return total.item(), f"the training loss became {total.item()}"
        loss.backward()
        distributed.all_reduce_gradients(model, ctx)
        broken = _nonfinite_gradient(model, self.optimizer.flat.grad)  # the summed ones
        if ctx.distributed:
            # the ranks agree on the summed gradients; a flag they sum makes sure they stop
            # or skip together whatever a collective's rounding did
            flag = torch.tensor([0.0 if broken is None else 1.0], device=self.device)
            if distributed.all_reduce_sum(flag, ctx).item() > 0 and broken is None:
                broken = "a parameter on another process"
        if broken is not None:
            return total.item(), (f"the gradient of {broken} became NaN or infinite (loss "
                                  f"{total.item()})")
        if config.clip_grad:
            nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad)
        self.optimizer.step()
        self.scheduler.step()
        self.state["iteration"] += 1
        return total.item(), None

    def skip(self, problem: str) -> None:
        """The non-finite policy: count the batch as skipped, or stop.

        Raises:
            TrainingError: with ``on_nonfinite = "stop"``, or after ``max_skips`` skips.
        """
        config, state = self.config, self.state
        if config.on_nonfinite == "stop" or state["skips"] >= config.max_skips:
            raise TrainingError(
                f"{problem} at iteration {state['iteration'] + 1}; stopped"
                + (f" (after skipping {state['skips']} batches)" if state["skips"] else "")
                + (f"; the last good checkpoint is kept in {self.run_dir}" if self.run_dir
                   else "")
                + ". Try a lower learning rate, gradient clipping (train.clip_grad) or "
                + ("a larger train.max_skips." if config.on_nonfinite == "skip" else
                   "train.on_nonfinite = 'skip'."))
        state["skips"] += 1
        state["iteration"] += 1
        self.scheduler.step()

    def validate(self, val: TaskData | None, index: torch.Tensor | None) -> float:
        """The mean validation log-likelihood (nats) over ``index`` (NaN without ``val``),
        summed over the ranks."""
        if val is None:
            return float("nan")
        model, ctx = self.model, self.ctx

        def predict(batch: Batch) -> torch.distributions.Distribution:
            return model.predict(batch.to(self.device))

        model.eval()
        try:
            if not ctx.distributed:
                return float(target_log_prob(predict, val, index).mean())
            share = ctx.shard(index)
            values = target_log_prob(predict, val, share) if len(share) else np.zeros(0)
            total = distributed.all_reduce_sum(
                torch.tensor([values.sum(), values.size], device=self.device), ctx)
            return float(total[0] / total[1])
        finally:
            model.train()

    def log(self, train_loss: float, steps: int, val_ll: float | None) -> None:
        """A row of the loss log: the mean training loss of the last ``steps`` steps, the
        validation log-likelihood (where it ran), the learning rate and the speed."""
        state, it = self.state, self.state["iteration"]
        previous = state["rows"][-1]["elapsed_s"] if state["rows"] else 0.0
        spent = state["elapsed"] - previous
        row = {"iteration": it, "train_loss": train_loss,
               "val_log_likelihood": val_ll,  # None (an empty cell) between validations
               "lr": self.optimizer.param_groups[0]["lr"],
               "elapsed_s": round(state["elapsed"], 3),
               "it_per_s": round(steps / spent, 2) if spent > 0 else None}
        state["rows"].append(row)
        if self.board is not None:
            self.board.add_scalar("train/loss", train_loss, it)
            self.board.add_scalar("train/lr", row["lr"], it)
            if val_ll is not None:
                self.board.add_scalar("val/log_likelihood", val_ll, it)
            if row["it_per_s"] is not None:
                self.board.add_scalar("train/iterations_per_s", row["it_per_s"], it)

    def close(self) -> None:
        """Flush and close the TensorBoard log (where there is one)."""
        if self.board is not None:
            self.board.close()
            self.board = None

    def record(self, val_ll: float, always_best: bool) -> None:
        """After a validation: save the model as the best one if it improved."""
        state, it = self.state, self.state["iteration"]
        if always_best or val_ll > state["best_val"]:
            state["best_val"], state["best_iteration"], state["stale"] = val_ll, it, 0
            if self.writes:
                save_torch({**self.model.checkpoint(), **self.model_extra},
                           self.run_dir / "model.pt")
        else:
            state["stale"] += 1

    def save_checkpoint(self) -> None:
        """Everything to resume (rank 0, with a run directory), and the loss log."""
        if self.checkpoint_path is None or not self.writes:
            return
        save_torch({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                    "train_config": asdict(self.config), "model": self.model.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "scheduler": self.scheduler.state_dict(),
                    "generator": self.generator.get_state(),
                    "torch_rng": torch.get_rng_state(), "state": self.state,
                    **({} if self.run_key is None else {"run_key": self.run_key})},
                   self.checkpoint_path)
        _write_log(self.state["rows"], self.run_dir / "loss.csv")


class _CpuClock:
    """The process's CPU time spent training (all its threads: core-seconds), carried
    across resumes in ``state["cpu_elapsed"]``. Unlike the wall clock it does not count time
    spent waiting for a core that another process holds, or stopped (SIGSTOP)."""

    def __init__(self, state: dict) -> None:
        self.state = state
        known = state.get("cpu_elapsed")
        self.start = None if known is None else time.process_time() - known

    def update(self) -> None:
        if self.start is not None:
            self.state["cpu_elapsed"] = time.process_time() - self.start

    def total(self) -> float | None:
        """Seconds of CPU time, or None where a resumed checkpoint did not record it."""
        self.update()
        return None if self.start is None else round(self.state["cpu_elapsed"], 3)


def _validation_index(val: TaskData, config: TrainConfig) -> torch.Tensor:
    """A fixed, sorted random subset of at most ``val_size`` validation pairs."""
    picker = torch.Generator().manual_seed(config.seed + 1)
    return torch.randperm(len(val), generator=picker)[: config.val_size].sort().values
