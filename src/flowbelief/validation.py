"""Checks for what users pass in: numbers, counts, probabilities, magnitudes.

Every public entry point (``TrainedEstimator.belief``, ``Belief``, ``StreamingFilter``) validates
its arguments here first, so bad input ends in an ``InputError`` that names the argument
and the problem, never in an error from deep inside numpy or torch.

Models compute in float32. Values beyond float32's range are refused, and so are contexts
more than ``MAX_STANDARDIZED`` standard deviations (of the training data) away from it:
no model has a meaningful answer there, and the networks' activations would overflow.

Counts have stated bounds, checked before any memory is committed (a larger request would
only end in the allocator's error, or in the kernel killing the process):
``MAX_TRACKS`` tracks per streaming filter (about 2 KB each), ``MAX_DRAWS`` draws per
sampling call over the whole batch (``sample``, ``rsample``, a belief's Monte-Carlo
moments), ``MAX_GRID`` points per side of a density grid, ``MAX_CONTEXTS`` contexts per
belief, and seeds from 0 to ``MAX_SEED`` (what torch and numpy take).
"""

from __future__ import annotations

__all__ = [
    "FLOAT32_MAX",
    "MAX_CONTEXTS",
    "MAX_DRAWS",
    "MAX_GRID",
    "MAX_SEED",
    "MAX_STANDARDIZED",
    "MAX_STEPS",
    "MAX_TRACKS",
    "InputError",
    "RangeCheck",
    "check_number",
    "as_count",
    "as_device",
    "as_numbers",
    "as_probability",
    "check_history_length",
    "check_range",
]

import math
import numbers

import numpy as np
import torch
from torch import Tensor

from flowbelief.limits import MAX_CONTEXTS, MAX_DRAWS, MAX_GRID, MAX_SEED, MAX_STEPS, MAX_TRACKS

FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_STANDARDIZED = 1e6


class InputError(ValueError):
    """A context, target or argument that the model cannot take, with the reason."""


def as_numbers(value: object, name: str, ndim: int | None = None,
               finite: bool = True) -> np.ndarray:
    """``value`` (array-like or tensor) as a float64 array of real numbers.

    Args:
        value: what the user passed.
        name: the argument's name, for the message.
        ndim: the required number of dimensions (None: any).
        finite: refuse NaN and infinite values, and values beyond float32's range.

    Raises:
        InputError: not numeric (strings, complex numbers, ragged lists, None), the wrong
            number of dimensions, or non-finite values.
    """
    if isinstance(value, Tensor):
        if value.is_complex():
            raise InputError(f"{name} must be real numbers, got a complex tensor")
        value = value.detach().cpu().to(torch.float64).numpy()
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:
        raise InputError(f"{name} must be an array of numbers ({error})") from None
    if array.dtype.kind not in "biuf":
        raise InputError(f"{name} must be real numbers, got {array.dtype} values"
                         + (f" ({value!r})" if array.ndim == 0 else ""))
    array = array.astype(np.float64)
    if ndim is not None and array.ndim != ndim:
        what = "one number" if ndim == 0 else f"a {ndim}-dimensional array"
        raise InputError(f"{name} must be {what}, got shape {array.shape}")
    if finite:
        if not np.isfinite(array).all():
            raise InputError(f"{name} contains NaN or infinite values")
        if array.size and np.abs(array).max() > FLOAT32_MAX:
            raise InputError(f"{name} has values beyond float32's range (|x| > "
                             f"{FLOAT32_MAX:.3g}), which the models compute in")
    return array


def as_count(value: object, name: str, minimum: int = 1, maximum: int | None = None) -> int:
    """``value`` as an integer ``>= minimum`` and ``<= maximum`` (``bool`` is not a count).

    Raises:
        InputError: not an integer, below ``minimum`` or above ``maximum``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise InputError(f"{name} must be at most {maximum:,}, got {int(value):,}")
    return int(value)


def as_probability(value: object, name: str = "the probability level") -> float:
    """``value`` as a float in the open interval (0, 1).

    Raises:
        InputError: not a real number, or outside (0, 1).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or \
            not 0.0 < float(value) < 1.0:
        raise InputError(f"{name} must lie in (0, 1), got {value!r}")
    return float(value)


def check_range(values: Tensor, loc: Tensor, scale: Tensor, name: str) -> None:
    """Refuse ``values [..., F]`` more than ``MAX_STANDARDIZED`` standard deviations (``scale``)
    from ``loc``: far outside the training data, where the networks would overflow.

    Raises:
        InputError: naming ``name`` and how far out the worst value lies.
    """
    RangeCheck(loc, scale, name)(values)


class RangeCheck:
    """``check_range`` against one ``loc`` and ``scale`` ``[F]``, converted to float64 once
    (for checks repeated per call, e.g. a streaming filter's observations): the same
    numbers, the same refusals."""

    def __init__(self, loc: Tensor, scale: Tensor, name: str) -> None:
        self.loc, self.scale, self.name = loc.double(), scale.double(), name

    def __call__(self, values: Tensor) -> None:
        """Refuse ``values [..., F]`` as ``check_range`` does.

        Raises:
            InputError: as ``check_range``.
        """
        if values.numel() == 0 or values.is_meta:  # a meta tensor has shapes, no values
            return
        distance = ((values.double() - self.loc) / self.scale).abs().max()
        if distance > MAX_STANDARDIZED:
            raise InputError(f"{self.name} lies {float(distance):.3g} standard deviations "
                             f"from the training data (at most {MAX_STANDARDIZED:.0e} "
                             "accepted): far outside anything the model has seen")


def check_history_length(points: int) -> None:
    """Refuse a history of more than ``MAX_STEPS`` (100,000) points, the longest trajectory
    (its cost grows with its length: 10^6 points took 20 GB).

    Raises:
        InputError: naming the length and the bound.
    """
    if points > MAX_STEPS:
        raise InputError(f"the history has {points:,} points; at most {MAX_STEPS:,} are "
                         "accepted (the steps of the longest trajectory): keep its latest ones")


def check_number(name: str, value: object, low: float | None = None,
                 high: float | None = None, low_open: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number in the given range."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value}")


def as_device(device: object) -> torch.device:
    """``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, ``"meta"`` or a
    ``torch.device``) as a ``torch.device`` that exists here.

    Raises:
        InputError: not a device name, or a device this machine does not have.
    """
    if isinstance(device, torch.device):
        parsed = device
    elif isinstance(device, str):
        try:
            parsed = torch.device(device)
        except RuntimeError:
            raise InputError(f"unknown device {device!r} (expected cpu, cuda, cuda:N, mps or "
                             "meta)") from None
    else:
        raise InputError(f"device must be a name such as 'cpu' or 'cuda:0', got {device!r}")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"device {device!r}: this machine has no CUDA device (or this "
                             "torch build has no CUDA)")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise InputError(f"device {device!r}: only {count} CUDA device(s) here "
                             f"(cuda:0 to cuda:{count - 1})")
    elif parsed.type == "mps":
        if not torch.backends.mps.is_available():
            raise InputError(f"device {device!r}: MPS (Apple GPU) is not available here")
    elif parsed.type not in ("cpu", "meta"):
        raise InputError(f"device {device!r}: flowbelief runs on cpu, cuda, mps or meta")
    return parsed
