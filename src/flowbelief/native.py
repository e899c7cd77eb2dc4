"""Compiled kernels for the fused affine flow's density pass (``x -> z`` and its log-scales).

The paper's flow is tiny (2 features, MADEs with 4 hidden units, 10 blocks), so with one
tensor operation per layer its cost is almost all per-operation overhead: about 60
operations forward and backward per block. ``csrc/affine_flow.cpp`` runs the whole
``K``-block pass in one loop, vectorized across samples, with a hand-written backward
(tested against autograd of ``flowbelief.fused``'s tensor path, float32 and float64). No
library offers this: zuko, nflows and ``torch.compile`` all keep one kernel per layer and
per backward step.

The library is compiled on first use with the system's C++ compiler (about a second; no
PyTorch headers) into a per-user cache, keyed by the source, the flags and the CPU, and
written to a temporary file then renamed, so concurrent processes never load a half-written
file. Without a compiler, or with ``FLOWBELIEF_NATIVE=0``, everything takes the tensor path
(the same numbers); ``available()`` says which. Batches are split across
``torch.get_num_threads()`` threads (the kernels release the GIL).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx

__all__ = ["affine_flow_density", "available", "disabled", "supports"]

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "affine_flow.cpp"
_FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno",
          "-fno-trapping-math", "-fopenmp-simd"]
_MIN_TILES = 64
_lock = threading.Lock()
_state: dict = {}


def _cpu_signature() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((line for line in text.splitlines() if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def _cache_dir() -> Path:
    """``$FLOWBELIEF_CACHE``, else ``$XDG_CACHE_HOME/flowbelief/native`` (``~/.cache``)."""
    if os.environ.get("FLOWBELIEF_CACHE"):
        return Path(os.environ["FLOWBELIEF_CACHE"])
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "flowbelief" / "native"


def _build() -> ctypes.CDLL | None:
    """Compile (if not cached) and load the kernels; None where that cannot be done."""
    if os.environ.get("FLOWBELIEF_NATIVE", "1") == "0":
        return None
    compiler = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if compiler is None:
        log.warning("no C++ compiler found: the flow's density pass uses tensor operations")
        return None
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join([compiler, *_FLAGS]).encode()
                         + _cpu_signature().encode()).hexdigest()[:16]
    target = _cache_dir() / f"affine_flow-{key}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            handle, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
            os.close(handle)
            try:
                subprocess.run([compiler, *_FLAGS, str(_SOURCE), "-o", tmp], check=True,
                               capture_output=True, text=True, timeout=300)
                os.replace(tmp, target)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        library = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as error:
        detail = getattr(error, "stderr", "") or str(error)
        log.warning("could not build the flow kernels (%s): using tensor operations",
                    detail.strip().splitlines()[-1] if detail.strip() else error)
        return None
    pointer, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    for name in ("f32", "f64"):
        forward = getattr(library, f"flowbelief_forward_{name}")
        forward.restype = None
        forward.argtypes = [i64, i32, i32, i32, i32, ctypes.c_double] + [pointer] * 10 \
            + [i64, pointer, i64, i64, i64, pointer, pointer, pointer]
        backward = getattr(library, f"flowbelief_backward_{name}")
        backward.restype = None
        backward.argtypes = [i64, i32, i32, i32, i32, ctypes.c_double] + [pointer] * 11 \
            + [i64, i64] + [pointer] * 4
    limits = [ctypes.c_int() for _ in range(3)]
    library.flowbelief_limits(*[ctypes.byref(v) for v in limits])
    _state["limits"] = tuple(v.value for v in limits)
    _state["tile"] = library.flowbelief_tile()
    return library


def _library() -> ctypes.CDLL | None:
    if "library" not in _state:
        with _lock:
            if "library" not in _state:
                _state["library"] = _build()
    return _state["library"]


def available() -> bool:
    """Whether the compiled kernels are in use (built, loaded, not switched off)."""
    return _library() is not None


@contextmanager
def disabled() -> Iterator[None]:
    """Within this block, flows packed take the tensor path (for comparisons and tests)."""
    _state["off"] = _state.get("off", 0) + 1
    try:
        yield
    finally:
        _state["off"] -= 1


def supports(features: int, hidden: int, residual: int, dtype: torch.dtype,
             device: torch.device) -> bool:
    """Whether the kernels cover a flow of this size, dtype and device."""
    if device.type != "cpu" or dtype not in (torch.float32, torch.float64) \
            or _state.get("off"):
        return False
    if _library() is None:
        return False
    d_max, h_max, r_max = _state["limits"]
    return features <= d_max and hidden <= h_max and residual <= r_max


def _forget_pool() -> None:
    """After a fork: the parent's pool threads do not exist in the child."""
    _state.pop("pool", None)
    _state.pop("workers", None)


os.register_at_fork(after_in_child=_forget_pool)


