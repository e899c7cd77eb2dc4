"""Angles (radians) on the circle: wrapping to ``[-pi, pi)``, wrapped differences and
circular means, for tensors and arrays.

A target dimension is *circular* when its column is named in the dataset's
``metadata["angles"]`` (``flowbelief.data.trajectories.angle_columns``): its values are points
of the circle, ``x`` and ``x + 2 pi`` the same point, stored wrapped to ``[-pi, pi)``. The
interval's ends are the float type's own ``pi`` (float32's is a little above the true one).
"""

from __future__ import annotations

__all__ = ["checked_dims", "circular_dims", "circular_mean", "wrap", "wrap_array",
           "wrap_dims", "wrapped_difference"]

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the tensor functions import torch when called: tasks import this
    from torch import Tensor  # module, and the command line's --help must not load torch

PI = math.pi
TAU = 2 * math.pi


def wrap(x: Tensor) -> Tensor:
    """``x`` wrapped to ``[-pi, pi)``, elementwise; values already there are kept as they
    are (bit for bit), and rounding never leaves ``pi`` itself."""
    import torch

    inside = (x >= -PI) & (x < PI)
    wrapped = torch.remainder(x + PI, TAU) - PI
    wrapped = torch.where(wrapped >= PI, wrapped - TAU, wrapped)
    return torch.where(inside, x, wrapped)


def wrap_dims(x: Tensor, dims: Tensor | Sequence[int]) -> Tensor:
    """``x [..., D]`` with its features ``dims`` wrapped (``wrap``), the others as they are
    (out of place; gradients pass, the wrap's derivative is 1)."""
    import torch

    index = torch.as_tensor(dims, dtype=torch.long, device=x.device)
    if index.numel() == 0:
        return x
    return x.index_copy(-1, index, wrap(x.index_select(-1, index)))


def wrap_array(x: np.ndarray) -> np.ndarray:
    """``x`` wrapped to ``[-pi, pi)`` (an array; ``wrap``'s rule)."""
    x = np.asarray(x)
    wrapped = np.remainder(x + PI, TAU) - PI
    wrapped = np.where(wrapped >= PI, wrapped - TAU, wrapped)
    return np.where((x >= -PI) & (x < PI), x, wrapped)


def wrapped_difference(a: np.ndarray, b: np.ndarray, dims: Sequence[int]) -> np.ndarray:
    """``a - b`` over the last axis, ``atan2(sin d, cos d)`` on the circular ``dims`` (the
    shorter way round the circle, in ``(-pi, pi]``); exactly ``a - b`` without ``dims``."""
    difference = np.asarray(a) - np.asarray(b)
    if len(dims):
        dims = list(dims)
        angle = difference[..., dims]
        difference = difference.copy()
        difference[..., dims] = np.arctan2(np.sin(angle), np.cos(angle))
    return difference


def circular_mean(values: np.ndarray, dims: Sequence[int], axis: int = 0) -> np.ndarray:
    """The mean of ``values [..., D]`` along ``axis``: on the circular ``dims`` the circular
    mean ``atan2(mean sin, mean cos)``; exactly ``values.mean(axis)`` without ``dims``."""
    values = np.asarray(values)
    mean = values.mean(axis=axis)
    if len(dims):
        dims = list(dims)
        angle = values[..., dims]
        mean[..., dims] = np.arctan2(np.sin(angle).mean(axis=axis),
                                     np.cos(angle).mean(axis=axis))
    return mean


def checked_dims(dims: Sequence[int], size: int) -> tuple[int, ...]:
    """``dims`` as a tuple of ints: distinct dimensions of a ``size``-dimensional target.

    Raises:
        ValueError: a repeated dimension, or one outside ``0..size - 1``.
    """
    dims = tuple(int(d) for d in dims)
    if any(not 0 <= d < size for d in dims) or len(set(dims)) != len(dims):
        raise ValueError(f"circular dimensions {list(dims)} are not distinct dimensions of a "
                         f"{size}-dimensional target")
    return dims


def circular_dims(columns: Sequence[str], angles: Sequence[str]) -> tuple[int, ...]:
    """The indices of ``columns`` named in ``angles`` (a target's circular dimensions)."""
    named = set(angles)
    return tuple(i for i, column in enumerate(columns) if column in named)
