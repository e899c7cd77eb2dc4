"""The report's figures, drawn from finished runs (paper Figs. 2-5, calibration, a GIF)."""

from __future__ import annotations

__all__ = ["draw_figures"]

import textwrap
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.lines import Line2D
from torch.distributions import MixtureSameFamily

from flowbelief import registry
from flowbelief.data import hdf5 as datasets
from flowbelief.data.tasks import TaskData, build_task
from flowbelief.evaluation.plots import (
    nominal_paths,
    plot_calibration,
    plot_dataset,
    plot_hpd,
    plot_loss_curves,
    plot_paths,
    save_animation,
    save_figure,
)
from flowbelief.evaluation.scores import as_scores
from flowbelief.experiments.profiles import Profile
from flowbelief.runs.estimator import load
from flowbelief.runs.pipeline import prepare_data

COLORS = [f"C{i}" for i in range(10)]
# a mixture belief with more components than this (the particle filter with
# output = "particles") is drawn from samples, not gridded: its density on a grid would cost
# grid points x components evaluations
MAX_GRID_COMPONENTS = 5000
FIGURE_DEFAULTS = {"grid": 150, "samples": 3000, "gif_frames": 25,
                   # the joint-trajectory figure: sampled paths per history, histories shown
                   "trajectory_paths": 30, "trajectory_cases": 3}


