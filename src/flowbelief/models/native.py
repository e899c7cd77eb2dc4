"""Compiled kernels for the two hot spots of training and scoring the paper's models.

- ``affine_flow_density``: the fused affine flow's density pass (``x -> z`` and its
  log-scales), ``csrc/affine_flow.cpp``. The paper's flow is tiny (2 features, MADEs with 4
  hidden units, 10 blocks), so with one tensor operation per layer its cost is almost all
  per-operation overhead, about 60 operations forward and backward per block. The kernel
  runs the whole ``K``-block pass in one loop, for either MADE.
- ``affine_flow_inverse``: its inverse pass (``z -> x``, sampling; no gradients), the
  same loop run backwards, each MADE's first pass once per context.
- ``recurrent_last``: a one-layer RNN, GRU or LSTM over padded histories, read at each
  row's last step, ``csrc/recurrent.cpp`` (PyTorch's equations and weight layout). With 4
  hidden units PyTorch's per-step kernels are overhead too (and the GRU and RNN have no
  fused CPU kernel); here rows are sorted by length into tiles, each run only to its own
  longest row.

Both are vectorized across samples (tiles of 64) and have hand-written backward passes,
tested against autograd of the tensor paths they replace (float32 and float64, gradients
included). No library offers this: zuko, nflows and ``torch.compile`` all keep one kernel
per layer (and per time step) and per backward step.

The library is compiled on first use with the system's C++ compiler (a few seconds; no
PyTorch headers) into a per-user cache (``$FLOWBELIEF_CACHE``, else
``~/.cache/flowbelief/native``), keyed by the sources, the flags and the CPU, and written
to a temporary file then renamed, so concurrent processes never load a half-written file.
Without a compiler, or with ``FLOWBELIEF_NATIVE=0``, everything takes the tensor paths
(the same numbers, slower); ``available()`` says which. Large batches are split across
``torch.get_num_threads()`` threads, started by the kernels themselves.
"""

from __future__ import annotations

__all__ = ["DensityKernel", "RecurrentStepKernel", "affine_flow_density",
           "affine_flow_inverse", "available", "disabled", "recurrent_last", "recurrent_step",
           "supports", "supports_recurrent"]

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
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx

log = logging.getLogger(__name__)

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = [_CSRC / "affine_flow.cpp", _CSRC / "recurrent.cpp"]
_HEADERS = [_CSRC / "lanes.h"]
_FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno",
          "-fno-trapping-math", "-fopenmp-simd", "-pthread"]
_FLOW_TILES = 64  # tiles per thread, at least: at batch 2,048 a second thread was slower
_RECURRENT_TILES = 64  # the same for the recurrent kernels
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
        log.warning("no C++ compiler found: the flow and recurrent nets use tensor operations")
        return None
    source = b"".join(path.read_bytes() for path in [*_SOURCES, *_HEADERS])
    key = hashlib.sha256(source + " ".join([compiler, *_FLAGS]).encode()
                         + _cpu_signature().encode()).hexdigest()[:16]
    target = _cache_dir() / f"kernels-{key}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            handle, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
            os.close(handle)
            try:
                subprocess.run([compiler, *_FLAGS, *map(str, _SOURCES), "-o", tmp], check=True,
                               capture_output=True, text=True, timeout=300)
                os.replace(tmp, target)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        library = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as error:
        detail = getattr(error, "stderr", "") or str(error)
        log.warning("could not build the compiled kernels (%s): using tensor operations",
                    detail.strip().splitlines()[-1] if detail.strip() else error)
        return None
    pointer, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    for name in ("f32", "f64"):
        forward = getattr(library, f"flowbelief_forward_{name}")
        forward.restype = None
        forward.argtypes = [i64, i32, i32, i32, i32, ctypes.c_double, ctypes.c_double] \
            + [pointer] * 10 \
            + [i64, pointer, i64, i32, pointer, pointer, pointer]
        inverse = getattr(library, f"flowbelief_inverse_{name}")
        inverse.restype = None
        inverse.argtypes = [i64, i64, i32, i32, i32, i32, i32, ctypes.c_double, ctypes.c_double] \
            + [pointer] * 11 + [i32, i32, pointer, pointer]
        backward = getattr(library, f"flowbelief_backward_{name}")
        backward.restype = None
        backward.argtypes = [i64, i32, i32, i32, i32, ctypes.c_double, ctypes.c_double] \
            + [pointer] * 11 \
            + [i32] + [pointer] * 4
        for direction, extra in (("forward", [pointer, pointer]), ("backward", [pointer] * 3)):
            kernel = getattr(library, f"flowbelief_recurrent_{direction}_{name}")
            kernel.restype = None
            kernel.argtypes = [i32] * 4 + [pointer] * 9 + [i64, i32] + extra
        step = getattr(library, f"flowbelief_recurrent_step_{name}")
        step.restype = None
        step.argtypes = [i32] * 3 + [pointer] * 4 + [i64] + [pointer] * 3 + [i32] \
            + [pointer] * 2
    recurrent = [ctypes.c_int() for _ in range(2)]
    library.flowbelief_recurrent_limits(*[ctypes.byref(v) for v in recurrent])
    _state["recurrent_limits"] = tuple(v.value for v in recurrent)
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
    """Within this block the kernels are not used: flows packed and recurrent nets run take
    the tensor paths (for comparisons and tests)."""
    _state["off"] = _state.get("off", 0) + 1
    try:
        yield
    finally:
        _state["off"] -= 1


