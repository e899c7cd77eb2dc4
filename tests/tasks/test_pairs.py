"""Each task kind's pairs on a small hand-made dataset, frozen from the flat TaskConfig of
before the kinds (``build_task`` of version 0.1), and checked against them."""

import numpy as np
import pytest

from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.data.trajectories import TrajectoryDataset
from flowbelief.tasks.pairs import closest_points, context_ends, in_window

TIMES = [[0, 0.1, 0.2, 0.35, 0.4, 0.5], [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.41], [0, 0.1], []]


def small_dataset() -> TrajectoryDataset:
    """Four trajectories (6, 8, 2 and 0 points), irregular times; the state ``u`` is the
    row number, so a target reads as the row it was taken from."""
    lengths = [len(t) for t in TIMES]
    times = np.concatenate([np.asarray(t, float) for t in TIMES])
    traj = np.repeat(np.arange(len(TIMES)), lengths)
    local = np.concatenate([np.arange(k) for k in lengths])
    observations = np.stack([times, 100.0 * traj + local], axis=1)
    return TrajectoryDataset(times, np.arange(len(times), dtype=float)[:, None], observations,
                             np.concatenate([[0], np.cumsum(lengths)]), ("u",), ("a", "b"),
                             {"layout": "imported"})


# name: (task options, (context starts, context lengths, target rows, skipped trajectories))
FROZEN = {
    "temporal": (dict(kind="temporal", min_time=0.15), (
        [2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13], [1] * 11,
        [2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13], 2)),
    "history": (dict(kind="history", min_history=2), (
        [0, 0, 0, 0, 6, 6, 6, 6, 6, 6], [2, 3, 4, 5, 2, 3, 4, 5, 6, 7],
        [2, 3, 4, 5, 8, 9, 10, 11, 12, 13], 2)),
    "history-window-horizon": (dict(kind="history", min_history=2, window=2, horizon=2), (
        [0, 1, 2, 6, 7, 8, 9, 10], [2] * 8, [3, 4, 5, 9, 10, 11, 12, 13], 2)),
    "history-seconds": (dict(kind="history", min_history=1, horizon_seconds=0.2,
                             horizon_tolerance=0.01), (
        [0, 0, 6, 6, 6, 6, 6, 6, 6], [1, 3, 1, 2, 3, 4, 5, 6, 7],
        [2, 4, 7, 8, 9, 10, 11, 12, 13], 2)),
    "known-time": (dict(kind="history", min_history=3, known_time=True), (
        [0, 0, 0, 6, 6, 6, 6, 6], [3, 4, 5, 3, 4, 5, 6, 7], [3, 4, 5, 9, 10, 11, 12, 13], 2)),
    "filter": (dict(kind="filter", min_history=3, window=2), (
        [1, 2, 3, 4, 7, 8, 9, 10, 11, 12], [2] * 10, [2, 3, 4, 5, 8, 9, 10, 11, 12, 13], 2)),
    "trajectory": (dict(kind="trajectory", min_history=2, steps=2), (
        [0, 0, 0, 6, 6, 6, 6, 6], [2, 3, 4, 2, 3, 4, 5, 6],
        [[2, 3], [3, 4], [4, 5], [8, 9], [9, 10], [10, 11], [11, 12], [12, 13]], 2)),
    "trajectory-seconds": (dict(kind="trajectory", min_history=1, steps=2, step_seconds=0.2,
                                horizon_tolerance=0.01), (
        [0, 6, 6, 6, 6, 6, 6], [1, 1, 2, 3, 4, 5, 6],
        [[2, 4], [7, 8], [8, 9], [9, 10], [10, 11], [11, 12], [12, 13]], 2)),
}


@pytest.mark.parametrize("name", list(FROZEN))
def test_pairs_are_the_flat_task_configs(name):
    options, (starts, lengths, targets, skipped) = FROZEN[name]
    dataset = small_dataset()
    data = build_task(dataset, TaskConfig(**options, target=("u",)))
    assert data.starts.tolist() == starts and data.lengths.tolist() == lengths
    rows = data.targets.long()
    assert (rows.reshape(len(data), -1) if rows.shape[1] > 1 else rows[:, 0]).tolist() == \
        targets
    assert data.skipped == skipped
    pairs = data.config.pairs(dataset)  # the kind's hook gives the same rows
    assert pairs.starts.tolist() == starts and pairs.targets.tolist() == targets
    last = np.asarray(targets)[:, -1] if np.ndim(targets) == 2 else np.asarray(targets)
    np.testing.assert_array_equal(data.target_index, last)
    np.testing.assert_array_equal(data.target_time, dataset.times[last])
    if options.get("known_time"):
        np.testing.assert_allclose(data.query[:, 0].numpy(), dataset.times[last], rtol=1e-6)
    else:
        assert data.query is None
    sequence = options["kind"] != "temporal"
    assert data.feature_names == (("a", "b", "t") if sequence else ("t",))
    assert data.observation_dim == (2 if sequence else 0)


def test_context_ends_and_windows():
    dataset = small_dataset()
    traj, end = context_ends(dataset, 5, 1)  # contexts of >= 5 points with one point after
    assert traj.tolist() == [0, 1, 1, 1] and end.tolist() == [5, 5, 6, 7]
    pairs = in_window(dataset, traj, end, end, 3)
    assert pairs.starts.tolist() == [2, 8, 9, 10] and pairs.lengths.tolist() == [3, 3, 3, 3]
    assert pairs.targets.tolist() == [5, 11, 12, 13]


def test_closest_points_within_the_tolerance():
    dataset = small_dataset()
    traj, local, best = closest_points(dataset, 0.2, 0.01)
    assert traj.tolist() == np.repeat([0, 1, 2], [6, 8, 2]).tolist()
    assert local[:6].tolist() == list(range(6))
    # 0 -> 0.2 (row 2); 0.1 -> none (0.3 is missing); 0.2 -> 0.4 (row 4); 0.35 -> none
    assert best[:6].tolist() == [2, -1, 4, -1, -1, -1]
    assert best[12] == 13  # 1.2 -> 1.41 is within 0.01 of 1.4
