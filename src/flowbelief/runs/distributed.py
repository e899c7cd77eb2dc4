"""Data-parallel training across processes with ``torch.distributed``.

``flowbelief train`` started by ``torchrun`` (which sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``) trains one model on ``WORLD_SIZE``
processes. Every rank draws the *same* global batch index from the shared seeded generator,
keeps its slice ``index[rank::world_size]``, computes the sum of its pairs' losses divided by
the global batch size, and the gradients are summed across ranks: the step is the one
process' step on the whole batch, up to floating-point summation order. Rank 0 alone
writes files and shows the progress bar; the others wait at barriers.

The backend follows the device: ``gloo`` on CPU, ``nccl`` on CUDA (each rank on
``cuda:LOCAL_RANK``).

A rank that stops answering (frozen, hung, ended) ends the job: the process group's timeout
is ``$FLOWBELIEF_DIST_TIMEOUT`` seconds (``DEFAULT_TIMEOUT_S`` = 180 without it, at most
``MAX_TIMEOUT_S``); a collective that gives up (gloo's timeout, a closed connection) is
followed by a roll call in the rendezvous store of at most ``min(timeout, 30 s)``, and the
rank raises ``TrainingError`` naming the ranks that did not answer. A ``Watchdog`` thread
ends the process (exit 1, the same kind of line) if a collective has neither returned nor
failed ``timeout + min(timeout, 30 s)`` after it began, so every rank ends within
``timeout + 2 min(timeout, 30 s)`` of the last answer it had.
"""

from __future__ import annotations

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "MAX_TIMEOUT_S",
    "TIMEOUT_VARIABLE",
    "Context",
    "RollCall",
    "Watchdog",
    "all_reduce_gradients",
    "all_reduce_sum",
    "barrier",
    "broadcast_parameters",
    "context",
    "shutdown",
    "timeout",
]

import contextlib
import math
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta

import torch
from torch import distributed as dist
from torch import nn

from flowbelief.errors import TrainingError
from flowbelief.schema import ConfigError

TIMEOUT_VARIABLE = "FLOWBELIEF_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 180
MAX_TIMEOUT_S = 86400
MAX_GRACE_S = 30


@dataclass(frozen=True)
class Context:
    """Where this process stands: ``rank`` of ``world_size`` (1: no distribution)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        """Whether more than one process trains."""
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Whether this process writes files and talks to the user (rank 0)."""
        return self.rank == 0

    def device(self, kind: str) -> torch.device:
        """The device of this rank for ``kind`` (``cpu`` or ``cuda``)."""
        if kind == "cuda":
            return torch.device("cuda", self.local_rank if self.distributed else 0)
        return torch.device(kind)

    def shard(self, index: torch.Tensor) -> torch.Tensor:
        """This rank's part ``index[rank::world_size]`` of a global index ``[B]``."""
        return index[self.rank::self.world_size] if self.distributed else index


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    try:
        return int(value) if value else default
    except ValueError:
        raise RuntimeError(f"environment variable {name}={value!r} is not an integer") from None


def timeout() -> timedelta:
    """The process group's timeout: ``$FLOWBELIEF_DIST_TIMEOUT`` seconds, else 180 s.

    Raises:
        ConfigError: the variable is not a number of seconds in ``(0, MAX_TIMEOUT_S]``.
    """
    text = os.environ.get(TIMEOUT_VARIABLE, "").strip()
    if not text:
        return timedelta(seconds=DEFAULT_TIMEOUT_S)
    try:
        seconds = float(text)
    except ValueError:
        seconds = math.nan
    if not 0 < seconds <= MAX_TIMEOUT_S:  # NaN fails too
        raise ConfigError(f"environment variable {TIMEOUT_VARIABLE}={text!r}: the distributed "
                          f"timeout is a number of seconds in (0, {MAX_TIMEOUT_S}]")
    return timedelta(seconds=seconds)


def _grace(timeout_s: float) -> float:
    """How long a roll call waits for the other ranks, and the watchdog beyond the timeout."""
    return min(timeout_s, MAX_GRACE_S)


def _who(missing: list[int]) -> str:
    """``rank 1 stopped answering`` (or several ranks, or none)."""
    if not missing:
        return "every rank answered the roll call"
    if len(missing) == 1:
        return f"rank {missing[0]} stopped answering"
    return "ranks " + ", ".join(map(str, missing)) + " stopped answering"


