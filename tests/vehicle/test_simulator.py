import numpy as np
import pytest

from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import nominal_trajectory, simulate


def test_nominal_trajectory_matches_reference():
    times, states = nominal_trajectory()
    assert times.shape == (151,) and states.shape == (151, 6)
    assert np.allclose(states[1, :2], [0.6, 0.0], atol=1e-4)
    assert times[-1] == pytest.approx(15.0)
    assert np.allclose(states[-1, :2], [78.7349, 34.3548], atol=1e-4)


def test_no_noise_simulation_follows_nominal():
    ds = simulate(VehicleConfig().noise_free(), 50, seed=1)
    times, states = nominal_trajectory()
    k = np.rint(ds.times / 0.1).astype(int)
    assert np.allclose(ds.states, states[k], atol=1e-12)
    assert np.array_equal(ds.observations, ds.states[:, :2])


def test_same_seed_same_bits_and_batching_does_not_matter():
    a = simulate(VehicleConfig.bimodal(), 12_345, seed=7)
    b = simulate(VehicleConfig.bimodal(), 12_345, seed=7)
    c = simulate(VehicleConfig.bimodal(), 12_345, seed=8)
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.offsets, c.offsets)
    # the first 10,000 trajectories are one block: a smaller run reproduces them exactly
    d = simulate(VehicleConfig.bimodal(), 10_000, seed=7)
    assert np.array_equal(a.offsets[:10_001], d.offsets)
    assert np.array_equal(a.states[: d.num_points], d.states)


def test_bimodal_split_is_about_half():
    ds = simulate(VehicleConfig.bimodal(keep_prob=1.0), 2000, seed=0)
    late = np.isclose(ds.times, 15.0)
    psi = ds.states[late, 5]
    assert set(np.unique(psi)) == {-1.0, 1.0}
    assert abs(np.mean(psi > 0) - 0.5) < 0.05
    # left branch (psi = -1) ends with smaller x than the right branch
    x = ds.states[late, 0]
    assert x[psi < 0].mean() < x[psi > 0].mean() - 20
    # before the switch all trajectories share the same mean path
    early = np.isclose(ds.times, 5.0)
    assert ds.states[early, 1].std() < 2.0


def test_keep_probability():
    ds = simulate(VehicleConfig(keep_prob=0.1), 4000, seed=2)
    rate = ds.num_points / (4000 * 151)
    assert abs(rate - 0.1) < 4 * np.sqrt(0.1 * 0.9 / (4000 * 151))
    full = simulate(VehicleConfig(keep_prob=1.0), 3, seed=2)
    assert np.all(full.lengths == 151)


def test_noise_statistics_match_parameters():
    cfg = VehicleConfig(keep_prob=1.0, sigma_v=0.05)
    ds = simulate(cfg, 3000, seed=5)
    v = ds.states[:, 3].reshape(3000, 151)
    steps = np.diff(v, axis=1)
    assert abs(steps.std() - 0.05) < 0.002
    obs_err = ds.observations - ds.states[:, :2]
    assert abs(obs_err.std() - 1.0) < 0.01
    assert abs(obs_err.mean()) < 0.01


def test_paper_text_variant_continuous_psi():
    ds = simulate(VehicleConfig.bimodal(variant="paper-text", keep_prob=1.0), 500, seed=0)
    psi = ds.states[np.isclose(ds.times, 15.0), 5]
    assert len(np.unique(psi)) == 500
    assert psi.min() >= -1 and psi.max() <= 1


@pytest.mark.parametrize("n", [0, -5, 2.5, True])
def test_bad_counts(n):
    with pytest.raises(ValueError, match="positive integer"):
        simulate(VehicleConfig(), n)


def test_chunked_simulation_file_equals_in_memory_bit_for_bit(tmp_path, monkeypatch):
    import flowbelief.vehicle.simulator as dynamics
    from flowbelief.data import hdf5 as datasets
    from flowbelief.vehicle.simulator import merge_parts, part_blocks, simulate_file

    monkeypatch.setattr(dynamics, "CHUNK", 40)  # 5 blocks from 190 trajectories, quickly
    config = VehicleConfig.bimodal()
    whole = simulate(config, 190, seed=9)
    simulate_file(config, 190, tmp_path / "one.h5", seed=9)
    one = datasets.load(tmp_path / "one.h5")
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(one, name), getattr(whole, name))
    assert one.metadata == whole.metadata
    assert [list(part_blocks(190, i, 3)) for i in range(3)] == [[0], [1, 2], [3, 4]]
    parts = [simulate_file(config, 190, tmp_path / f"part{i}.h5", seed=9, part=(i, 3))
             for i in (2, 0, 1)]
    merge_parts(parts, tmp_path / "merged.h5")
    merged = datasets.load(tmp_path / "merged.h5")
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(merged, name), getattr(whole, name))
    assert merged.metadata == whole.metadata
    with pytest.raises(ValueError, match="missing"):
        merge_parts(parts[:2], tmp_path / "bad.h5")
    with pytest.raises(ValueError, match="another simulation"):
        other = simulate_file(config, 190, tmp_path / "other.h5", seed=8, part=(1, 3))
        merge_parts([parts[0], parts[1], other], tmp_path / "bad.h5")
    with pytest.raises(ValueError, match="no block"):
        simulate_file(config, 50, tmp_path / "tiny.h5", part=(0, 3))


def test_simulation_on_worker_processes_gives_the_same_file(tmp_path):
    from flowbelief.data import hdf5 as datasets
    from flowbelief.vehicle.simulator import simulate_file

    config = VehicleConfig(horizon=2.0)  # short trajectories: 3 blocks in about a second
    whole = simulate(config, 25_000, seed=4)
    simulate_file(config, 25_000, tmp_path / "w.h5", seed=4, workers=2)
    made = datasets.load(tmp_path / "w.h5")
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(made, name), getattr(whole, name))


def test_simulated_files_name_their_generator_and_old_names_still_merge(tmp_path,
                                                                        monkeypatch):
    import flowbelief.vehicle.simulator as simulator
    from flowbelief.data import hdf5 as datasets

    monkeypatch.setattr(simulator, "CHUNK", 40)  # 2 blocks from 60 trajectories
    config = VehicleConfig(horizon=2.0)
    whole = simulate(config, 60, seed=3)
    assert whole.metadata["generator"] == "flowbelief.vehicle.simulator.simulate"
    new = simulator.simulate_file(config, 60, tmp_path / "p1.h5", seed=3, part=(1, 2))
    monkeypatch.setattr(simulator, "GENERATOR", "flowbelief.dynamics.simulate")
    old = simulator.simulate_file(config, 60, tmp_path / "p0.h5", seed=3, part=(0, 2))
    assert datasets.load(old).metadata["generator"] == "flowbelief.dynamics.simulate"
    monkeypatch.undo()
    monkeypatch.setattr(simulator, "CHUNK", 40)
    merged = datasets.load(simulator.merge_parts([old, new], tmp_path / "m.h5"))
    assert merged.metadata == whole.metadata
    assert np.array_equal(merged.states, whole.states)
