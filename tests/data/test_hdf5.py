import h5py
import numpy as np
import pytest

from flowbelief.data import hdf5 as datasets
from flowbelief.data.published import load_published, save_published
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset


def _equal(a, b):
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_round_trip_keeps_everything(tmp_path, bimodal_small):
    path = datasets.save(bimodal_small, tmp_path / "d.h5")
    back = datasets.load(path)
    _equal(back, bimodal_small)
    assert back.state_names == bimodal_small.state_names
    assert back.metadata["vehicle"]["scenario"] == "bimodal"
    assert back.metadata["seed"] == 3
    with h5py.File(path) as f:
        assert f["times"].compression == "gzip" and f["times"].chunks is not None


def test_published_layout_round_trip(tmp_path, bimodal_small):
    path = save_published(bimodal_small, tmp_path / "p.h5")
    with h5py.File(path) as f:
        assert f["position"].shape == (2, bimodal_small.num_points)
        assert f["time"].shape == (bimodal_small.num_points,)
    back = datasets.load(path)  # load() detects the layout
    assert np.array_equal(back.positions(), bimodal_small.positions())
    assert np.array_equal(back.times, bimodal_small.times)
    # trajectories split where time does not increase: every boundary of the source is one,
    # except where adjacent trajectories happen to keep increasing
    assert set(back.offsets) <= set(bimodal_small.offsets)
    assert len(back) >= 0.95 * len(bimodal_small)


def test_published_import_adds_observation_noise(tmp_path):
    with h5py.File(tmp_path / "p.h5", "w") as f:
        f["position"] = np.array([[0.0, 1.0, 2.0, 0.0, 5.0], [0.0, 0.5, 1.0, 0.0, 2.0]])
        f["time"] = np.array([0.0, 0.1, 0.2, 0.0, 0.3])
    ds = load_published(tmp_path / "p.h5", obs_sigma=1.0, seed=0)
    assert list(ds.lengths) == [3, 2]
    assert not np.allclose(ds.observations, ds.positions())


def test_atomic_write_leaves_no_partial_file(tmp_path, bimodal_small, monkeypatch):
    target = tmp_path / "d.h5"
    datasets.save(bimodal_small, target)
    before = target.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(datasets, "_digest", boom)
    with pytest.raises(RuntimeError):
        datasets.save(bimodal_small, target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]


def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        datasets.load(tmp_path / "nope.h5")