def _listening(where: str, seconds: float) -> bool:
    """Whether something accepts TCP connections at ``host:port`` (a frozen process' socket
    still does; an ended one's does not). Asked before the store, whose client logs a C++
    backtrace for a closed connection."""
    host, _, port = where.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=seconds):
            return True
    except (OSError, ValueError):
        return False


class RollCall:
    """After a failed collective: which ranks still answer, through the rendezvous store.

    Each rank that calls it sets its key and waits at most ``grace_s`` for the others';
    a frozen or ended rank never sets its own.
    """

    def __init__(self, store: dist.Store, rank: int, world_size: int, grace_s: float) -> None:
        self.store = dist.PrefixStore("flowbelief/answering", store)
        self.rank, self.world_size, self.grace_s = rank, world_size, grace_s

    def __call__(self) -> str:
        """Which ranks stopped answering, in words."""
        where = f"{os.environ.get('MASTER_ADDR', '?')}:{os.environ.get('MASTER_PORT', '?')}"
        if not _listening(where, self.grace_s):
            return (f"the rendezvous store at {where} has ended (rank 0 or torchrun's agent "
                    "held it)")
        try:
            self.store.set_timeout(timedelta(seconds=self.grace_s))
            self.store.set(str(self.rank), "1")
            deadline = time.monotonic() + self.grace_s
            while True:
                missing = [r for r in range(self.world_size)
                           if not self.store.check([str(r)])]
                if not missing or time.monotonic() >= deadline:
                    return _who(missing)
                time.sleep(0.05)
        except RuntimeError:  # the store's host (rank 0, or torchrun's agent) is frozen
            return (f"the rendezvous store at {where} does not answer either (rank 0 or "
                    "torchrun's agent holds it)")


class Watchdog:
    """Ends this process when a collective waits past the timeout and its grace.

    ``watch(op)`` marks a collective as running; a daemon thread checks it, and once it has
    run ``timeout_s + grace_s`` (the backend neither returned nor failed) writes one
    ``Error:`` line (naming the ranks ``roll_call`` finds silent) and exits with status 1:
    a call blocked in the backend cannot be interrupted from Python.
    """

    def __init__(self, rank: int, timeout_s: float, grace_s: float | None = None,
                 roll_call: Callable[[], str] | None = None) -> None:
        self.rank, self.timeout_s = rank, timeout_s
        self.grace_s = _grace(timeout_s) if grace_s is None else grace_s
        self.roll_call = roll_call
        self._pending: tuple[str, float] | None = None
        # one report of a stall: the watchdog's, or the failed call's, whichever comes first
        self._reporting = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @contextlib.contextmanager
    def watch(self, op: str) -> Iterator[None]:
        """Mark the collective ``op`` as running for the block."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="flowbelief-watchdog",
                                            daemon=True)
            self._thread.start()
        self._pending = (op, time.monotonic())
        try:
            yield
        finally:
            self._pending = None

    def stalled(self, op: str, error: BaseException, waited_s: float) -> TrainingError:
        """The error for a collective ``op`` that failed after ``waited_s`` seconds (where the
        watchdog is already reporting the stall, it waits for it to end the process)."""
        if not self._reporting.acquire(blocking=False):
            threading.Event().wait()  # the watchdog's os._exit ends this thread too
        who = self.roll_call() if self.roll_call is not None else "the silent ranks are unknown"
        detail = _first_line(error)
        return TrainingError(
            f"{who}: rank {self.rank}'s {op} gave up after {waited_s:.1f} s ({detail}; "
            f"distributed timeout {self.timeout_s:g} s, {TIMEOUT_VARIABLE}); the job ends")

    def close(self) -> None:
        """Stop the thread."""
        self._stop.set()

    def _run(self) -> None:
        poll = min(1.0, self.timeout_s / 4)
        while not self._stop.wait(poll):
            pending = self._pending
            if pending is None:
                continue
            op, since = pending
            waited = time.monotonic() - since
            if waited > self.timeout_s + self.grace_s and self._pending is pending:
                self._end(op, waited)

    def _end(self, op: str, waited: float) -> None:
        if not self._reporting.acquire(blocking=False):
            return  # the call failed meanwhile, and its error is the one report
        who = self.roll_call() if self.roll_call is not None else "the silent ranks are unknown"
        sys.stderr.write(f"Error: rank {self.rank} waited {waited:.1f} s in {op}, past the "
                         f"distributed timeout ({self.timeout_s:g} s, {TIMEOUT_VARIABLE}); "
                         f"{who}; the job ends\n")
        sys.stderr.flush()
        os._exit(1)


def _first_line(error: BaseException) -> str:
    """The first line of ``error``'s message without the backend's ``[file:line]`` prefix."""
    lines = str(error).strip().splitlines()
    text = re.sub(r"^\[[^\]]*\]\s*", "", lines[0]) if lines else ""
    return text or type(error).__name__


_watchdog: Watchdog | None = None  # set when this module joined the process group


def _collective(op: str, call: Callable[[], object]) -> None:
    """Run the collective ``call``, watched; a failure names the ranks that stopped
    answering (a group this module did not join runs unwatched)."""
    watchdog = _watchdog
    if watchdog is None:
        call()
        return
    start = time.monotonic()
    try:
        with watchdog.watch(op):
            call()
    except RuntimeError as error:  # gloo: timed out, or the connection to a peer closed
        raise watchdog.stalled(op, error, time.monotonic() - start) from error


def _join(backend: str, rank: int, world_size: int) -> None:
    """Join the process group through ``env://`` with the stated timeout and a watchdog."""
    global _watchdog
    limit = timeout()
    store, rank, world_size = next(dist.rendezvous("env://", rank, world_size, timeout=limit))
    store.set_timeout(limit)
    dist.init_process_group(backend=backend, store=dist.PrefixStore("default_pg", store),
                            rank=rank, world_size=world_size, timeout=limit)
    seconds = limit.total_seconds()
    _watchdog = Watchdog(rank, seconds,
                         roll_call=RollCall(store, rank, world_size, _grace(seconds)))


