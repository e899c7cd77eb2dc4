"""Evaluation in blocks of bounded memory.

Scoring evaluates a belief's log-density at hundreds of its own draws per context, and the
CVAE's bound at each of them with dozens of importance samples: done at once, the
intermediate tensors grow with ``draws x contexts x importance x hidden`` (gigabytes). Every
scoring path instead works through blocks whose working set stays within a budget:
``FLOWBELIEF_EVAL_BLOCK_MB`` mebibytes (default ``DEFAULT_BLOCK_MB``).

Blocking changes no result: each block's values are computed by the same operations as
before, and random draws are taken in the same order from the same stream
(``normal_chunks``), so scores are bit-identical to an unblocked evaluation.
"""

from __future__ import annotations

__all__ = ["BUDGET_ENV", "DEFAULT_BLOCK_MB", "BoundedMixture", "align_down", "block_budget",
           "block_rows", "blocked_log_prob", "draw_blocks", "normal_chunk_sizes", "row_bytes"]

import math
import os
from collections.abc import Callable, Iterator

import torch
from torch import Tensor
from torch.distributions import (
    Distribution,
    Independent,
    MixtureSameFamily,
    TransformedDistribution,
)

BUDGET_ENV = "FLOWBELIEF_EVAL_BLOCK_MB"
DEFAULT_BLOCK_MB = 128
GENERIC_ROW_BYTES = 16 * 1024  # a value's working set in an unknown belief's log_prob
_STREAM_ALIGN = 16  # torch's CPU normal_ fills 16 values at a time (see normal_chunk_sizes)
DRAW_ALIGN = 16  # draws per block: a multiple, so vectorized kernels see the same tails


def block_budget() -> int:
    """The working-set budget of one block, bytes (``FLOWBELIEF_EVAL_BLOCK_MB``)."""
    text = os.environ.get(BUDGET_ENV, "").strip()
    if not text:
        return DEFAULT_BLOCK_MB << 20
    try:
        megabytes = float(text)
    except ValueError:
        raise ValueError(f"{BUDGET_ENV} must be a number of mebibytes, got {text!r}") from None
    if not megabytes > 0:
        raise ValueError(f"{BUDGET_ENV} must be positive, got {text!r}")
    return max(1, int(megabytes * (1 << 20)))


