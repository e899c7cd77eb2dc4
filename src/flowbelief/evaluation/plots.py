"""Plots as pure functions: an ``Axes`` in, the same ``Axes`` out; no paths, no ``show()``.

``save_figure`` writes a figure atomically. Matplotlib runs on the non-interactive Agg
backend unless one was chosen already.
"""

from __future__ import annotations

__all__ = [
    "calibration_figure",
    "dataset_figure",
    "loss_log_figure",
    "nominal_paths",
    "plot_calibration",
    "plot_dataset",
    "plot_ecdf_differences",
    "plot_hpd",
    "plot_loss_curves",
    "plot_paths",
    "plot_rank_histogram",
    "plot_tarp",
    "save_animation",
    "save_figure",
]

import os
import textwrap
from pathlib import Path

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "cairo"):
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from flowbelief.belief import Belief  # noqa: E402
from flowbelief.data.hdf5 import atomic_path  # noqa: E402
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.evaluation.scores import Sbc, SbcDimension, Tarp
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import nominal_trajectory

LEVEL_STYLES = {0.68: "-", 0.95: "--", 0.997: ":"}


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


def nominal_paths(dataset: TrajectoryDataset) -> list[np.ndarray]:
    """The noise-free ``(steps + 1, 2)`` paths of the simulator that made ``dataset`` (both
    branches if bimodal; none for data flowbelief did not simulate)."""
    vehicle = dataset.metadata.get("vehicle")
    if vehicle is None:
        return []
    config = VehicleConfig.from_dict(vehicle)
    branches = (1.0, -1.0) if config.scenario == "bimodal" else (1.0,)
    return [nominal_trajectory(config, b)[1][:, :2] for b in branches]