def context(device: str = "cpu") -> Context:
    """This process' ``Context``, joining the process group on first use under ``torchrun``.

    Without ``WORLD_SIZE > 1`` in the environment (a plain ``python`` or ``flowbelief``
    start) nothing is initialized and the context is ``rank 0 of 1``.

    Args:
        device: ``cpu`` (backend gloo) or ``cuda`` (backend nccl).

    Raises:
        RuntimeError: ``cuda`` asked for but unavailable, or fewer GPUs than local ranks.
        ConfigError: a bad ``$FLOWBELIEF_DIST_TIMEOUT`` (see ``timeout``).
    """
    world_size = _env_int("WORLD_SIZE", 1)
    if world_size <= 1:
        return Context()
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("train.device is 'cuda' but no CUDA device is available")
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(f"local rank {local_rank} has no GPU: this node has "
                               f"{torch.cuda.device_count()}; start at most that many "
                               "processes per node")
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        _join("nccl" if device == "cuda" else "gloo", rank, world_size)
    elif dist.get_backend() != ("nccl" if device == "cuda" else "gloo"):
        raise RuntimeError(f"the process group uses {dist.get_backend()}, which does not "
                           f"fit train.device = {device!r}")
    return Context(rank=rank, world_size=world_size, local_rank=local_rank)


def barrier(ctx: Context) -> None:
    """Wait for every rank (no-op on one process)."""
    if ctx.distributed:
        _collective("barrier", dist.barrier)


def all_reduce_gradients(model: nn.Module, ctx: Context) -> None:
    """Sum every parameter's gradient across ranks, in one flat buffer.

    A parameter without a gradient on this rank contributes zeros (and receives the sum),
    so every rank runs the same collective whatever its batch touched.
    """
    if not ctx.distributed:
        return
    params = [p for p in model.parameters() if p.requires_grad]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    _collective("all_reduce", lambda: dist.all_reduce(flat, op=dist.ReduceOp.SUM))
    offset = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            summed = flat[offset:offset + n].view_as(p)
            if p.grad is None:
                p.grad = summed.clone()
            else:  # in place: the gradient may be a view into the optimizer's flat buffer
                p.grad.copy_(summed)
            offset += n


def all_reduce_sum(values: torch.Tensor, ctx: Context) -> torch.Tensor:
    """``values`` summed across ranks (float64 on the rank's device; a copy)."""
    values = values.detach().double().clone()
    if ctx.distributed:
        _collective("all_reduce", lambda: dist.all_reduce(values, op=dist.ReduceOp.SUM))
    return values


def broadcast_parameters(model: nn.Module, ctx: Context) -> None:
    """Give every rank rank 0's parameters and buffers."""
    if not ctx.distributed:
        return
    with torch.no_grad():
        for tensor in list(model.parameters()) + list(model.buffers()):
            _collective("broadcast", lambda t=tensor: dist.broadcast(t.data, src=0))


def shutdown() -> None:
    """Leave the process group (if one was joined) and stop its watchdog."""
    global _watchdog
    if _watchdog is not None:
        _watchdog.close()
        _watchdog = None
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