def block_rows(bytes_per_row: int, budget: int | None = None) -> int:
    """How many rows of ``bytes_per_row`` each fit in one block (at least 1)."""
    budget = block_budget() if budget is None else budget
    return max(1, int(budget) // max(1, int(bytes_per_row)))


def align_down(count: int, multiple: int) -> int:
    """``count`` rounded down to a multiple of ``multiple``, at least ``multiple``."""
    return max(multiple, count // multiple * multiple)


def _innermost(dist: Distribution) -> Distribution:
    """The belief inside wrappers that only transform its values (a shift, a scaling)."""
    while isinstance(dist, TransformedDistribution | Independent):
        dist = dist.base_dist
    return dist


def row_bytes(dist: Distribution) -> int:
    """Bytes of working memory ``dist.log_prob`` needs per value (one point of one
    context): the belief's own ``row_bytes`` where it states one, else an estimate."""
    dist = _innermost(dist)
    stated = getattr(dist, "row_bytes", None)
    if stated is not None:
        return int(stated)
    if isinstance(dist, MixtureSameFamily):
        return _mixture_row_bytes(dist)
    return GENERIC_ROW_BYTES


def _mixture_row_bytes(dist: MixtureSameFamily) -> int:
    """Working bytes per value of a mixture's ``log_prob``: its ``[K, D]`` intermediates
    (a Gaussian's), a few times."""
    comp = dist.component_distribution
    k, d = comp.batch_shape[-1], max(1, comp.event_shape.numel())
    return 8 * k * (d + 1) * dist.mixture_distribution.logits.element_size()


def _log_prob_in_blocks(log_prob: Callable[[Tensor], Tensor], value: Tensor,
                        bytes_per_draw: int, budget: int | None = None) -> Tensor:
    """``log_prob(value)`` over consecutive blocks of ``value``'s draws (``draw_blocks``)
    of ``bytes_per_draw`` each, within the budget."""
    sizes = draw_blocks(value.shape[0], block_rows(bytes_per_draw, budget))
    if len(sizes) == 1:
        return log_prob(value)
    return torch.cat([log_prob(part) for part in value.split(sizes)])


@torch.inference_mode()
def blocked_log_prob(dist: Distribution, value: Tensor, budget: int | None = None) -> Tensor:
    """``dist.log_prob(value)`` for ``value [N, *B, *E]`` (``N`` draws of each of the
    belief's ``B`` contexts), ``[N, *B]``, computed over blocks of draws.

    A belief whose ``log_prob`` draws random numbers and bounds its own memory (the CVAE's
    importance samples: ``bounded_log_prob``) is called once, so its draws keep their
    order.
    """
    if getattr(_innermost(dist), "bounded_log_prob", False) or value.ndim == 0:
        return dist.log_prob(value)
    contexts = max(1, dist.batch_shape.numel())
    return _log_prob_in_blocks(dist.log_prob, value, row_bytes(dist) * contexts, budget)


def draw_blocks(count: int, per: int) -> list[int]:
    """Sizes of consecutive blocks of ``count`` draws, about ``per`` each: a multiple of
    ``DRAW_ALIGN`` but the last, so that each value meets the same vectorized code (the
    same last bits) as in one call for all. Sums to ``count``."""
    per = align_down(per, DRAW_ALIGN)
    if count <= per:
        return [count]
    return [per] * (count // per) + ([count % per] if count % per else [])


def normal_chunk_sizes(count: int, numel_per: int, per: int, device: torch.device | str
                       ) -> list[int]:
    """Sizes of consecutive chunks of ``count`` leading entries (``numel_per`` values
    each) whose standard-normal draws, one ``normal_`` call per chunk, equal one call for
    all ``count``: on the CPU each chunk but the last holds a multiple of 16 values and
    the last at least 16 (how its ``normal_`` consumes the stream); elsewhere one chunk.

    ``per`` is the wanted chunk length (entries); the sizes sum to ``count``.
    """
    if count <= 0:
        return []
    if torch.device(device).type != "cpu" or count * numel_per < _STREAM_ALIGN:
        return [count]
    step = _STREAM_ALIGN // math.gcd(numel_per, _STREAM_ALIGN)  # entries per aligned unit
    per = align_down(per, step)
    sizes = [per] * (count // per)
    if count % per:
        sizes.append(count % per)
    if len(sizes) > 1 and sizes[-1] * numel_per < _STREAM_ALIGN:
        sizes[-2:] = [sizes[-2] + sizes[-1]]
    return sizes


def _chunks(count: int, numel_per: int, per: int, device: torch.device | str
            ) -> Iterator[slice]:
    start = 0
    for size in normal_chunk_sizes(count, numel_per, per, device):
        yield slice(start, start + size)
        start += size


class BoundedMixture(MixtureSameFamily):
    """``MixtureSameFamily`` whose ``sample`` and ``log_prob`` work through blocks of draws
    (``block_budget``): the same values, drawn from the same random stream in the same
    order, without the ``[N, B, K, D]`` draws of every component at once.

    ``sample`` holds for components drawn by one ``normal_`` call of the full shape
    (``MultivariateNormal``, ``Independent(Normal)``), as the filters' Gaussians are.
    """

    @property
    def row_bytes(self) -> int:
        """Working bytes per value of ``log_prob`` (``[K, D]`` per value, a few times)."""
        return _mixture_row_bytes(self)

    def log_prob(self, value: Tensor) -> Tensor:
        """``[N, *B]`` log-density of ``value [N, *B, *E]`` (or ``[*B, *E]``)."""
        if value.ndim <= len(self.batch_shape) + len(self.event_shape):
            return super().log_prob(value)
        return _log_prob_in_blocks(super().log_prob, value,
                                   self.row_bytes * max(1, self.batch_shape.numel()))

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        """Draws ``[*sample_shape, *B, *E]``: the components first (as torch does), then
        each block's draws of every component, of which the chosen one is kept."""
        shape = torch.Size(sample_shape)
        if len(shape) != 1:
            return super().sample(shape)
        comp = self.component_distribution
        per_draw = comp.batch_shape.numel() * max(1, comp.event_shape.numel())
        itemsize = self.mixture_distribution.logits.element_size()
        per = block_rows(4 * per_draw * itemsize)
        if per >= shape[0]:
            return super().sample(shape)
        with torch.no_grad():
            mix = self.mixture_distribution.sample(shape)  # [N, *B]
            out = []
            device = self.mixture_distribution.logits.device
            for part in _chunks(shape[0], per_draw, per, device):
                draws = comp.sample(torch.Size([part.stop - part.start]))  # [n, *B, K, *E]
                index = mix[part].reshape(*mix[part].shape, *[1] * (len(self.event_shape) + 1))
                index = index.expand(*mix[part].shape, 1, *self.event_shape)
                dim = 1 + len(self.batch_shape)
                out.append(torch.gather(draws, dim, index).squeeze(dim))
            return torch.cat(out)