def _panels(count: int, width: float = 4.2, height: float = 4.0) -> tuple:
    """A figure with ``count`` panels, at most four per row and rows as even as that allows
    (nine: 3 x 3, not 4 + 4 + 1); unused panels hidden. Constrained layout keeps each
    panel's axis labels clear of the titles of the panels below."""
    rows = -(-count // min(count, 4))
    cols = -(-count // rows)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False,
                             layout="constrained")
    flat = list(axes.ravel())
    for ax in flat[count:]:
        ax.set_visible(False)
    return fig, flat[:count]


def _components(belief: object) -> int:
    """The number of mixture components of a mixture belief (a filter's), else 0."""
    dist = getattr(belief.source, "dist", None)
    if isinstance(dist, MixtureSameFamily):
        return int(dist.mixture_distribution.logits.shape[-1])
    return 0


def _first_run(out: Path, name: str, runs: dict) -> Path:
    seeds = runs[name]["summary"]["seeds"]
    return out / "runs" / name / f"seed{seeds[0]}"


def _datasets_figure(profile: Profile, paths: dict, out: Path) -> Path:
    fig, axes = plt.subplots(1, len(paths), figsize=(6 * len(paths), 4.5))
    for ax, (name, path) in zip(np.atleast_1d(axes), paths.items(), strict=True):
        dataset = datasets.load(path)
        plot_dataset(ax, dataset, nominal=nominal_paths(dataset))
        ax.set_title(f"{name} dataset ({len(dataset)} trajectories)")
    return save_figure(fig, out / "figures" / "datasets.png")


def _temporal_figure(runs: dict, out: Path, settings: dict) -> Path | None:
    names = [n for n, r in runs.items() if r["table"] == "I"]
    if not names:
        return None
    estimator = load(_first_run(out, names[0], runs))
    _, _, test = prepare_data(estimator.config)
    at = np.isclose(test.times, 13.0)
    truth = test.positions()[at]
    lo, hi = truth.min(0), truth.max(0)
    pad = (hi - lo) * 0.35 + 1.0
    xlim, ylim = (lo[0] - pad[0], hi[0] + pad[0]), (lo[1] - pad[1], hi[1] + pad[1])
    fig, axes = _panels(len(names))
    for ax, name in zip(axes, names, strict=True):
        est = load(_first_run(out, name, runs))
        ax.scatter(truth[:, 0], truth[:, 1], s=3, color="C0", alpha=0.5,
                   label="held-out data, t = 13 s")
        plot_hpd(ax, est.belief(13.0, samples=settings["samples"]), xlim=xlim, ylim=ylim,
                 n=settings["grid"], color="C3", shade=False)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_title(runs[name]["label"], fontsize=9)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle("true HPD regions at 0.68 (solid), 0.95 (dashed), 0.997 (dotted), t = 13 s")
    return save_figure(fig, out / "figures" / "hpd_t13.png")


def _pick_trajectory(test: datasets.TrajectoryDataset) -> int:
    """A left-branching test trajectory (psi = -1) with many points, for Fig. 4."""
    psi = test.states[:, test.state_names.index("psi")] if "psi" in test.state_names else None
    best, best_len = 0, -1
    for m in range(len(test)):
        a, b = test.offsets[m], test.offsets[m + 1]
        if b - a < 8:
            continue
        left = psi is None or psi[b - 1] < 0
        if left and test.times[b - 1] > 11 and b - a > best_len:
            best, best_len = m, b - a
    return best


def _draw_belief(ax: object, belief: object, settings: dict) -> str:
    """The belief's true HPD contours on a grid, or, for a mixture too large to grid, a
    sample of it; returns a note for the panel's title ("" for contours)."""
    components = _components(belief)
    if components <= MAX_GRID_COMPONENTS:
        plot_hpd(ax, belief, n=settings["grid"], color="C3", shade=False)
        return ""
    with torch.no_grad():
        points = belief.sample((min(settings["samples"], 2000),)).double().cpu().numpy()
    ax.scatter(points[:, 0], points[:, 1], s=2, color="C3", alpha=0.3, rasterized=True)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return f"\n(samples: a mixture of {components:,} components is too large to grid)"


def _history_figure(runs: dict, out: Path, settings: dict) -> tuple[Path | None, Path | None]:
    names = [n for n, r in runs.items() if r["table"] == "II"]
    if not names:
        return None, None
    estimator = load(_first_run(out, names[0], runs))
    _, _, test = prepare_data(estimator.config)
    traj = test[_pick_trajectory(test)]
    j = len(traj.times) - 1
    target = traj.states[j, :2]
    # the ceiling (the particle filter, Bayes-optimal) first: the reference the models'
    # beliefs are read against
    shown = sorted(names, key=lambda n: not runs[n]["ceiling"])
    fig, axes = _panels(len(shown))
    for ax, name in zip(axes, shown, strict=True):
        est = load(_first_run(out, name, runs))
        belief = est.belief(traj.times[:j], traj.observations[:j],
                            samples=settings["samples"])
        ax.plot(traj.observations[:j, 0], traj.observations[:j, 1], "k.", ms=4,
                label="noisy observations")
        ax.plot(traj.states[:, 0], traj.states[:, 1], color="0.6", lw=0.8, label="true path")
        ax.plot(*target, "r*", ms=10, label="true next position")
        note = _draw_belief(ax, belief, settings)
        ax.set_title(runs[name]["label"] + note, fontsize=8,
                     fontweight="bold" if runs[name]["ceiling"] else "normal")
        ax.set_aspect("equal", adjustable="datalim")
    # one legend for all panels, below them (in a panel it would cover a belief)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=3,
               fontsize=8, frameon=False)
    fig.suptitle(f"beliefs over the next kept point after {j} observations (t = "
                 f"{traj.times[j - 1]:.1f} s; next at {traj.times[j]:.1f} s)\n"
                 "true HPD regions at 0.68 (solid), 0.95 (dashed), 0.997 (dotted)")
    history = save_figure(fig, out / "figures" / "history_hpd.png")

    learned = [n for n in names if not runs[n]["ceiling"]] or names
    best = [n for n in names if runs[n]["best"]] or learned
    est = load(_first_run(out, best[0], runs))
    fig, ax = plt.subplots(figsize=(6, 5))
    frames = list(range(max(1, est.task.min_history), len(traj.times)))[-settings["gif_frames"]:]

    def update(frame: int) -> None:
        k = frames[frame]
        ax.clear()
        belief = est.belief(traj.times[:k], traj.observations[:k],
                            samples=settings["samples"])
        ax.plot(traj.states[:, 0], traj.states[:, 1], color="0.7", lw=0.8)
        ax.plot(traj.observations[:k, 0], traj.observations[:k, 1], "k.", ms=5)
        ax.plot(*traj.states[k, :2], "r*", ms=10)
        plot_hpd(ax, belief, xlim=(-10, 95), ylim=(-15, 65), n=settings["grid"], color="C3")
        ax.set_title(f"{runs[best[0]]['label']}\nafter {k} observations, t = "
                     f"{traj.times[k - 1]:.1f} s", fontsize=9)

    gif = save_animation(fig, update, len(frames), out / "figures" / "belief.gif")
    return history, gif


