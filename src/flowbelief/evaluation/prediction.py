"""One prediction of a loaded run, shown: the text, the figures and the sample files of
``flowbelief predict``.

For a belief over one target (``D`` values): ``belief_lines`` (mean, covariance, and for
``D = 2`` the modes and the areas of the HPD regions) and ``plot_belief`` (the HPD regions
over the observations). For the trajectory task's joint belief over ``H`` points of ``D``
values: ``path_lines`` (the mean path with its spread per step) and ``plot_sampled_paths``
(sampled paths coloured by their joint log-density). ``write_samples`` writes draws as a
CSV file. ``target_names`` and ``units`` describe the target; ``TaskConfig.predicted``
says what it is.

The run is anything with a run's ``task`` (``TaskConfig``), ``data`` (its data file's
description) and ``observation_names`` (``flowbelief.runs.estimator.TrainedEstimator``).
"""

from __future__ import annotations

__all__ = [
    "LoadedRun",
    "belief_lines",
    "path_lines",
    "path_sample_columns",
    "plot_belief",
    "plot_sampled_paths",
    "target_names",
    "units",
    "write_samples",
]

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import matplotlib.pyplot as plt
import numpy as np
import torch

from flowbelief.belief import Belief
from flowbelief.data.tasks import TaskConfig
from flowbelief.evaluation.plots import LEVEL_STYLES, plot_hpd, plot_paths, save_figure
from flowbelief.files import atomic_path


class LoadedRun(Protocol):
    """What a prediction's description reads of a loaded run."""

    task: TaskConfig
    data: Mapping[str, Any]

    @property
    def observation_names(self) -> tuple[str, ...]:
        """The observations' column names (the history's columns)."""


def target_names(estimator: LoadedRun, dim: int) -> list[str]:
    """The names of the ``dim`` target values (``x0``, ``x1``, ... where unknown)."""
    target = list(estimator.data.get("target") or estimator.task.target)
    return target if len(target) == dim else [f"x{i}" for i in range(dim)]


def units(estimator: LoadedRun, names: list[str]) -> list[str]:
    """Units of the named columns (``TaskConfig.column_units``: the simulator's; imported
    data's are the user's, unknown here)."""
    return list(estimator.task.column_units(names, estimator.data.get("layout")))


def belief_lines(belief: Belief, names: list[str], units: list[str], what: str
                 ) -> Iterator[str]:
    """The belief over one target as lines, each as soon as it is computed: its mean and
    covariance (``names``, ``units``: of its ``D`` values), and for ``D = 2`` its modes and
    the areas of its 0.68, 0.95 and 0.997 HPD regions; ``what``: the target in words."""
    yield f"belief over {', '.join(names)}: {what}"
    mean, cov = belief.mean.cpu().numpy(), belief.covariance_matrix.cpu().numpy()
    width = max(len(n) for n in names)
    yield "mean:"
    for name, value, unit in zip(names, mean, units, strict=True):
        yield f"  {name:<{width}}  {value:.4g}{f' {unit}' if unit else ''}"
    yield ("covariance:" + ("" if not any(units) else
                            f" (units: products of {', '.join(u or '1' for u in units)})")
           + "  [mean and covariance: Monte-Carlo estimates]")
    yield "  " + " " * width + "".join(f"  {n:>11}" for n in names)
    for name, row in zip(names, cov, strict=True):
        yield f"  {name:<{width}}" + "".join(f"  {v:>11.4g}" for v in row)
    if belief.dim == 2:
        xlim, ylim = belief.bounds()
        area = "*".join(u for u in units if u) if all(units) else ""
        area = {"m*m": "m^2"}.get(area, area)
        for rank, (x, y, logp) in enumerate(belief.modes(xlim, ylim), 1):
            yield (f"mode {rank}: {names[0]} = {x:.4g}, {names[1]} = {y:.4g} "
                   f"(log-density {logp:.3f})")
        for p in (0.68, 0.95, 0.997):
            yield (f"HPD region {p}: area {belief.hpd_area(p, xlim, ylim):.4g}"
                   + (f" {area}" if area else ""))


def path_lines(estimator: LoadedRun, belief: Belief) -> Iterator[str]:
    """A trajectory model's joint belief over its next ``H`` points as lines: the mean path
    with its standard deviation per step and value."""
    steps, d = estimator.task.event_shape
    columns = list(estimator.task.target)
    column_units = units(estimator, columns)
    yield f"joint belief over the next {steps} points ({', '.join(columns)} at each)"
    mean = belief.mean.cpu().numpy().reshape(steps, d)
    std = np.sqrt(np.diag(belief.covariance_matrix.cpu().numpy())).reshape(steps, d)
    yield "mean path +- std per step [Monte-Carlo estimates]:"
    yield f"{'step':>6}" + "".join(f"  {c + (f' ({u})' if u else ''):>20}"
                                   for c, u in zip(columns, column_units, strict=True))
    for k in range(steps):
        yield f"{k + 1:>6}" + "".join(f"  {mean[k, j]:>10.4g} +- {std[k, j]:<7.3g}"
                                      for j in range(d))