def _usable(dtype: torch.dtype, device: torch.device) -> bool:
    """Kernels built, not switched off, and for this dtype and device."""
    return device.type == "cpu" and dtype in (torch.float32, torch.float64) \
        and not _state.get("off") and _library() is not None


def _kernel(name: str, dtype: torch.dtype) -> Callable[..., None]:
    """The library's ``flowbelief_{name}`` for ``dtype`` (float32 or float64)."""
    suffix = "f32" if dtype == torch.float32 else "f64"
    return getattr(_library(), f"flowbelief_{name}_{suffix}")


def _weight_grads(acc: Tensor, weights: list[Tensor], needed: tuple[bool, ...]
                  ) -> list[Tensor | None]:
    """The kernels' per-thread gradient sums ``acc [threads, W]`` as one gradient per weight
    (None where not ``needed``)."""
    sizes = [w.numel() for w in weights]
    return [g.view_as(w) if need else None
            for g, w, need in zip(acc.sum(0).split(sizes), weights, needed, strict=True)]


def supports(features: int, hidden: int, residual: int, dtype: torch.dtype,
             device: torch.device) -> bool:
    """Whether the kernels cover a flow of this size, dtype and device."""
    if not _usable(dtype, device):
        return False
    d_max, h_max, r_max = _state["limits"]
    return features <= d_max and hidden <= h_max and residual <= r_max


