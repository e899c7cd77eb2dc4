import numpy as np
import pytest
import torch

from flowbelief.data.inputs import InputConfig, reference_columns
from flowbelief.data.tasks import Standardizer, TaskConfig, build_task
from flowbelief.data.trajectories import DatasetError
from tests.data.angles import pendulum

CONFIGS = [
    TaskConfig(kind="temporal"),
    TaskConfig(kind="history"),
    TaskConfig(kind="history", window=5),
    TaskConfig(kind="history", known_time=True),
    TaskConfig(kind="filter"),
    TaskConfig(kind="filter", window=3, min_history=2),
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.kind}-{c.window}-{c.known_time}")
def test_task_matches_slow_reference(bimodal_small, config):
    data = build_task(bimodal_small, config)
    reference = slow_pairs(bimodal_small, config)
    assert len(data) == len(reference)
    batch = data.batch()
    for p in np.random.default_rng(0).choice(len(data), 200, replace=False):
        ctx, target, query = reference[p]
        length = int(batch.lengths[p])
        assert length == len(ctx)
        assert torch.allclose(batch.context[p, :length].double(), torch.tensor(ctx), atol=1e-4)
        assert torch.all(batch.context[p, length:] == 0)
        assert torch.allclose(batch.target[p].double(), torch.tensor(target), atol=1e-4)
        if query is not None:
            assert float(batch.query[p, 0]) == pytest.approx(query[0], abs=1e-5)


def test_history_definition(bimodal_small):
    data = build_task(bimodal_small, TaskConfig(kind="history"))
    lengths = bimodal_small.lengths
    assert len(data) == np.maximum(lengths - 5, 0).sum()
    assert int(data.lengths.min()) == 5
    # the target is never in its own context: its time is later than every context time
    batch = data.batch(torch.arange(50))
    last = batch.context[torch.arange(50), batch.lengths - 1, 2]
    assert torch.all(torch.as_tensor(data.target_time[:50], dtype=torch.float32) > last)


def test_temporal_drops_point_masses(unimodal_small):
    data = build_task(unimodal_small, TaskConfig(kind="temporal"))
    assert data.target_time.min() >= 0.25
    assert data.feature_dim == 1 and int(data.lengths.max()) == 1


def test_standardizer_published_convention(bimodal_small):
    data = build_task(bimodal_small, TaskConfig(kind="history"))
    s = data.fit_standardizer(bimodal_small)
    obs = bimodal_small.observations
    assert np.allclose(s.target_loc, obs.mean(0)) and np.allclose(s.target_scale, obs.std(0))
    assert np.allclose(s.context_loc, [*obs.mean(0), 0.0])
    assert np.allclose(s.context_scale, [*obs.std(0), 1.0])


def test_no_pairs_is_a_clear_error(bimodal_small):
    with pytest.raises(DatasetError, match="yields no"):
        build_task(bimodal_small.subset([0]), TaskConfig(kind="history", min_history=1000))


def test_missing_target_column(bimodal_small):
    with pytest.raises(DatasetError, match="not in this dataset"):
        build_task(bimodal_small, TaskConfig(target=("z",)))


@pytest.mark.parametrize("bad", [{"kind": "forecast"}, {"window": 0}, {"min_history": 0},
                                 {"kind": "filter", "known_time": True}])
def test_bad_task_options(bad):
    with pytest.raises(ValueError):
        TaskConfig(**bad)


# --- horizons, observation targets, default targets -------------------------------------
def _irregular(trajectories=40, seed=0, states=True):
    """Imported-style data: irregular times (some points on a 0.1 s grid, some jittered)."""
    from flowbelief.data.trajectories import TrajectoryDataset

    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 25, trajectories)
    times = np.concatenate([np.cumsum(np.where(rng.random(n) < 0.5, 0.1,
                                               rng.uniform(0.05, 0.3, n))) for n in lengths])
    n = int(lengths.sum())
    return TrajectoryDataset(
        times=times, observations=rng.normal(size=(n, 3)),
        states=rng.normal(size=(n, 2)) if states else np.zeros((n, 0)),
        offsets=np.concatenate([[0], np.cumsum(lengths)]),
        observation_names=("a", "b", "c"), state_names=("u", "v") if states else (),
        metadata={"layout": "imported"})


HORIZONS = [
    TaskConfig(kind="history", horizon=3, min_history=2),
    TaskConfig(kind="history", horizon=2, window=4, known_time=True),
    TaskConfig(kind="history", horizon_seconds=0.5, horizon_tolerance=0.04, min_history=1),
    TaskConfig(kind="history", horizon_seconds=0.3, known_time=True, min_history=3, window=2),
    TaskConfig(kind="history", target=("b", "a"), min_history=2),
    TaskConfig(kind="temporal", target=("c",), min_time=0.0),
]


@pytest.mark.parametrize("config", HORIZONS, ids=lambda c: f"{c.kind}-{c.horizon}-"
                         f"{c.horizon_seconds}-{c.target}")
