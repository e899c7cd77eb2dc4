"""Plots as pure functions: an ``Axes`` in, the same ``Axes`` out; no paths, no ``show()``.

``save_figure`` writes a figure atomically. Matplotlib runs on the non-interactive Agg
backend unless one was chosen already.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "cairo"):
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from flowbelief.datasets import TrajectoryDataset, atomic_path  # noqa: E402

__all__ = ["dataset_figure", "plot_dataset", "save_figure"]


def plot_dataset(
    ax: Axes,
    dataset: TrajectoryDataset,
    nominal: tuple[np.ndarray, ...] | None = None,
    max_points: int = 30_000,
    observed: bool = False,
    seed: int = 0,
) -> Axes:
    """Scatter the kept points coloured by time, with nominal trajectories drawn in black.

    Args:
        ax: where to draw.
        dataset: the trajectories.
        nominal: ``(N_i, 2)`` arrays of noise-free paths to draw as lines.
        max_points: draw a random subset of at most this many points.
        observed: plot the noisy observations instead of the true positions.
        seed: for the subset.
    """
    xy = dataset.observations[:, :2] if observed else dataset.positions()
    rows = np.arange(dataset.num_points)
    if rows.size > max_points:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_points, replace=False))
    points = ax.scatter(xy[rows, 0], xy[rows, 1], c=dataset.times[rows], s=1.5,
                        cmap="viridis", rasterized=True)
    ax.figure.colorbar(points, ax=ax, label="time (s)")
    for path in nominal or ():
        ax.plot(path[:, 0], path[:, 1], color="black", lw=1.2, label="nominal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    return ax


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` atomically (format from the suffix) and close it."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def dataset_figure(dataset: TrajectoryDataset, title: str = "") -> Figure:
    """A ready figure of ``dataset`` with its nominal trajectories (both branches if bimodal)."""
    from flowbelief.dynamics import VehicleConfig, nominal_trajectory

    fig, ax = plt.subplots(figsize=(6, 4.5))
    nominal = []
    vehicle = dataset.metadata.get("vehicle")
    if vehicle is not None:
        config = VehicleConfig.from_dict(vehicle)
        branches = (1.0, -1.0) if config.scenario == "bimodal" else (1.0,)
        nominal = [nominal_trajectory(config, b)[1][:, :2] for b in branches]
    plot_dataset(ax, dataset, nominal=nominal)
    ax.set_title(title or dataset.metadata.get("vehicle", {}).get("scenario", "dataset"))
    return fig