def _threads(tiles: int, per_thread: int) -> int:
    """Threads for ``tiles`` tiles: up to ``torch.get_num_threads()``, each with at least
    ``per_thread`` tiles (a thread costs about 20 us to start)."""
    return max(1, min(torch.get_num_threads(), tiles // per_thread))


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


class _AffineFlowDensity(torch.autograd.Function):
    """``(x, hc, rc, mix, eb, xw, inner, outer, outer_b, ow, ob) -> (z, sum of log-scales)``."""

    @staticmethod
    def forward(ctx: FunctionCtx, x: Tensor, hc: Tensor, rc: Tensor, log_slope: float,
                bound: float, *weights: Tensor) -> tuple[Tensor, Tensor]:
        kernel = DensityKernel(weights, log_slope, bound)
        saved = kernel.workspace(x.shape[0])
        z, ladj = kernel(x, hc, rc, saved)
        ctx.save_for_backward(saved, *weights)
        ctx.shape = (*x.shape, kernel.blocks, kernel.hidden, kernel.residual, log_slope,
                     bound, hc.shape[0], rc.shape[0])
        return z, ladj

    @staticmethod
    def backward(ctx: FunctionCtx, grad_z: Tensor | None, grad_ladj: Tensor | None
                 ) -> tuple[Tensor | None, ...]:
        saved, *weights = ctx.saved_tensors
        n, d, k, h, r, log_slope, bound, hc_rows, rc_rows = ctx.shape
        grad_z = saved.new_zeros(n, d) if grad_z is None else grad_z.contiguous()
        grad_ladj = saved.new_zeros(n) if grad_ladj is None else grad_ladj.contiguous()
        threads = _threads(saved.shape[0], _FLOW_TILES)
        acc = saved.new_zeros(threads, sum(w.numel() for w in weights))
        need_x, need_hc, need_rc = ctx.needs_input_grad[:3]
        grad_x = saved.new_empty(n, d) if need_x else None
        grad_hc = saved.new_empty(n, k, h) if need_hc else None
        grad_rc = saved.new_empty(n, k, r, h) if need_rc and r else None
        outs = [None if t is None else _ptr(t) for t in (grad_x, grad_hc, grad_rc)]
        _kernel("backward", saved.dtype)(
            n, k, d, h, r, log_slope, bound, *map(_ptr, weights), _ptr(grad_z), _ptr(grad_ladj),
            _ptr(saved), threads, *outs, _ptr(acc))
        grads = _weight_grads(acc, weights, ctx.needs_input_grad[5:])
        if grad_hc is not None and hc_rows == 1 and n > 1:
            grad_hc = grad_hc.sum(0, keepdim=True)
        if grad_rc is not None and rc_rows == 1 and n > 1:
            grad_rc = grad_rc.sum(0, keepdim=True)
        return (grad_x, grad_hc, grad_rc, None, None, *grads)


def affine_flow_density(x: Tensor, hc: Tensor, rc: Tensor, weights: tuple[Tensor, ...],
                        log_slope: float, bound: float = 0.0) -> tuple[Tensor, Tensor]:
    """The fused affine flow's ``x -> z`` and summed log-scales, by the compiled kernels.

    Shapes: ``x [N, D]``; ``hc [N or 1, K, H]`` (each MADE's context term, biases in);
    ``rc [N or 1, K, R, H]`` (the residual blocks' context terms; ``R = 0``: zuko's MADE);
    ``weights``: ``mix [K, D, D]``, ``entry_bias [D]``, ``x_weight [K, H, D]``,
    ``inner, outer [K, R, H, H]``, ``outer_bias [K, R, H]``, ``out_weight [K, 2D, H]``,
    ``out_bias [K, 2D]`` (outputs ordered shifts, then raw log-scales), all contiguous, one
    dtype; ``bound``: the MADEs' input bound (``flows.squash``; 0: none). Returns
    ``z [N, D]`` and ``[N]``; differentiable in every tensor but ``x``'s rows broadcast.
    """
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x, hc, rc, *weights)):
        return _AffineFlowDensity.apply(x, hc, rc, log_slope, bound, *weights)
    # nothing to differentiate: the kernel without autograd's per-call bookkeeping
    return DensityKernel(weights, log_slope, bound)(x, hc, rc)


