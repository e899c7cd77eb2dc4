"""Export a trained flow's ``log_prob`` and ``sample`` as plain tensor programs with
``torch.export`` (no Python objects from flowbelief or zuko are needed to run them).

Two programs are saved in one ``.pt2`` archive each:

- ``log_prob(context [B, T, F], lengths [B], points [N, B, D]) -> [N, B]`` (nats,
  physical units);
- ``sample(context [B, T, F], lengths [B], noise [N, B, D]) -> [N, B, D]``: samples with the
  standard-normal base noise as an input, so the program itself is deterministic.

``B`` and ``N`` are dynamic dimensions; ``T`` too, except for recurrent conditioners, whose
export fixes ``T = max_steps`` (64 by default): pad shorter histories with zeros and pass
their true ``lengths`` (padding never changes the result). Load with
``torch.export.load(path).module()``.
"""

from __future__ import annotations

__all__ = ["LogProbProgram", "SampleProgram", "export_estimator"]

import io
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from flowbelief.files import atomic_path
from flowbelief.models.base import BeliefModel, ConditionalEstimator

if TYPE_CHECKING:
    from flowbelief.runs.estimator import Estimator
from flowbelief.models.conditioners import RecurrentConditioner


class LogProbProgram(nn.Module):
    """``(context, lengths, points) -> log p(points | context)``."""

    def __init__(self, model: ConditionalEstimator) -> None:
        super().__init__()
        self.model = model

    def forward(self, context: Tensor, lengths: Tensor, points: Tensor) -> Tensor:
        """``[N, B]`` log-density of ``points [N, B, D]`` given the contexts."""
        return self.model(context, lengths).log_prob(points)


class SampleProgram(nn.Module):
    """``(context, lengths, noise) -> samples``, pushing base noise through the flow."""

    def __init__(self, model: ConditionalEstimator) -> None:
        super().__init__()
        self.model = model

    def forward(self, context: Tensor, lengths: Tensor, noise: Tensor) -> Tensor:
        """``[N, B, D]`` samples: the base ``noise [N, B, D]`` pushed through the flow."""
        dist = self.model(context, lengths)
        return dist.transform.inv(dist.base.mean + dist.base.stddev * noise)


def export_estimator(estimator: Estimator, out: str | os.PathLike, max_steps: int = 64
                     ) -> dict[str, Path]:
    """Export ``estimator``'s flow to ``OUT.log_prob.pt2`` and ``OUT.sample.pt2``.

    Raises:
        ValueError: the estimator is not a flow, or was trained with a query (target time).
    """
    model = estimator.model
    if not isinstance(model, BeliefModel):
        raise ValueError(f"only flow models can be exported (this run is a {model.kind!r})")
    if model.config.query_dim:
        raise ValueError("models trained with a target time (known_time) are not exportable "
                         "yet")
    model = model.eval()
    features, dim = model.config.features, model.config.target_dim
    recurrent = isinstance(model.conditioner, RecurrentConditioner)
    steps = (max_steps if recurrent else 6) if features > 1 else 1
    context = torch.zeros(2, steps, features)
    if features > 1:
        context[..., -1] = torch.arange(steps, dtype=torch.float32)
    lengths = torch.full((2,), steps)
    draws = torch.zeros(3, 2, dim)
    batch, points = torch.export.Dim("batch", min=1), torch.export.Dim("points", min=1)
    shapes = {"context": {0: batch}, "lengths": {0: batch}}
    if features > 1 and not recurrent:
        shapes["context"][1] = torch.export.Dim("steps", min=1)
    out = Path(out)
    paths = {}
    for name, program, extra in (("log_prob", LogProbProgram(model), "points"),
                                 ("sample", SampleProgram(model), "noise")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            exported = torch.export.export(
                program, (context, lengths, draws),
                dynamic_shapes={**shapes, extra: {0: points, 1: batch}})
        path = out.with_name(f"{out.name}.{name}.pt2")
        buffer = io.BytesIO()  # torch's writer aborts the process on a full disk
        torch.export.save(exported, buffer)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getbuffer())
        paths[name] = path
    return paths
