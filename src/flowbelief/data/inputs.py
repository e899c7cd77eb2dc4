"""What a learned model computes from its raw inputs before its network sees them.

A model always takes the raw context ``[B, T, F]`` (observations, then the time) and gives
its belief in physical units; ``InputConfig`` chooses what it derives from that context on
the way, all inside the model (so a raw history goes in, online and exported alike):

- ``deltas``: each step's differences to the previous step of the history (zero at the
  first step), standardized by their own training moments, beside the raw features.
- ``reference = "last"``: the target is modelled relative to the last observation of its
  column (a state column ``x`` observed as ``obs_x``, or an observation column itself);
  columns that are not observed keep a zero reference. The shift is a fixed affine bijection
  per context (log-determinant 0), so densities stay exact in physical units.
- ``time = "relative"``: the time feature is standardized like the other features, and a
  known target time (the query) enters as the time ahead of the last observation.
  ``"published"`` leaves simulated data's time raw and the query absolute, as published.

``InputConfig.published()`` is the paper's models' view (none of the three).
"""

from __future__ import annotations

__all__ = ["InputConfig", "Shift", "input_values", "reference_columns"]

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.distributions import Transform, constraints

REFERENCES = ("none", "last")
TIMES = ("relative", "published")


@dataclass(frozen=True)
class InputConfig:
    """How a learned model derives its network's inputs from the raw context.

    Args:
        deltas: add each step's differences to the previous step as features.
        reference: ``last`` (the target relative to the last observation of its column)
            or ``none`` (absolute, as published).
        time: ``relative`` (time standardized; a known target time as the time ahead of the
            last observation) or ``published`` (as published).
        absolute: the points themselves as features (with ``deltas``); false keeps the
            deltas only, so that the network sees motion, not where it happens (invariant to
            shifts of the coordinates and of the clock: what transfers between scenes
            whose coordinate frames differ, as ETH/UCY's do).
    """

    deltas: bool = True
    reference: str = "last"
    time: str = "relative"
    absolute: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.deltas, bool):
            raise ValueError(f"inputs.deltas must be true or false, got {self.deltas!r}")
        if not isinstance(self.absolute, bool):
            raise ValueError(f"inputs.absolute must be true or false, got {self.absolute!r}")
        if not self.absolute and not self.deltas:
            raise ValueError("inputs.absolute = false keeps only the deltas: it needs "
                             "inputs.deltas = true")
        if self.reference not in REFERENCES:
            raise ValueError(f"inputs.reference must be one of {REFERENCES}, got "
                             f"{self.reference!r}")
        if self.time not in TIMES:
            raise ValueError(f"inputs.time must be one of {TIMES}, got {self.time!r}")

    @classmethod
    def published(cls) -> InputConfig:
        """The published models' inputs: raw features, absolute target, raw time."""
        return cls(deltas=False, reference="none", time="published")

    def width(self, columns: int) -> int:
        """The network's input features per point for ``columns`` raw columns: the points,
        their deltas, or both."""
        return columns * (int(self.absolute) + int(self.deltas))

    def to_dict(self) -> dict:
        """Plain data (TOML- and JSON-ready) that ``from_dict`` reads back."""
        return {"deltas": self.deltas, "reference": self.reference, "time": self.time,
                "absolute": self.absolute}

    @classmethod
    def from_dict(cls, values: dict) -> InputConfig:
        """The inverse of ``to_dict`` (unknown keys raise ``ValueError``)."""
        unknown = set(values) - {"deltas", "reference", "time", "absolute"}
        if unknown:
            raise ValueError(f"unknown inputs options: {sorted(unknown)}")
        return cls(**values)


def reference_columns(target: Sequence[str], observation_names: Sequence[str],
                      circular: Sequence[int] = ()) -> tuple[int, ...]:
    """For each target column, the index of the observation that observes it, or -1.

    A target that is an observation column is its own; a state column ``x`` is observed by
    ``obs_x`` where the data has one. A circular target dimension (index in ``circular``)
    has none: the model predicts the angle itself, never relative to an observed one.
    """
    names = list(observation_names)
    index = []
    for i, column in enumerate(target):
        match = column if column in names else f"obs_{column}"
        index.append(names.index(match) if match in names and i not in circular else -1)
    return tuple(index)


