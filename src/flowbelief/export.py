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

``OUT.json`` beside them describes the programs for a caller without flowbelief: the
context's column order (observations, then time) and units, the target's columns, the
shapes and dynamic dimensions, ``max_steps``, and the standardization the programs apply
inside (informative: they take and give physical units).
"""

from __future__ import annotations

__all__ = ["LogProbProgram", "SampleProgram", "export_estimator", "program_description"]

import io
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from flowbelief.files import atomic_path, write_json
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


def program_description(estimator: Estimator, steps: int, recurrent: bool) -> dict:
    """What the exported programs take and give, as plain data (``OUT.json``)."""
    model = estimator.model
    features = model.config.features
    columns = [*estimator.observation_names, estimator.time_name] if features > 1 \
        else [estimator.time_name]
    target = list(estimator.data.get("target") or estimator.task.target)
    context_shape = "[B, T, F]" if features > 1 else "[B, 1, 1]"
    return {
        "format": "flowbelief-export", "format_version": 1,
        "task": estimator.task.to_dict(),
        "model": {"kind": model.kind, "conditioner": estimator.config.model.conditioner.kind},
        "context": {
            "shape": context_shape, "columns": columns, "features": features,
            "units": "as in the training data (physical units; time in seconds)",
            "steps": ("fixed: T = max_steps; pad shorter histories with zeros and pass their "
                      "true lengths") if recurrent else "dynamic (T >= 1)",
            "max_steps": steps if recurrent else None,
        },
        "lengths": {"shape": "[B]", "dtype": "int64",
                    "meaning": "the number of real (unpadded) context points of each row"},
        "target": {"columns": target, "dim": int(model.config.target_dim),
                   "units": "as in the training data"},
        "programs": {
            "log_prob": {"inputs": ["context", "lengths", "points [N, B, D]"],
                         "output": "[N, B] log-density in nats, physical units"},
            "sample": {"inputs": ["context", "lengths", "noise [N, B, D] standard normal"],
                       "output": "[N, B, D] samples, physical units"},
        },
        "dynamic_dimensions": ["B", "N"] + ([] if recurrent or features == 1 else ["T"]),
        "dtype": "float32",
        "standardization": {"context_loc": estimator.standardizer.context_loc.tolist(),
                            "context_scale": estimator.standardizer.context_scale.tolist(),
                            "target_loc": estimator.standardizer.target_loc.tolist(),
                            "target_scale": estimator.standardizer.target_scale.tolist(),
                            "applied": "inside the programs; inputs and outputs are "
                                       "physical"},
    }


def export_estimator(estimator: Estimator, out: str | os.PathLike, max_steps: int = 64,
                     progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Export ``estimator``'s flow to ``OUT.log_prob.pt2`` and ``OUT.sample.pt2``, and
    their description to ``OUT.json`` (``program_description``).

    ``progress`` (if given) is called with a line before each program is traced (tracing
    takes seconds to about a minute for a recurrent model).

    Raises:
        ValueError: the estimator is not a flow, or was trained with a query (target time).
    """
    model = estimator.model
    if type(model) is not BeliefModel:
        raise ValueError(f"only flow models (model.kind = 'flow') can be exported (this run "
                         f"is a {model.kind!r})")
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
        if progress is not None:
            progress(f"tracing {name} with torch.export ...")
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
    description = out.with_name(f"{out.name}.json")
    write_json(program_description(estimator, steps, recurrent), description)
    paths["description"] = description
    return paths
