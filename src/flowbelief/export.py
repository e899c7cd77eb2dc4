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
inside (informative: they take and give physical units). It is also the export's manifest:
written last, it holds each program's file name, size and SHA-256, so a prefix whose files
come from two exports (an export killed half-way over an older one) is told apart from a
whole one. ``load_programs`` checks them and refuses a mix, naming the file; a caller
without flowbelief can compare the hashes itself. An export publishes as a whole or not at
all: both programs are written to temporary files first, the old manifest is removed, the
programs are renamed into place and the new manifest is written; until it is, the prefix
holds no manifest and is refused.
"""

from __future__ import annotations

__all__ = ["FORMAT_VERSION", "PROGRAMS", "LogProbProgram", "SampleProgram", "export_estimator",
           "load_programs", "output_paths", "program_description"]

import hashlib
import io
import os
import stat
import warnings
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from flowbelief.errors import OutputError, RunError
from flowbelief.files import atomic_path, read_json, refuse_special, write_json
from flowbelief.models.base import FlowModel, LearnedEstimator
from flowbelief.models.conditioners import RecurrentConditioner

if TYPE_CHECKING:
    from flowbelief.runs.estimator import TrainedEstimator

FORMAT_VERSION = 2  # 2: the manifest holds each program's file, size and SHA-256
PROGRAMS = ("log_prob", "sample")


def output_paths(out: str | os.PathLike) -> dict[str, Path]:
    """The files an export to the prefix ``out`` writes: ``OUT.log_prob.pt2``,
    ``OUT.sample.pt2`` and the manifest ``OUT.json`` (key ``"description"``)."""
    out = Path(out)
    return {**{name: out.with_name(f"{out.name}.{name}.pt2") for name in PROGRAMS},
            "description": out.with_name(f"{out.name}.json")}


class LogProbProgram(nn.Module):
    """``(context, lengths, points) -> log p(points | context)``."""

    def __init__(self, model: LearnedEstimator) -> None:
        super().__init__()
        self.model = model

    def forward(self, context: Tensor, lengths: Tensor, points: Tensor) -> Tensor:
        """``[N, B]`` log-density of ``points [N, B, D]`` given the contexts."""
        return self.model(context, lengths).log_prob(points)


class SampleProgram(nn.Module):
    """``(context, lengths, noise) -> samples``, pushing base noise through the flow."""

    def __init__(self, model: LearnedEstimator) -> None:
        super().__init__()
        self.model = model

    def forward(self, context: Tensor, lengths: Tensor, noise: Tensor) -> Tensor:
        """``[N, B, D]`` samples: the base ``noise [N, B, D]`` pushed through the flow."""
        dist = self.model(context, lengths)
        return dist.transform.inv(dist.base.mean + dist.base.stddev * noise)


def program_description(estimator: TrainedEstimator, steps: int, recurrent: bool) -> dict:
    """What the exported programs take and give, as plain data (``OUT.json``)."""
    model = estimator.model
    features = model.config.features
    columns = [*estimator.observation_names, estimator.time_name] if features > 1 \
        else [estimator.time_name]
    target = list(estimator.data.get("target") or estimator.task.target)
    context_shape = "[B, T, F]" if features > 1 else "[B, 1, 1]"
    return {
        "format": "flowbelief-export", "format_version": FORMAT_VERSION,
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


def export_estimator(estimator: TrainedEstimator, out: str | os.PathLike, max_steps: int = 64,
                     progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Export ``estimator``'s flow to ``OUT.log_prob.pt2`` and ``OUT.sample.pt2``, and
    their description to ``OUT.json`` (``program_description``), the manifest, written last
    with each program's size and SHA-256 (read back with ``load_programs``). Existing files
    are replaced (the command line asks for ``--force``); returns ``output_paths(out)``.

    ``progress`` (if given) is called with a line before each program is traced (tracing
    takes seconds to about a minute for a recurrent model).

    Raises:
        ValueError: the estimator is not a flow, or was trained with a query (target time),
            over a Student's t base, or with circular target dimensions.
        OutputError: an output cannot be written, or a device, FIFO, socket, directory or
            symbolic link is at one of them (checked before the tracing).
    """
    model = estimator.model
    if type(model) is not FlowModel:
        raise ValueError(f"only flow models (model.kind = 'flow') can be exported (this run "
                         f"is a {model.kind!r})")
    if model.config.query_dim:
        raise ValueError("models trained with a target time (known_time) are not exportable "
                         "yet")
    if model.config.flow.base_df:
        raise ValueError("flows over a Student's t base (flow.base_df > 0) are not exportable "
                         "yet: the sample program takes standard-normal noise")
    if model.config.circular:
        raise ValueError(f"flows with circular target dimensions (angles: "
                         f"{list(model.config.circular)}) are not exportable yet: the sample "
                         "program takes standard-normal noise, and their base is uniform on "
                         "the angles")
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
    blobs = {}
    paths = output_paths(out)
    for path in paths.values():  # before the tracing, and before the old manifest goes
        refuse_special(path)
    for name, program, extra in (("log_prob", LogProbProgram(model), "points"),
                                 ("sample", SampleProgram(model), "noise")):
        if progress is not None:
            progress(f"tracing {name} with torch.export ...")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            exported = torch.export.export(
                program, (context, lengths, draws),
                dynamic_shapes={**shapes, extra: {0: points, 1: batch}})
        buffer = io.BytesIO()  # torch's writer aborts the process on a full disk
        torch.export.save(exported, buffer)
        blobs[name] = buffer.getvalue()
    _publish(blobs, program_description(estimator, steps, recurrent), paths)
    return paths