def last_point(context: Tensor, lengths: Tensor) -> Tensor:
    """``[B, F]``: each history's last valid step."""
    return context[torch.arange(context.shape[0], device=context.device), lengths - 1]


def step_deltas(context: Tensor, lengths: Tensor) -> Tensor:
    """``[B, T, F]``: each valid step minus the one before (zero at the first step and in
    the padding)."""
    deltas = torch.zeros_like(context)
    deltas[:, 1:] = context[:, 1:] - context[:, :-1]
    steps = torch.arange(context.shape[1], device=context.device)
    return deltas * ((steps[None] < lengths[:, None]) & (steps[None] > 0))[..., None]


def reference_of(last: Tensor, columns: Sequence[int]) -> Tensor:
    """``[B, D]``: the reference for each target column from the last step ``[B, F]``."""
    # not cached while torch.export or torch.compile traces: its tensors would be fake ones
    build = _reference_index.__wrapped__ if torch.compiler.is_compiling() else _reference_index
    index, keep = build(tuple(columns), last.device, last.dtype)
    return last[:, index] * keep


@functools.lru_cache(maxsize=64)
def _reference_index(columns: tuple[int, ...], device: torch.device, dtype: torch.dtype
                     ) -> tuple[Tensor, Tensor]:
    """``reference_of``'s gather index ``[D]`` and mask ``[D]`` (0 for unobserved columns),
    made once per columns, device and dtype (a streaming update takes them every step;
    never written to)."""
    index = torch.tensor([max(c, 0) for c in columns], device=device)
    keep = torch.tensor([c >= 0 for c in columns], device=device, dtype=dtype)
    return index, keep


class Shift(Transform):
    """``x -> x + shift`` for a per-context ``shift [B, D]`` (event dim 1, log-determinant 0).

    Unlike ``AffineTransform`` with a batched ``loc``, it leaves a distribution's event
    shape ``[D]`` as it is.
    """

    domain = constraints.real_vector
    codomain = constraints.real_vector
    bijective = True
    sign = +1

    def __init__(self, shift: Tensor) -> None:
        super().__init__()
        self.shift = shift

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Shift) and other.shift is self.shift

    def _call(self, x: Tensor) -> Tensor:
        return x + self.shift

    def _inverse(self, y: Tensor) -> Tensor:
        return y - self.shift

    def log_abs_det_jacobian(self, x: Tensor, y: Tensor) -> Tensor:
        """Zero: a shift preserves volume."""
        return torch.zeros_like(x).sum(-1)

    def call_and_ladj(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The shifted point and the (zero) log-determinant, as zuko's transforms give."""
        return x + self.shift, torch.zeros_like(x).sum(-1)


def input_values(features: np.ndarray, first: np.ndarray, last_rows: np.ndarray,
                 targets: np.ndarray, query: np.ndarray | None, columns: Sequence[int]
                 ) -> dict[str, np.ndarray]:
    """The values whose moments standardize the derived inputs, from a task's rows.

    Args:
        features: ``(R, F)`` raw features of every point (observations, then time).
        first: ``(R,)`` whether each point begins its trajectory.
        last_rows: ``(P,)`` the row of each pair's last context point.
        targets: ``(P, D)`` the pairs' targets.
        query: ``(P, Q)`` the pairs' target times, or None.
        columns: ``reference_columns`` of the target.

    Returns:
        ``deltas (R', F)`` (steps after the first of a trajectory), ``residual (P, D)``
        (target minus reference) and, with a query, ``ahead (P, Q)``.
    """
    features = np.asarray(features, np.float64)
    later = ~np.asarray(first, bool)
    later[0] = False
    deltas = (features - np.roll(features, 1, axis=0))[later]
    last = features[last_rows]
    ref = np.where(np.asarray(columns) >= 0, last[:, np.maximum(columns, 0)], 0.0)
    out = {"deltas": deltas, "residual": np.asarray(targets, np.float64) - ref}
    if query is not None:
        out["ahead"] = np.asarray(query, np.float64) - last[:, -1:]
    return out