def dataset_figure(dataset: TrajectoryDataset, title: str = "") -> Figure:
    """A ready figure of ``dataset`` with its nominal trajectories (both branches if bimodal)."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    plot_dataset(ax, dataset, nominal=nominal_paths(dataset))
    ax.set_title(title or dataset.metadata.get("vehicle", {}).get("scenario", "dataset"))
    return fig


def plot_hpd(
    ax: Axes,
    belief: Belief,
    levels: tuple[float, ...] = (0.68, 0.95, 0.997),
    index: int = 0,
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
    n: int = 200,
    color: str = "C3",
    label: str | None = None,
    shade: bool = True,
) -> Axes:
    """Draw the true highest-density regions of a 2-D belief (density level sets).

    Args:
        belief: the belief; ``index`` picks the context of a batched one.
        levels: probabilities of the regions.
        xlim, ylim: the grid box (default: around the belief's samples).
        n: grid points per axis.
    """
    if xlim is None or ylim is None:
        bx, by = belief.bounds(index)
        xlim, ylim = xlim or bx, ylim or by
    xs, ys, logp = belief.grid(xlim, ylim, n=n, index=index)
    cuts = []
    for p in sorted(levels, reverse=True):  # increasing density level
        cuts.append(float(belief.hpd_threshold(p).reshape(-1)[index]))
    if shade:
        ax.contourf(xs, ys, np.exp(logp), levels=20, cmap="Greys", alpha=0.35)
    styles = [LEVEL_STYLES.get(p, "-") for p in sorted(levels, reverse=True)]
    ax.contour(xs, ys, logp, levels=cuts, colors=color, linestyles=styles)
    if label:
        ax.plot([], [], color=color, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return ax


def plot_paths(ax: Axes, paths: np.ndarray, log_density: np.ndarray
               ) -> tuple[LineCollection | None, int]:
    """Draw sampled paths ``[N, H, 2]`` coloured by their joint log-density ``(N,)`` (the
    colour scale from its 5 % quantile up; the likeliest on top); paths or densities that
    are not finite are left out. Returns the lines (for a colorbar; None when none is
    finite) and how many were left out."""
    finite = np.isfinite(log_density) & np.isfinite(paths).all(axis=(1, 2))
    order = np.argsort(log_density[finite])  # the likeliest drawn last, on top
    paths, density = paths[finite][order], log_density[finite][order]
    if not len(paths):
        return None, int((~finite).sum())
    lines = LineCollection(list(paths), array=density, cmap=plt.get_cmap("viridis"),
                           norm=Normalize(*np.quantile(density, [0.05, 1.0])), lw=1.0,
                           alpha=0.8)
    ax.add_collection(lines)
    return lines, int((~finite).sum())


def plot_loss_curves(ax: Axes, curves: dict[str, tuple[np.ndarray, np.ndarray]],
                     ylabel: str = "training loss (mean NLL, standardized)") -> Axes:
    """One line per model: ``{label: (iterations, loss)}``; the legend to the right of the
    axes (long labels wrapped), where it hides no curve."""
    for label, (it, loss) in curves.items():
        ax.plot(it, loss, label=textwrap.fill(label, 42))
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    return ax


def loss_log_figure(log: str | os.PathLike, title: str = "") -> Figure:
    """A run's ``loss.csv`` drawn: the training loss (left) and the validation
    log-likelihood (right) against the iteration.

    Raises:
        ValueError: the log is missing or has no rows.
    """
    log = Path(log)
    if not log.is_file():
        raise ValueError(f"{log}: no such file (a run writes it at its first checkpoint)")
    data = np.genfromtxt(log, delimiter=",", names=True, ndmin=1)
    if data.size == 0:
        raise ValueError(f"{log}: no rows yet")
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    left.plot(data["iteration"], data["train_loss"], color="C0")
    left.set_xlabel("iteration")
    left.set_ylabel("training loss (mean NLL, nats)")
    val = np.isfinite(data["val_log_likelihood"])
    right.plot(data["iteration"][val], data["val_log_likelihood"][val], marker=".",
               color="C1")
    right.set_xlabel("iteration")
    right.set_ylabel("validation log-likelihood (nats)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_calibration(ax: Axes, curves: dict[str, tuple[np.ndarray, np.ndarray]]) -> Axes:
    """Observed HPD coverage against the nominal level; the diagonal is perfect calibration."""
    ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls="--", label="calibrated")
    for label, (levels, observed) in curves.items():
        ax.plot(levels, observed, marker=".", label=label)
    ax.set_xlabel("nominal level p")
    ax.set_ylabel("fraction of true targets in the p-HPD region")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    return ax


def plot_rank_histogram(ax: Axes, sbc: Sbc, dim: SbcDimension) -> Axes:
    """One dimension's SBC rank histogram (``sbc.bins`` bars over ranks scaled to [0, 1])
    with the uniform expectation and its pointwise 0.95 band."""
    edges = np.linspace(0.0, 1.0, sbc.bins + 1)
    ax.bar(edges[:-1], dim.histogram, width=np.diff(edges), align="edge", color="C0",
           alpha=0.7, edgecolor="white", lw=0.5)
    low = np.append(sbc.histogram_low, sbc.histogram_low[-1])
    high = np.append(sbc.histogram_high, sbc.histogram_high[-1])
    ax.fill_between(edges, low, high, step="post", color="grey", alpha=0.3, lw=0, zorder=0)
    ax.step(edges, np.append(sbc.expected, sbc.expected[-1]), where="post", color="black",
            lw=0.8)
    verdict = dim.verdict + (f" ({dim.direction})" if dim.direction else "")
    ax.set_title(f"dim {dim.dim}: p = {dim.p:.2g}, {verdict}", fontsize=8)
    ax.set_xlabel("normalized rank", fontsize=7)
    ax.tick_params(labelsize=7)
    return ax


def plot_ecdf_differences(ax: Axes, sbc: Sbc, dims: list[SbcDimension]) -> Axes:
    """``ECDF(u) - u`` of the SBC's normalized ranks, one line per dimension of ``dims``,
    inside the simultaneous 0.95 band."""
    ax.fill_between(sbc.grid, sbc.band_lower, sbc.band_upper, color="grey", alpha=0.3, lw=0,
                    label="0.95 band (simultaneous)")
    ax.axhline(0.0, color="black", lw=0.8)
    for dim in dims:
        ax.plot(sbc.grid, dim.ecdf_difference, lw=1.0, label=f"dim {dim.dim}")
    ax.set_xlabel("u (normalized rank)")
    ax.set_ylabel("ECDF(u) - u")
    ax.set_title("SBC: ECDF difference", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    return ax


def plot_tarp(ax: Axes, tarp: Tarp) -> Axes:
    """TARP's expected coverage against the credibility level, with the diagonal and the
    simultaneous 0.95 band around it."""
    alpha = np.asarray(tarp.alpha)
    ax.fill_between(alpha, alpha + tarp.band_lower, alpha + tarp.band_upper, color="grey",
                    alpha=0.3, lw=0, label="0.95 band (simultaneous)")
    ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls="--", label="calibrated")
    ax.plot(alpha, tarp.ecp, color="C3", lw=1.2, label="expected coverage")
    ax.set_xlabel("credibility level alpha")
    ax.set_ylabel("expected coverage")
    ax.set_title(f"TARP: max |ECP - alpha| = {tarp.max_deviation:.3f}, {tarp.verdict}",
                 fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    return ax


def calibration_figure(sbc: Sbc, tarp: Tarp, title: str = "", max_panels: int = 8) -> Figure:
    """A run's SBC and TARP drawn from its saved scores: a rank histogram per dimension (of
    at most ``max_panels``: the worst by p-value beyond that), their ECDF differences, and
    the TARP curve."""
    dims = list(sbc.dimensions)
    if len(dims) > max_panels:
        dims = sorted(sorted(dims, key=lambda d: d.p)[:max_panels], key=lambda d: d.dim)
    columns = min(4, len(dims))
    rows = -(-len(dims) // columns)
    fig = plt.figure(figsize=(3 * max(columns, 2), 2.3 * rows + 3.4))
    grid = fig.add_gridspec(rows + 1, 2 * columns, height_ratios=[1] * rows + [1.5])
    for i, dim in enumerate(dims):
        row, col = divmod(i, columns)
        plot_rank_histogram(fig.add_subplot(grid[row, 2 * col:2 * col + 2]), sbc, dim)
    plot_ecdf_differences(fig.add_subplot(grid[rows, :columns]), sbc, dims)
    plot_tarp(fig.add_subplot(grid[rows, columns:]), tarp)
    shown = "" if len(dims) == len(sbc.dimensions) else (
        f", the {len(dims)} worst of {len(sbc.dimensions)} dimensions")
    fig.suptitle(f"{title}\nSBC ({sbc.pairs} pairs x {sbc.samples} draws{shown}): "
                 f"{sbc.verdict}; TARP: {tarp.verdict}".strip(), fontsize=10)
    fig.tight_layout()
    return fig


def save_animation(fig: Figure, update: object, frames: int, path: str | os.PathLike,
                   fps: int = 3) -> Path:
    """Render ``update(frame)`` for each frame into an animated GIF, atomically."""
    # the animation writer, only for the GIF
    from matplotlib.animation import FuncAnimation, PillowWriter

    path = Path(path)
    animation = FuncAnimation(fig, update, frames=frames, blit=False)
    with atomic_path(path, suffix=".gif") as tmp:
        animation.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