def _split(tiles: int) -> list[tuple[int, int]]:
    """Contiguous tile ranges, one per thread, each of at least ``_MIN_TILES`` tiles (handing
    work to a thread costs about 0.1 ms, the kernels' time for 4,000 samples)."""
    parts = max(1, min(torch.get_num_threads(), tiles // _MIN_TILES))
    bounds = [tiles * i // parts for i in range(parts + 1)]
    return [(bounds[i], bounds[i + 1]) for i in range(parts) if bounds[i] < bounds[i + 1]]


def _run(call: Callable[..., None], ranges: list[tuple[int, ...]]) -> None:
    """``call(*args)`` for each tuple of ``ranges``, all but the last on pool threads."""
    if len(ranges) == 1:
        call(*ranges[0])
        return
    workers = len(ranges) - 1
    if _state.get("workers", 0) < workers:
        with _lock:
            _state["pool"] = ThreadPoolExecutor(max_workers=workers,
                                                thread_name_prefix="flowbelief-native")
            _state["workers"] = workers
    futures = [_state["pool"].submit(call, *r) for r in ranges[:-1]]
    call(*ranges[-1])
    for future in futures:
        future.result()


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


class _AffineFlowDensity(torch.autograd.Function):
    """``(x, hc, rc, mix, eb, xw, inner, outer, outer_b, ow, ob) -> (z, sum of log-scales)``."""

    @staticmethod
    def forward(ctx: FunctionCtx, x: Tensor, hc: Tensor, rc: Tensor, log_slope: float,
                *weights: Tensor) -> tuple[Tensor, Tensor]:
        library = _library()
        n, d = x.shape
        k, h = hc.shape[-2], hc.shape[-1]
        r = rc.shape[-2]
        tile = _state["tile"]
        tiles = (n + tile - 1) // tile
        fields = 2 * d + (2 * r + 1) * h
        keep = any(ctx.needs_input_grad)
        z = x.new_empty(n, d)
        ladj = x.new_empty(n)
        saved = x.new_empty(tiles, k, fields, tile) if keep else None
        kernel = library.flowbelief_forward_f32 if x.dtype == torch.float32 \
            else library.flowbelief_forward_f64
        hc_stride = 0 if hc.shape[0] == 1 else k * h
        rc_stride = 0 if rc.shape[0] == 1 else k * r * h
        args = (n, k, d, h, r, log_slope, *map(_ptr, weights), _ptr(x), _ptr(hc), hc_stride,
                _ptr(rc), rc_stride)
        tail = (_ptr(z), _ptr(ladj), _ptr(saved) if keep else None)
        _run(lambda begin, end: kernel(*args, begin, end, *tail), _split(tiles))
        if keep:
            ctx.save_for_backward(saved, *weights)
            ctx.shape = (n, d, k, h, r, log_slope, hc.shape[0], rc.shape[0])
        return z, ladj

    @staticmethod
    def backward(ctx: FunctionCtx, grad_z: Tensor | None, grad_ladj: Tensor | None):
        saved, *weights = ctx.saved_tensors
        n, d, k, h, r, log_slope, hc_rows, rc_rows = ctx.shape
        grad_z = saved.new_zeros(n, d) if grad_z is None else grad_z.contiguous()
        grad_ladj = saved.new_zeros(n) if grad_ladj is None else grad_ladj.contiguous()
        library = _library()
        ranges = _split(saved.shape[0])
        sizes = [w.numel() for w in weights]
        acc = saved.new_zeros(len(ranges), sum(sizes))
        need_x, need_hc, need_rc = ctx.needs_input_grad[:3]
        grad_x = saved.new_empty(n, d) if need_x else None
        grad_hc = saved.new_empty(n, k, h) if need_hc else None
        grad_rc = saved.new_empty(n, k, r, h) if need_rc and r else None
        kernel = library.flowbelief_backward_f32 if saved.dtype == torch.float32 \
            else library.flowbelief_backward_f64
        args = (n, k, d, h, r, log_slope, *map(_ptr, weights), _ptr(grad_z),
                _ptr(grad_ladj), _ptr(saved))
        outs = [None if t is None else _ptr(t) for t in (grad_x, grad_hc, grad_rc)]

        def call(index: int, begin: int, end: int) -> None:
            kernel(*args, begin, end, *outs, _ptr(acc[index]))
        _run(call, [(i, *span) for i, span in enumerate(ranges)])
        totals = acc.sum(0).split(sizes)
        grads = [g.view_as(w) if need else None
                 for g, w, need in zip(totals, weights, ctx.needs_input_grad[4:], strict=True)]
        if grad_hc is not None and hc_rows == 1 and n > 1:
            grad_hc = grad_hc.sum(0, keepdim=True)
        if grad_rc is not None and rc_rows == 1 and n > 1:
            grad_rc = grad_rc.sum(0, keepdim=True)
        return (grad_x, grad_hc, grad_rc, None, *grads)


def affine_flow_density(x: Tensor, hc: Tensor, rc: Tensor, weights: tuple[Tensor, ...],
                        log_slope: float) -> tuple[Tensor, Tensor]:
    """The fused affine flow's ``x -> z`` and summed log-scales, by the compiled kernels.

    Shapes: ``x [N, D]``; ``hc [N or 1, K, H]`` (each MADE's context term, biases in);
    ``rc [N or 1, K, R, H]`` (the residual blocks' context terms; ``R = 0``: zuko's MADE);
    ``weights``: ``mix [K, D, D]``, ``entry_bias [D]``, ``x_weight [K, H, D]``,
    ``inner, outer [K, R, H, H]``, ``outer_bias [K, R, H]``, ``out_weight [K, 2D, H]``,
    ``out_bias [K, 2D]`` (outputs ordered shifts, then raw log-scales), all contiguous, one
    dtype. Returns ``z [N, D]`` and ``[N]``; differentiable in every tensor but ``x``'s
    rows broadcast.
    """
    return _AffineFlowDensity.apply(x, hc, rc, log_slope, *weights)