def test_horizons_and_observation_targets_match_the_slow_reference(config):
    dataset = _irregular()
    data = build_task(dataset, config)
    reference = slow_pairs(dataset, config)
    assert len(data) == len(reference) > 20
    batch = data.batch()
    for p in range(len(data)):
        ctx, target, query = reference[p]
        length = int(batch.lengths[p])
        assert length == len(ctx)
        assert torch.allclose(batch.context[p, :length].double(), torch.tensor(ctx), atol=1e-5)
        assert torch.allclose(batch.target[p].double(), torch.tensor(target), atol=1e-6)
        if query is not None:
            assert float(batch.query[p, 0]) == pytest.approx(query[0], abs=1e-5)
    if config.kind == "history":
        last = dataset.times[(data.starts + data.lengths - 1).numpy()]
        ahead = data.target_time - last
        if config.horizon_seconds is not None:
            assert np.all(np.abs(ahead - config.horizon_seconds) <= config.tolerance + 1e-9)
        else:
            steps = data.target_index - (data.starts + data.lengths - 1).numpy()
            assert np.all(steps == config.horizon) and np.all(ahead > 0)


def test_seconds_horizon_on_a_regular_grid_needs_no_tolerance():
    from flowbelief.vehicle.model import VehicleConfig
    from flowbelief.vehicle.simulator import simulate

    dataset = simulate(VehicleConfig(keep_prob=1.0), 5, seed=0)
    data = build_task(dataset, TaskConfig(kind="history", horizon_seconds=1.0))
    steps = data.target_index - (data.starts + data.lengths - 1).numpy()
    assert np.all(steps == 10) and len(data) == 5 * (151 - 5 - 10 + 1)


def test_default_target_and_resolution():
    with_states, without = _irregular(), _irregular(states=False)
    assert TaskConfig().resolved(with_states).target == ("u", "v")
    assert TaskConfig().resolved(without).target == ("a", "b", "c")
    data = build_task(without, TaskConfig(min_history=2))
    assert data.config.target == ("a", "b", "c")
    np.testing.assert_allclose(data.targets.numpy(), without.observations[data.target_index],
                               rtol=1e-6)
    # forecast targets share the observations' scaling; imported times are standardized
    s = data.fit_standardizer(without)
    np.testing.assert_allclose(s.target_loc, without.observations.mean(0))
    np.testing.assert_allclose(s.context_loc[-1], without.times.mean())
    with pytest.raises(DatasetError, match="observation columns, already in its context"):
        TaskConfig(kind="filter", target=("a",)).resolved(with_states)
    with pytest.raises(DatasetError, match="not in this dataset"):
        TaskConfig(target=("w",)).resolved(with_states)


def test_short_trajectories_are_counted(bimodal_small):
    config = TaskConfig(kind="history", horizon=4)
    data = build_task(bimodal_small, config)
    assert config.min_points == 9
    assert data.skipped == int(np.sum(bimodal_small.lengths < 9)) > 0
    assert data.subset(np.arange(10)).skipped == data.skipped


@pytest.mark.parametrize("bad, message", [
    ({"horizon": 0}, "horizon must be a positive"),
    ({"horizon": 2, "horizon_seconds": 1.0}, "not both"),
    ({"horizon_seconds": -1.0}, "horizon_seconds must be positive"),
    ({"horizon_tolerance": 0.1}, "with horizon_seconds .history. or step_seconds"),
    ({"horizon_seconds": 1.0, "horizon_tolerance": 1.0}, "horizon_tolerance must lie"),
    ({"kind": "filter", "horizon": 2}, "history task only"),
    ({"target": ("x", "x")}, "twice"),
])
def test_bad_horizon_options(bad, message):
    with pytest.raises(ValueError, match=message):
        TaskConfig(**bad)


def same_partition(a, b):
    """Whether two id vectors group the rows alike."""
    return torch.equal(a[:, None] == a[None], b[:, None] == b[None])


@pytest.mark.parametrize("config", [TaskConfig(kind="history"), TaskConfig(kind="filter"),
                                    TaskConfig(kind="history", window=3)])
def test_batch_sequence_ids_mark_nested_contexts(bimodal_small, config):
    data = build_task(bimodal_small, config)
    batch = data.batch(torch.arange(min(len(data), 200)))
    ids, ctx, lengths = batch.sequence, batch.context, batch.lengths
    shared = ids[:, None] == ids[None]
    for i, j in shared.nonzero().tolist():
        common = int(min(lengths[i], lengths[j]))
        assert torch.equal(ctx[i, :common], ctx[j, :common])
    if config.window is None:  # whole histories nest: one sequence per trajectory
        assert same_partition(ids, torch.as_tensor(data.trajectory[:len(ids)]))
    else:  # sliding windows do not nest
        assert shared.sum() < 1.2 * len(ids)