def path_sample_columns(estimator: LoadedRun) -> list[str]:
    """The header of a trajectory model's samples: ``COLUMN@STEP`` for each of the ``H``
    steps (1-based) and each target column."""
    steps = estimator.task.event_shape[0]
    return [f"{c}@{k + 1}" for k in range(steps) for c in estimator.task.target]


def write_samples(belief: Belief, samples: int, seed: int, columns: Sequence[str],
                  out: Path) -> None:
    """``samples`` draws of ``belief`` as a CSV with a header, atomically."""
    draws = belief.sample(samples, seed=seed).detach().cpu().numpy()
    with atomic_path(out) as tmp:
        np.savetxt(tmp, draws, delimiter=",", header=",".join(columns), comments="",
                   fmt="%.9g")  # float32 round-trips in 9 digits


def plot_sampled_paths(belief: Belief, observations: np.ndarray | None,
                       estimator: LoadedRun, columns: list[str], units: list[str], path: Path,
                       seed: int, count: int = 50) -> None:
    """``count`` paths sampled from a trajectory model's joint belief (each from the last
    observation ``observations[-1]``, of the ``(T, F)`` history), coloured by their joint
    log-density, with the mean path and the observations, to the PNG ``path``."""
    steps, d = estimator.task.event_shape
    with torch.inference_mode():
        draws = belief.sample(count, seed=seed)
        logp = belief.log_prob(draws).cpu().numpy()
    paths = draws.cpu().numpy().reshape(count, steps, d)
    last = observations[-1, :2] if observations is not None else paths[0, 0]
    # every path starts at the last observation
    starts = np.broadcast_to(last, (count, 1, d))
    fig, ax = plt.subplots(figsize=(6.5, 5), layout="constrained")
    lines, left_out = plot_paths(ax, np.concatenate([starts, paths], axis=1), logp)
    if lines is not None:
        fig.colorbar(lines, ax=ax, label="joint log-density of the sampled path (nats)")
    finite = np.isfinite(paths).all(axis=(1, 2))
    mean = paths[finite].mean(axis=0)
    ax.plot([last[0], *mean[:, 0]], [last[1], *mean[:, 1]], "r--", lw=1.5, label="mean path")
    if observations is not None and observations.shape[1] >= 2:
        ax.plot(observations[:, 0], observations[:, 1], "k.-", lw=0.8, label="observations")
    ax.autoscale_view()
    ax.set_xlabel(columns[0] + (f" ({units[0]})" if units[0] else ""))
    ax.set_ylabel(columns[1] + (f" ({units[1]})" if units[1] else ""))
    ax.set_title(f"{count} sampled paths of the next {steps} points"
                 + (f" ({left_out} not finite, not drawn)" if left_out else ""), fontsize=9)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    save_figure(fig, path)


def plot_belief(belief: Belief, observations: np.ndarray | None, estimator: LoadedRun,
                names: list[str], units: list[str], at: float | None, path: Path) -> None:
    """The 2-D belief's HPD regions and density over the ``(T, F)`` observations, with a
    legend, to the PNG ``path``."""
    (x0, x1), (y0, y1) = belief.bounds(margin=0.5)
    if observations is not None and observations.shape[1] >= 2:  # the whole picture shaded
        x0, x1 = min(x0, observations[:, 0].min()), max(x1, observations[:, 0].max())
        y0, y1 = min(y0, observations[:, 1].min()), max(y1, observations[:, 1].max())
        pad_x, pad_y = 0.05 * (x1 - x0), 0.05 * (y1 - y0)
        x0, x1, y0, y1 = x0 - pad_x, x1 + pad_x, y0 - pad_y, y1 + pad_y
    fig, ax = plt.subplots(figsize=(6.5, 5), layout="constrained")
    plot_hpd(ax, belief, xlim=(x0, x1), ylim=(y0, y1), n=300, color="C3")
    for level, style in LEVEL_STYLES.items():
        ax.plot([], [], color="C3", linestyle=style, label=f"{level:g} HPD region")
    if observations is not None and observations.shape[1] >= 2:
        obs_names = estimator.observation_names
        ax.plot(observations[:, 0], observations[:, 1], "k.-", lw=0.6,
                label=f"observations ({obs_names[0]}, {obs_names[1]})")
        ax.plot(*observations[-1, :2], "ko", mfc="none", ms=9, label="last observation")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel(names[0] + (f" ({units[0]})" if units[0] else ""))
    ax.set_ylabel(names[1] + (f" ({units[1]})" if units[1] else ""))
    ax.set_title(f"belief over ({names[0]}, {names[1]}): "
                 f"{estimator.task.predicted(at)}", fontsize=9)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    save_figure(fig, path)