class DensityKernel:
    """``affine_flow_density`` without gradients, its weights prepared once (their
    addresses and sizes read once): for serving many densities from one packed flow.

    Args:
        weights: as ``affine_flow_density`` takes them (contiguous, one dtype); held, not
            copied.
        log_slope: the soft bound of the log-scales.
        bound: the MADEs' input bound (0: none).
    """

    def __init__(self, weights: tuple[Tensor, ...], log_slope: float, bound: float = 0.0
                 ) -> None:
        self.weights = weights
        self.log_slope = log_slope
        self.bound = bound
        self.blocks, self.hidden = weights[2].shape[0], weights[2].shape[1]
        self.features, self.residual = weights[0].shape[-1], weights[3].shape[1]
        self.kernel = _kernel("forward", weights[0].dtype)
        self.pointers = tuple(map(_ptr, weights))

    def workspace(self, n: int) -> Tensor:
        """What the backward pass reads, for ``n`` rows: ``[tiles, K, fields, tile]``."""
        tile = _state["tile"]
        fields = _library().flowbelief_fields(self.features, self.hidden, self.residual)
        return self.weights[0].new_empty((n + tile - 1) // tile, self.blocks, fields, tile)

    def __call__(self, x: Tensor, hc: Tensor, rc: Tensor, saved: Tensor | None = None
                 ) -> tuple[Tensor, Tensor]:
        """``z [N, D]`` and the summed log-scales ``[N]`` for ``x [N, D]``, ``hc``, ``rc`` as
        in ``affine_flow_density`` (contiguous; no gradients recorded), keeping in ``saved``
        (``workspace(N)``, if given) what the backward pass needs."""
        n = x.shape[0]
        k, d, h, r = self.blocks, self.features, self.hidden, self.residual
        tiles = (n + _state["tile"] - 1) // _state["tile"]
        z = x.new_empty(n, d)
        ladj = x.new_empty(n)
        self.kernel(n, k, d, h, r, self.log_slope, self.bound, *self.pointers, _ptr(x), _ptr(hc),
                    0 if hc.shape[0] == 1 else k * h, _ptr(rc),
                    0 if rc.shape[0] == 1 else k * r * h, _threads(tiles, _FLOW_TILES),
                    _ptr(z), _ptr(ladj), None if saved is None else _ptr(saved))
        return z, ladj


def affine_flow_inverse(z: Tensor, hc: Tensor, rc: Tensor, weights: tuple[Tensor, ...],
                        passes: int, log_slope: float, bound: float = 0.0) -> Tensor:
    """The fused affine flow's inverse ``z -> x`` by the compiled kernels (no gradients:
    for sampling), with ``passes`` sequential passes per block (the first, at input 0,
    once per context).

    Shapes: ``z [N, D]``, row ``b`` for context ``b % C``; ``hc [C, K, H]``,
    ``rc [C, K, R, H]`` as in ``affine_flow_density``; ``weights``: ``mix_inverse
    [K, D, D]`` (each block's inverse mixing), ``exit_bias [D]`` (added after block 0's),
    then ``x_weight`` ... ``out_bias`` as in ``affine_flow_density``; all contiguous, one
    dtype; ``bound`` as there. Returns ``x [N, D]``.
    """
    n, d = z.shape
    contexts, k, h = hc.shape
    r = rc.shape[-2]
    tile = _state["tile"]
    first = z.new_empty(contexts, k, 2 * d)  # each context's first pass, per block
    x = z.new_empty(n, d)
    _kernel("inverse", z.dtype)(
        n, contexts, k, d, h, r, passes, log_slope, bound, *map(_ptr, weights), _ptr(z),
        _ptr(hc),
        _ptr(rc), _threads((n + tile - 1) // tile, _FLOW_TILES),
        _threads((contexts + tile - 1) // tile, _FLOW_TILES), _ptr(first), _ptr(x))
    return x


_CELLS = {"rnn": 0, "gru": 1, "lstm": 2}  # the kernels' cell codes


def supports_recurrent(features: int, hidden: int, dtype: torch.dtype, device: torch.device
                       ) -> bool:
    """Whether the kernels cover a one-layer recurrent net of this size, dtype and device."""
    if not _usable(dtype, device):
        return False
    f_max, h_max = _state["recurrent_limits"]
    return features <= f_max and hidden <= h_max


def _tiles(lengths: Tensor, tile: int) -> tuple[Tensor, Tensor, Tensor, Tensor, int]:
    """Rows sorted by length into tiles of ``tile`` lanes: each lane's row (-1: none) and
    length, each tile's longest length and its first step in the saved states."""
    n = len(lengths)
    tiles = (n + tile - 1) // tile
    order = torch.argsort(lengths, stable=True)
    rows = torch.full((tiles * tile,), -1, dtype=torch.int64)
    rows[:n] = order
    lane_lengths = torch.zeros(tiles * tile, dtype=torch.int64)
    lane_lengths[:n] = lengths[order]
    steps = lane_lengths.view(tiles, tile).amax(1)
    offset = torch.cumsum(steps, 0) - steps
    return rows, lane_lengths, steps, offset, int(steps.sum())


class _RecurrentLast(torch.autograd.Function):
    """``(x, lengths, w_ih, w_hh, b_ih, b_hh) -> h [B, H]`` at each row's last step."""

    @staticmethod
    def forward(ctx: FunctionCtx, kind: str, x: Tensor, lengths: Tensor,
                *weights: Tensor) -> Tensor:
        cell = _CELLS[kind]
        b, t, f = x.shape
        h = weights[1].shape[1]
        tile = _state["tile"]
        rows, lane_lengths, steps, offset, total = _tiles(lengths.to(torch.int64), tile)
        keep = any(ctx.needs_input_grad[3:])
        out = x.new_zeros(b, h)
        fields = _library().flowbelief_recurrent_fields(cell, h)  # per step, all units
        saved = x.new_empty(total, fields, tile) if keep else None
        _kernel("recurrent_forward", x.dtype)(
            cell, t, f, h, *map(_ptr, weights), _ptr(x), _ptr(rows), _ptr(lane_lengths),
            _ptr(steps), _ptr(offset), len(steps), _threads(len(steps), _RECURRENT_TILES),
            _ptr(out), _ptr(saved) if keep else None)
        if keep:
            ctx.save_for_backward(x, rows, lane_lengths, steps, offset, saved, *weights)
            ctx.shape = (cell, t, f, h)
        return out

    @staticmethod
    def backward(ctx: FunctionCtx, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, rows, lane_lengths, steps, offset, saved, *weights = ctx.saved_tensors
        cell, t, f, h = ctx.shape
        threads = _threads(len(steps), _RECURRENT_TILES)
        acc = x.new_zeros(threads, sum(w.numel() for w in weights))
        grad_out = grad_out.contiguous()
        _kernel("recurrent_backward", x.dtype)(
            cell, t, f, h, *map(_ptr, weights), _ptr(x), _ptr(rows), _ptr(lane_lengths),
            _ptr(steps), _ptr(offset), len(steps), threads, _ptr(grad_out), _ptr(saved),
            _ptr(acc))
        return (None, None, None, *_weight_grads(acc, weights, ctx.needs_input_grad[3:]))


def recurrent_last(kind: str, x: Tensor, lengths: Tensor, weights: tuple[Tensor, ...]
                   ) -> Tensor:
    """A one-layer ``kind`` net (``rnn``, ``gru``, ``lstm``; PyTorch's equations and weight
    layout) over padded ``x [B, T, F]`` (contiguous; no gradient in ``x``), read at each
    row's last step ``lengths [B] - 1`` (each at least 1): ``[B, H]``. ``weights``:
    ``w_ih [G H, F]``, ``w_hh [G H, H]``, ``b_ih``, ``b_hh [G H]`` (contiguous);
    differentiable in them."""
    return _RecurrentLast.apply(kind, x, lengths, *weights)


def recurrent_step(kind: str, x: Tensor, state: Tensor | tuple[Tensor, Tensor],
                   weights: tuple[Tensor, ...]) -> Tensor | tuple[Tensor, Tensor]:
    """One step of a one-layer ``kind`` net for ``K`` streamed rows, no gradients: inputs
    ``x [K, F]`` and the state ``h [K, H]`` (LSTM: ``(h, c)``) to the new state, of the same
    form. The very arithmetic of ``recurrent_last``'s steps, so a history streamed step by
    step ends in the state ``recurrent_last`` reads, bit for bit. ``weights`` as there."""
    return RecurrentStepKernel(kind, weights)(x, state)


class RecurrentStepKernel:
    """``recurrent_step`` with its weights prepared once (contiguous, their addresses read
    once): for a streaming filter, which steps the same net at every update.

    Args:
        kind: ``rnn``, ``gru`` or ``lstm``.
        weights: ``(w_ih, w_hh, b_ih, b_hh)`` as ``recurrent_last`` takes them, one dtype;
            held (not copied): the kernel reads their values at each call.
    """

    def __init__(self, kind: str, weights: tuple[Tensor, ...]) -> None:
        self.cell = _CELLS[kind]
        self.weights = tuple(w.contiguous() for w in weights)
        self.hidden = self.weights[1].shape[1]
        self.features = self.weights[0].shape[1]
        self.kernel = _kernel("recurrent_step", self.weights[0].dtype)
        self.pointers = tuple(map(_ptr, self.weights))

    def __call__(self, x: Tensor, state: Tensor | tuple[Tensor, Tensor]
                 ) -> Tensor | tuple[Tensor, Tensor]:
        """The new state (``[K, H]``, LSTM: ``(h, c)``) after inputs ``x [K, F]``."""
        k = x.shape[0]
        hidden, memory = state if isinstance(state, tuple) else (state, None)
        x, hidden = x.contiguous(), hidden.contiguous()
        memory = None if memory is None else memory.contiguous()
        out = x.new_empty(k, self.hidden)
        out_memory = None if memory is None else x.new_empty(k, self.hidden)
        tiles = (k + _state["tile"] - 1) // _state["tile"]
        self.kernel(self.cell, self.features, self.hidden, *self.pointers, k, _ptr(x),
                    _ptr(hidden), None if memory is None else _ptr(memory),
                    _threads(tiles, _RECURRENT_TILES), _ptr(out),
                    None if out_memory is None else _ptr(out_memory))
        return out if out_memory is None else (out, out_memory)