def _loss_figure(runs: dict, out: Path) -> Path | None:
    curves = {}
    for name, run in runs.items():
        if run["table"] != "II":
            continue
        log = _first_run(out, name, runs) / "loss.csv"
        if log.exists():
            data = np.genfromtxt(log, delimiter=",", names=True, ndmin=1)
            if data.size:
                label = run["label"]
                if run.get("config", {}).get("model", {}).get("kind") == "gap-flow":
                    # it trains its known-time flow: the NLL at the true target time, lower
                    # than the others' (time unknown) by what knowing the time is worth
                    label += " [its known-time flow's loss: target time given]"
                curves[label] = (data["iteration"], data["train_loss"])
    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_loss_curves(ax, curves, ylabel="training loss (mean NLL, physical units)")
    ax.set_title("history task: training loss (seed 0)")
    return save_figure(fig, out / "figures" / "loss_curves.png")


def _calibration_figure(runs: dict, out: Path) -> Path:
    tables = sorted({r["table"] for r in runs.values()})
    fig, axes = plt.subplots(1, len(tables), figsize=(5 * len(tables), 4.5), squeeze=False)
    for ax, table in zip(axes[0], tables, strict=True):
        curves = {}
        for run in runs.values():
            if run["table"] == table:
                first = as_scores(run["seeds"][str(run["summary"]["seeds"][0])])
                cal = first.calibration
                curves[run["label"]] = (np.array(cal.levels), np.array(cal.observed))
        plot_calibration(ax, curves)
        # the legend below the panel's x label, not over its curves (one line per model,
        # long labels wrapped); save_figure's tight bounding box keeps it in the image
        ax.get_legend().remove()
        handles, labels = ax.get_legend_handles_labels()
        ax.legend(handles, [textwrap.fill(label, 52) for label in labels], fontsize=7,
                  loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
        ax.set_title(f"calibration, table {table}")
    return save_figure(fig, out / "figures" / "calibration.png")


def _trajectory_cases(data: TaskData, count: int) -> list[int]:
    """Up to ``count`` held-out pairs of the trajectory task to draw: for simulated bimodal
    data, a history that ends before the branch (the switch time) for each branch taken, then
    one after it; otherwise the histories ending earliest, latest and in between. Among
    equals, the longest context (the first such pair)."""
    ends = data.features[data.starts + data.lengths - 1, -1].double().numpy()
    lengths = data.lengths.numpy()
    dataset = data.dataset
    order = np.lexsort((np.arange(len(data)), -lengths))  # longest context first
    vehicle = dataset.metadata.get("vehicle", {}) if dataset is not None else {}
    chosen: list[int] = []

    def first(mask: np.ndarray) -> None:
        hits = [i for i in order if mask[i] and i not in chosen]
        if hits and len(chosen) < count:
            chosen.append(int(hits[0]))

    if dataset is not None and "psi" in dataset.state_names and "switch_time" in vehicle:
        psi = dataset.states[data.target_index, dataset.state_names.index("psi")]
        switch = float(vehicle["switch_time"])
        first((ends < switch) & (psi < 0))
        first((ends < switch) & (psi > 0))
        first(ends > switch + 1.0)
    for q in (0.0, 1.0, 0.5):  # whatever is still missing: earliest, latest, middle ends
        if len(chosen) >= count:
            break
        target = np.quantile(ends, q)
        first(np.isclose(ends, ends[np.argmin(np.abs(ends - target))]))
    return chosen


def _trajectory_figure(runs: dict, out: Path, settings: dict) -> Path | None:
    """Sampled future paths of the flow (coloured by their joint log-density), the
    constant-velocity Kalman filter's mean path and the true future path, for a few
    held-out histories of the trajectory task."""
    names = [n for n, r in runs.items() if r["table"] == "trajectory"]

    def kind(name: str) -> str:
        return runs[name]["config"].get("model", {}).get("kind", "flow")

    learned = [n for n in names if registry.kind(kind(n)).learned]
    if not learned:
        return None
    flow = next((n for n in learned if runs[n]["best"]), learned[0])
    kalman = next((n for n in names if kind(n) == "cv-kalman"), None)
    est = load(_first_run(out, flow, runs))
    _, _, test = prepare_data(est.config)
    data = build_task(test, est.task)
    cases = _trajectory_cases(data, int(settings["trajectory_cases"]))
    steps, dim = data.config.event_shape
    batch = data.batch(torch.as_tensor(cases))
    n = int(settings["trajectory_paths"])
    with torch.no_grad():
        dist = est.predict(batch)
        draws = dist.sample((n,))  # [n, cases, H * D]
        logp = dist.log_prob(draws).double().cpu().numpy()
    draws = draws.double().cpu().numpy().reshape(n, len(cases), steps, dim)
    mean = None
    if kalman is not None:
        baseline = load(_first_run(out, kalman, runs))
        with torch.no_grad():
            mean = baseline.predict(batch).mean.double().cpu().numpy().reshape(
                len(cases), steps, dim)
    truth = batch.target.double().numpy().reshape(len(cases), steps, dim)
    cmap = plt.get_cmap("viridis")
    fig, axes = _panels(len(cases), width=5.0, height=4.4)
    for c, (ax, index) in enumerate(zip(axes, cases, strict=True)):
        start, length = int(data.starts[index]), int(data.lengths[index])
        context = data.features[start:start + length].double().numpy()
        finite = np.isfinite(logp[:, c]) & np.isfinite(draws[:, c]).all(axis=(1, 2))
        paths = draws[finite, c]
        ax.plot(context[:, 0], context[:, 1], "k.", ms=7, label="observations (the context)")
        note = ""
        lines, left_out = plot_paths(ax, draws[:, c], logp[:, c])
        if lines is not None:
            fig.colorbar(lines, ax=ax, label="joint log-density of the path (nats)",
                         shrink=0.85)
        if left_out:
            note = f"; {left_out} of {n} draws not finite, not drawn"
        if mean is not None:
            ax.plot(mean[c, :, 0], mean[c, :, 1], "--", color="C3", lw=2,
                    label="cv-kalman mean path")
        ax.plot(truth[c, :, 0], truth[c, :, 1], "-o", color="C1", ms=3, lw=1.6,
                label="true future path")
        # the view: the observations, the truth, the mean and the bulk of the samples (a
        # stray path of a short-budget flow can run far off; it leaves the view)
        shown = [context[:, :dim], truth[c]] + ([mean[c]] if mean is not None else [])
        if len(paths):
            flat = paths.reshape(-1, dim)
            shown.append(np.quantile(flat, [0.05, 0.95], axis=0))
        points = np.concatenate(shown)
        lo, hi = points.min(axis=0), points.max(axis=0)
        pad = 0.08 * (hi - lo) + 2.0
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{length} observations to t = {context[-1, -1]:.1f} s; the next "
                     f"{steps} points to t = {data.target_time[index]:.1f} s{note}", fontsize=8)
    handles = [Line2D([], [], color="k", marker=".", ls="", ms=7,
                      label="observations (the context)"),
               Line2D([], [], color=cmap(0.7), lw=1.0,
                      label=f"{n} sampled paths of the flow (colour: joint log-density)")]
    if mean is not None:
        handles.append(Line2D([], [], color="C3", ls="--", lw=2,
                              label="constant-velocity Kalman filter: mean path"))
    handles.append(Line2D([], [], color="C1", marker="o", ms=3, lw=1.6,
                          label="true future path"))
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8,
               frameon=False)
    fig.suptitle(f"joint beliefs over the next {steps} kept points: "
                 f"{runs[flow]['label']}", fontsize=10)
    return save_figure(fig, out / "figures" / "trajectories.png")


def draw_figures(profile: Profile, out: Path, runs: dict, paths: dict) -> dict[str, str]:
    """Draw every figure into ``out/figures``; return ``{name: relative path}``."""
    torch.manual_seed(0)
    settings = {**FIGURE_DEFAULTS, **profile.source.get("figures", {})}
    drawn = {"datasets": _datasets_figure(profile, paths, out),
             "hpd_t13": _temporal_figure(runs, out, settings)}
    drawn["history_hpd"], drawn["belief_gif"] = _history_figure(runs, out, settings)
    drawn["loss_curves"] = _loss_figure(runs, out)
    drawn["calibration"] = _calibration_figure(runs, out)
    drawn["trajectories"] = _trajectory_figure(runs, out, settings)
    return {k: str(v.relative_to(out)) for k, v in drawn.items() if v is not None}