def _publish(blobs: dict[str, bytes], description: dict, paths: dict[str, Path]) -> None:
    """Write the programs ``blobs`` and, last, their manifest (``description`` with each
    program's file name, size and SHA-256): as a whole or not at all."""
    with ExitStack() as stack:  # each program to a temporary file; renamed on leaving
        for name, blob in blobs.items():
            stack.enter_context(atomic_path(paths[name])).write_bytes(blob)
        # from here until the new manifest is written the prefix holds none: never a mix
        # that a reader could take for a whole export
        paths["description"].unlink(missing_ok=True)
    programs = {name: {**description["programs"][name], "file": paths[name].name,
                       "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}
                for name, blob in blobs.items()}
    try:
        write_json({**description, "programs": programs}, paths["description"])
    except OutputError:
        for name in blobs:  # not published: no programs without their manifest
            paths[name].unlink(missing_ok=True)
        raise


def load_programs(out: str | os.PathLike) -> dict:
    """Load the programs exported to the prefix ``out`` after checking each against the
    manifest ``OUT.json`` (its size first, then its SHA-256): ``{"log_prob": module,
    "sample": module, "description": manifest}``, the modules from
    ``torch.export.load(...).module()``.

    Raises:
        RunError: the manifest is missing, damaged or of another version, or a program is
            missing, not a regular file, or not the one the manifest records (a file of
            another export, or damaged); the message names the file.
    """
    paths = output_paths(out)
    manifest = paths["description"]
    if not manifest.exists():
        raise RunError(f"{manifest}: no such file: {out} holds no whole export (none was "
                       "made, or one was interrupted); export again")
    try:
        description = read_json(manifest)
    except ValueError as error:
        raise RunError(str(error)) from None
    version = description.get("format_version")
    if description.get("format") != "flowbelief-export" or version != FORMAT_VERSION:
        raise RunError(f"{manifest}: an export of format version {version!r}; this version "
                       f"of flowbelief reads version {FORMAT_VERSION}: export again")
    loaded = {}
    for name in PROGRAMS:
        entry = (description.get("programs") or {}).get(name) or {}
        blob = _checked_program(paths[name], entry, manifest)
        loaded[name] = torch.export.load(io.BytesIO(blob)).module()
    return {**loaded, "description": description}


def _checked_program(path: Path, entry: dict, manifest: Path) -> bytes:
    """The bytes of the program at ``path``, checked against its manifest ``entry``."""
    if entry.get("file") != path.name:
        raise RunError(f"{manifest}: names {entry.get('file')!r} for {path.name}: not a "
                       "manifest of this prefix")
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise RunError(f"{path}: no such file (the export {manifest} records it)") from None
    if not stat.S_ISREG(info.st_mode):
        raise RunError(f"{path}: not a regular file")
    mix = (f"not the program that {manifest} records (a file of another export, or a "
           "damaged one); export again")
    if info.st_size != entry.get("bytes"):
        raise RunError(f"{path}: {info.st_size} bytes, {manifest} records "
                       f"{entry.get('bytes')}: {mix}")
    blob = path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != entry.get("sha256"):
        raise RunError(f"{path}: its SHA-256 differs from the one {manifest} records: {mix}")
    return blob