# --- the pairs, built one trajectory at a time ---------------------------------------------
def slow_pairs(dataset, config):
    """A per-trajectory loop that builds the same pairs as ``build_task``.

    Returns:
        A list of ``(context (L, F), target (D,), query or None)`` in ``build_task``'s order.
    """
    config = config.resolved(dataset)
    values = dataset.columns(*config.target)
    out = []
    for m in range(len(dataset)):
        traj = dataset[m]
        target = values[dataset.offsets[m]:dataset.offsets[m + 1]]
        if config.kind == "temporal":
            for i, t in enumerate(traj.times):
                if t >= config.min_time:
                    out.append((np.array([[t]]), target[i], None))
            continue
        for i in range(config.min_history - 1, len(traj.times)):  # the last context point
            if config.kind == "filter":
                j = i
            elif config.horizon_seconds is None:
                j = i + config.horizon
            else:
                gaps = np.abs(traj.times - traj.times[i] - config.horizon_seconds)
                gaps[: i + 1] = np.inf
                j = int(np.argmin(gaps)) if len(gaps) else -1
                if gaps[j] > config.tolerance * (1 + 1e-6):
                    continue
            if j >= len(traj.times):
                continue
            ctx = np.concatenate([traj.observations[: i + 1], traj.times[: i + 1, None]], axis=1)
            if config.window is not None:
                ctx = ctx[-config.window:]
            query = np.array([traj.times[j]]) if config.known_time else None
            out.append((ctx, target[j], query))
    return out


# --- circular targets (angles named in the dataset's metadata) ------------------------------
FILTER = TaskConfig(kind="filter", min_history=2, target=("theta", "omega"))


def test_a_target_named_as_an_angle_is_circular_and_wrapped():
    raw = pendulum(seed=1)
    assert np.abs(raw.columns("theta")).max() > 2 * np.pi  # it turns over
    data = build_task(raw, FILTER)
    assert data.circular == (0,)
    theta = data.targets[:, 0].double()
    assert theta.min() >= -np.pi and theta.max() < np.pi
    # the same points of the circle as the raw angles; the other dimension untouched
    plain = build_task(pendulum(seed=1, angles=False), FILTER)
    assert plain.circular == ()
    assert torch.allclose(torch.cos(theta), torch.cos(plain.targets[:, 0].double()),
                          atol=1e-5)
    assert torch.allclose(torch.sin(theta), torch.sin(plain.targets[:, 0].double()),
                          atol=1e-5)
    assert torch.equal(data.targets[:, 1], plain.targets[:, 1])
    assert data.subset(np.arange(5)).circular == (0,)


def test_a_joint_target_is_circular_at_every_step():
    data = build_task(pendulum(), TaskConfig(kind="trajectory", steps=3, min_history=2,
                                             target=("omega", "theta")))
    assert data.circular == (1, 3, 5)
    assert data.targets[:, 1::2].abs().max() <= np.pi


def test_angles_in_the_metadata_must_be_columns():
    raw = pendulum(count=5)
    for angles, message in (("theta", "list of column names"), (["phi"], "not columns")):
        raw.metadata["angles"] = angles
        with pytest.raises(DatasetError, match=message):
            build_task(raw, FILTER)


def test_the_standardizer_never_standardizes_an_angle():
    raw = pendulum()
    data = build_task(raw, FILTER)
    # theta is observed as obs_theta: without angles it would be its reference
    assert reference_columns(FILTER.target, raw.observation_names) == (0, -1)
    assert reference_columns(FILTER.target, raw.observation_names, data.circular) == (-1, -1)
    s = data.fit_standardizer(inputs=InputConfig())  # reference = "last", deltas
    assert s.circular == (0,)
    for loc, scale in ((s.target_loc, s.target_scale), (s.head_loc, s.head_scale)):
        assert loc[0] == 0.0 and scale[0] == 1.0
        assert scale[1] != 1.0  # the angular speed is standardized
    plain = build_task(pendulum(angles=False), FILTER).fit_standardizer(inputs=InputConfig())
    assert plain.circular == () and plain.target_scale[0] != 1.0


def test_a_saved_standardizer_keeps_its_angles_and_old_files_load():
    s = build_task(pendulum(), FILTER).fit_standardizer(inputs=InputConfig())
    back = Standardizer.from_dict(s.to_dict())
    assert back.circular == (0,)
    assert all(np.array_equal(getattr(back, k), getattr(s, k)) for k in Standardizer.arrays())
    old = build_task(pendulum(angles=False), FILTER).fit_standardizer().to_dict()
    assert "circular" not in old  # without angles: the file as before
    assert Standardizer.from_dict(old).circular == ()
    # whatever is given, an angle's maps are the identity
    forced = Standardizer(np.array([5.0, 1.0]), np.array([3.0, 2.0]), np.zeros(3),
                          np.ones(3), np.zeros(0), np.ones(0), circular=[0])
    assert forced.target_loc.tolist() == [0.0, 1.0]
    assert forced.head_scale.tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="circular dimensions"):
        Standardizer(np.zeros(2), np.ones(2), np.zeros(3), np.ones(3), np.zeros(0),
                     np.ones(0), circular=(2,))