def test_truncated_file(tmp_path, bimodal_small):
    path = datasets.save(bimodal_small, tmp_path / "d.h5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="d.h5"):
        datasets.load(path)


def test_not_hdf5(tmp_path):
    path = tmp_path / "x.h5"
    path.write_text("hello")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        datasets.load(path)


def test_wrong_layout(tmp_path):
    with h5py.File(tmp_path / "w.h5", "w") as f:
        f["something"] = np.zeros(3)
    with pytest.raises(DatasetError, match="not a flowbelief trajectory file"):
        datasets.load(tmp_path / "w.h5")


def test_bit_flip_detected_by_checksum(tmp_path, bimodal_small):
    path = datasets.save(bimodal_small, tmp_path / "d.h5")
    with h5py.File(path, "r+") as f:
        data = f["observations"][()]
        data[10, 0] += 1e-9
        f["observations"][...] = data
    with pytest.raises(DatasetError, match="corrupted or truncated"):
        datasets.load(path)  # the whole-file seal sees it first
    with open(path, "r+b") as handle:
        handle.write(bytes(100))  # without the seal, the array's own checksum sees it
    with pytest.raises(DatasetError, match="observations.*corrupted"):
        datasets.load(path)


def _tiny(**over):
    args = dict(times=[0.0, 0.1, 0.0], states=np.zeros((3, 2)), observations=np.zeros((3, 2)),
                offsets=[0, 2, 3], state_names=("x", "y"))
    args.update(over)
    return TrajectoryDataset(**args)


def test_container_validation():
    assert len(_tiny()) == 2
    with pytest.raises(DatasetError, match="NaN"):
        _tiny(observations=np.array([[0, np.nan], [0, 0], [0, 0]]))
    with pytest.raises(DatasetError, match="increase strictly"):
        _tiny(times=[0.0, 0.0, 0.0])
    with pytest.raises(DatasetError, match="offsets"):
        _tiny(offsets=[0, 2, 4])
    with pytest.raises(DatasetError, match="states must have shape"):
        _tiny(states=np.zeros((2, 2)))


def test_subset_and_access(bimodal_small):
    sub = bimodal_small.subset([5, 2])
    assert len(sub) == 2
    assert np.array_equal(sub[0].times, bimodal_small[5].times)
    assert np.array_equal(sub[1].observations, bimodal_small[2].observations)


def test_split_by_trajectory_is_disjoint_and_seeded(bimodal_small):
    parts = bimodal_small.split((0.6, 0.2, 0.2), seed=1)
    assert [len(p) for p in parts] == [180, 60, 60]
    keys = [set(map(tuple, p.observations)) for p in parts]  # noisy: unique per point
    assert not (keys[0] & keys[1]) and not (keys[0] & keys[2]) and not (keys[1] & keys[2])
    assert sum(p.num_points for p in parts) == bimodal_small.num_points
    again = bimodal_small.split((0.6, 0.2, 0.2), seed=1)
    assert np.array_equal(again[2].states, parts[2].states)
    with pytest.raises(ValueError, match="sum to 1"):
        bimodal_small.split((0.5, 0.2))


def _same(a, b):
    for name in ("times", "states", "observations", "offsets"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.state_names == b.state_names and a.observation_names == b.observation_names
    assert a.metadata == b.metadata


def test_writer_appends_blocks_into_the_file_save_writes(tmp_path, bimodal_small):
    from flowbelief.data.hdf5 import TrajectoryFile, TrajectoryWriter
    from flowbelief.data.trajectories import concatenate

    blocks = [bimodal_small.subset(range(0, 120)), bimodal_small.subset(range(120, 300))]
    with TrajectoryWriter(tmp_path / "w.h5", bimodal_small.metadata) as writer:
        for block in blocks:
            writer.append(block)
        assert not (tmp_path / "w.h5").exists()  # appears only when finished
    _same(datasets.load(tmp_path / "w.h5"), bimodal_small)  # checksums verified by load
    _same(concatenate(blocks, bimodal_small.metadata), bimodal_small)
    with TrajectoryFile(tmp_path / "w.h5") as f:
        assert len(f) == 300 and f.num_points == bimodal_small.num_points
        _same(f.read(100, 150), bimodal_small.subset(range(100, 150)))
        _same(f.read(290, 400), bimodal_small.subset(range(290, 300)))


def test_writer_leaves_nothing_on_failure(tmp_path, bimodal_small):
    from flowbelief.data.hdf5 import TrajectoryWriter

    with pytest.raises(RuntimeError), TrajectoryWriter(tmp_path / "w.h5") as writer:
        writer.append(bimodal_small)
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    other = datasets.TrajectoryDataset(bimodal_small.times, bimodal_small.states[:, :2],
                                       bimodal_small.observations, bimodal_small.offsets,
                                       ("x", "y"), bimodal_small.observation_names)
    with pytest.raises(DatasetError, match="differ"), TrajectoryWriter(tmp_path / "w.h5") as w:
        w.append(bimodal_small)
        w.append(other)
    assert list(tmp_path.iterdir()) == []


def test_trajectory_names_columns_and_default_target(tmp_path, bimodal_small):
    small = bimodal_small.subset([0, 1, 2])
    named = TrajectoryDataset(small.times, small.states, small.observations, small.offsets,
                              small.state_names, small.observation_names, {},
                              trajectory_names=["a", "b", "c"])
    back = datasets.load(datasets.save(named, tmp_path / "n.h5"))
    assert back.trajectory_names == ("a", "b", "c")
    assert back.subset([2, 0]).trajectory_names == ("c", "a")
    assert datasets.load(datasets.save(small, tmp_path / "u.h5")).trajectory_names == ()
    np.testing.assert_array_equal(back.columns("obs_y", "x"),
                                  np.stack([small.observations[:, 1], small.states[:, 0]], 1))
    assert back.default_target() == ("x", "y")
    with pytest.raises(DatasetError, match="not in this dataset"):
        back.columns("speed")
    with pytest.raises(DatasetError, match="2 trajectory names for 3"):
        TrajectoryDataset(small.times, small.states, small.observations, small.offsets,
                          trajectory_names=["a", "b"])
    with pytest.raises(DatasetError, match="unique across states and observations"):
        TrajectoryDataset(small.times, small.states[:, :2], small.observations, small.offsets,
                          state_names=("x", "y"), observation_names=("x", "obs_y"))


def test_writer_files_are_sealed_and_checksummed_like_save(tmp_path, bimodal_small):
    """The chunked writer stores what ``save`` stores: the attributes with their checksum
    (trajectory names included), every array's SHA-256 and the seal of the whole file."""
    from flowbelief.data.hdf5 import TrajectoryFile, TrajectoryWriter
    from flowbelief.data.seal import SEAL

    small = bimodal_small.subset(range(40))
    named = TrajectoryDataset(small.times, small.states, small.observations, small.offsets,
                              small.state_names, small.observation_names, small.metadata,
                              trajectory_names=[f"t{m}" for m in range(40)])
    saved = datasets.save(named, tmp_path / "saved.h5")
    with TrajectoryWriter(tmp_path / "written.h5", named.metadata) as writer:
        writer.append(named.subset(range(15)))
        writer.append(named.subset(range(15, 40)))
    written = tmp_path / "written.h5"
    with h5py.File(saved) as a, h5py.File(written) as b:
        assert dict(a.attrs) == dict(b.attrs)  # the same attributes and digests
    assert written.read_bytes()[:len(SEAL)] == SEAL
    back = datasets.load(written)
    _same(back, named)
    assert back.trajectory_names == named.trajectory_names
    with TrajectoryFile(written) as f:
        assert f.read(10, 20).trajectory_names == tuple(f"t{m}" for m in range(10, 20))
        assert f.template().default_target() == ("x", "y") and len(f.template()) == 0
    with pytest.raises(DatasetError, match="trajectory names and others not"), \
            TrajectoryWriter(tmp_path / "mixed.h5") as writer:
        writer.append(named.subset(range(5)))
        writer.append(small.subset(range(5, 10)))
    assert not (tmp_path / "mixed.h5").exists()


def test_trajectory_file_verifies_at_open(tmp_path, bimodal_small):
    """Opening a ``TrajectoryFile`` checks the seal (a flipped bit anywhere is reported) and,
    for a file without a seal, every array's checksum."""
    from flowbelief.data.hdf5 import TrajectoryFile

    path = datasets.save(bimodal_small, tmp_path / "d.h5")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 4
    (tmp_path / "flipped.h5").write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="flipped.h5: corrupted or truncated"):
        TrajectoryFile(tmp_path / "flipped.h5")
    (tmp_path / "cut.h5").write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="cut.h5: corrupted or truncated"):
        TrajectoryFile(tmp_path / "cut.h5")
    unsealed = tmp_path / "unsealed.h5"
    unsealed.write_bytes(path.read_bytes())
    with h5py.File(unsealed, "r+") as f:  # another program changes a value (no seal now)
        f["times"][3] = f["times"][3] + 1e-3
    with open(unsealed, "r+b") as handle:
        handle.write(bytes(80))
    with pytest.raises(DatasetError, match="dataset 'times' is corrupted"):
        TrajectoryFile(unsealed)
    with pytest.raises(DatasetError, match="dataset 'times' is corrupted"):
        datasets.load(unsealed)


def test_writer_takes_data_without_states(tmp_path, bimodal_small):
    from flowbelief.data.hdf5 import TrajectoryFile, TrajectoryWriter

    small = bimodal_small.subset(range(30))
    recorded = TrajectoryDataset(small.times, np.zeros((small.num_points, 0)),
                                 small.observations, small.offsets, (), ("px", "py"),
                                 {"layout": "imported"})
    with TrajectoryWriter(tmp_path / "r.h5", recorded.metadata) as writer:
        writer.append(recorded.subset(range(10)))
        writer.append(recorded.subset(range(10, 30)))
    _same(datasets.load(tmp_path / "r.h5"), recorded)
    with TrajectoryFile(tmp_path / "r.h5") as f:
        _same(f.read(5, 12), recorded.subset(range(5, 12)))
        assert f.template().default_target() == ("px", "py")
