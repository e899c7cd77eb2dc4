"""The report's figure helpers: panel layout (labels clear of the titles below), beliefs
drawn as contours or, for a mixture too large to grid, as samples."""

import matplotlib.pyplot as plt
import pytest
import torch
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from flowbelief.belief import Belief
from flowbelief.experiments import figures


def mixture(components: int) -> Belief:
    """A single 2-D Gaussian-mixture belief (as a filter's) of ``components`` components."""
    generator = torch.Generator().manual_seed(0)
    loc = torch.randn(1, components, 2, generator=generator, dtype=torch.float64) * 3
    scale = torch.eye(2, dtype=torch.float64).expand(1, components, 2, 2) * 0.5
    dist = MixtureSameFamily(Categorical(logits=torch.zeros(1, components, dtype=torch.float64)),
                             MultivariateNormal(loc, scale_tril=scale))
    return Belief(dist, single=True, samples=300)


def overlaps(fig) -> list[tuple[int, int]]:
    """Pairs (panel, panel below) where the title of the panel below overlaps the upper
    panel, its tick labels or its x label."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    found = []
    for i, upper in enumerate(axes):
        frame = upper.get_window_extent(renderer)
        xaxis = upper.xaxis.get_tightbbox(renderer)
        for j, lower in enumerate(axes):
            if lower.get_window_extent(renderer).y1 > frame.y0 or not lower.get_title():
                continue  # not a panel below this one
            title = lower.title.get_window_extent(renderer)
            if title.overlaps(xaxis) or title.overlaps(frame):
                found.append((i, j))
    return found


def labelled(fig, axes) -> None:
    for ax in axes:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("particle filter (Bayes-optimal ceiling)\na second line", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")


@pytest.mark.parametrize("count, shape", [(1, (1, 1)), (4, (1, 4)), (8, (2, 4)),
                                          (9, (3, 3)), (10, (3, 4))])
def test_panels_are_balanced_and_clear_of_each_other(count, shape):
    fig, axes = figures._panels(count, width=2.0, height=1.8)
    try:
        assert len(axes) == count
        assert fig.axes[0].get_subplotspec().get_gridspec().get_geometry() == shape
        assert sum(ax.get_visible() for ax in fig.axes) == count
        labelled(fig, axes)
        assert overlaps(fig) == []
    finally:
        plt.close(fig)


def test_the_overlap_check_sees_the_old_layout():
    """Without constrained layout, these panels' x labels run into the titles below."""
    fig, axes = plt.subplots(2, 4, figsize=(8.0, 3.6))
    try:
        labelled(fig, list(axes.ravel()))
        assert overlaps(fig)
    finally:
        plt.close(fig)


def test_a_small_mixture_is_drawn_as_contours():
    fig, ax = plt.subplots()
    try:
        note = figures._draw_belief(ax, mixture(72), {"grid": 30, "samples": 300})
        assert note == "" and ax.collections  # the contour sets
        assert ax.get_xlabel() == "x (m)"
    finally:
        plt.close(fig)


def test_a_mixture_too_large_to_grid_is_drawn_from_samples(monkeypatch):
    monkeypatch.setattr(figures, "MAX_GRID_COMPONENTS", 50)
    calls = []
    monkeypatch.setattr(figures, "plot_hpd", lambda *a, **k: calls.append(a))
    fig, ax = plt.subplots()
    try:
        note = figures._draw_belief(ax, mixture(60), {"grid": 30, "samples": 300})
        assert not calls and "60 components" in note and "samples" in note
        (points,) = ax.collections
        assert points.get_offsets().shape == (300, 2)
    finally:
        plt.close(fig)


def test_components_of_other_beliefs_is_zero():
    normal = MultivariateNormal(torch.zeros(1, 2), torch.eye(2).expand(1, 2, 2))
    assert figures._components(Belief(normal, single=True)) == 0
    assert figures._components(mixture(5)) == 5


def test_the_loss_figure_says_which_curve_is_a_known_time_loss(tmp_path, monkeypatch):
    """A gap-flow trains its known-time flow, whose loss (target time given) sits far below
    the other history models' (time unknown): its curve is labelled as such."""
    runs = {}
    for name, kind in (("history-lstm", "flow"), ("history-best", "gap-flow")):
        seed = tmp_path / "runs" / name / "seed0"
        seed.mkdir(parents=True)
        (seed / "loss.csv").write_text("iteration,train_loss\n1,4.0\n2,3.5\n")
        runs[name] = {"table": "II", "label": name, "summary": {"seeds": [0]},
                      "config": {"model": {"kind": kind}}}
    drawn = {}
    monkeypatch.setattr(figures, "plot_loss_curves",
                        lambda ax, curves, **kwargs: drawn.update(curves))
    assert figures._loss_figure(runs, tmp_path).exists()
    assert set(drawn) == {"history-lstm",
                          "history-best [its known-time flow's loss: target time given]"}
