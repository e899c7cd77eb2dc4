"""The ETH/UCY release reader (``flowbelief.data.eth_ucy``) and ``import --format eth-ucy``."""

import re

import numpy as np
import pytest
from click.testing import CliRunner

from flowbelief.cli import main
from flowbelief.data import hdf5
from flowbelief.data.eth_ucy import (
    DT,
    SCENES,
    EthUcyError,
    available_scenes,
    read_file,
    read_release,
    read_scene,
    read_split,
    release_folders,
)
from flowbelief.data.trajectories import DatasetError

from .eth_ucy_files import (
    HAND_WRITTEN,
    HAND_WRITTEN_TRAJECTORIES,
    STEP,
    make_release,
    release_tracks,
)


def scene_with(tmp_path, text, name="walk.txt", split="train"):
    """A scene folder with ``text`` as its only file of ``split`` (the others empty)."""
    scene = tmp_path / "eth"
    for s in ("train", "val", "test"):
        (scene / s).mkdir(parents=True, exist_ok=True)
    path = scene / split / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return scene, path


def expected_pieces(tracks, file):
    """``{name: (times, xy)}`` the reader must make of one file's tracks."""
    out = {}
    for t in tracks:
        cuts = np.nonzero(np.diff(t.frames) != STEP)[0] + 1
        pieces = list(zip(np.split(t.frames, cuts), np.split(t.xy, cuts), strict=True))
        for k, (frames, xy) in enumerate(pieces, 1):
            name = f"{file}:{t.ped}" + (f"#{k}" if len(pieces) > 1 else "")
            out[name] = (frames / 25.0, xy)
    return out


# --- the hand-written file -------------------------------------------------------------------
def test_hand_written_file_exactly(tmp_path):
    scene, path = scene_with(tmp_path, HAND_WRITTEN)
    data = read_split(scene, "train")
    # pedestrians in the order of their first row; a split track's pieces one after the other
    assert data.trajectory_names == ("walk.txt:2#1", "walk.txt:2#2", "walk.txt:1", "walk.txt:7")
    assert data.lengths.tolist() == [2, 2, 4, 1]
    assert data.observation_names == ("px", "py") and data.state_names == ()
    assert data.states.shape == (9, 0) and data.num_points == 9
    for m, name in enumerate(data.trajectory_names):
        times, xy = HAND_WRITTEN_TRAJECTORIES[name]
        np.testing.assert_allclose(data[m].times, times, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(data[m].observations, xy)
    steps = np.concatenate([np.diff(t.times) for t in data])
    np.testing.assert_allclose(steps, 0.4, rtol=0, atol=1e-12)
    assert DT == 0.4
    meta = data.metadata
    assert meta["layout"] == "imported" and meta["format"] == "eth-ucy"
    assert (meta["scene"], meta["split"]) == ("eth", "train")
    assert (meta["frame_step"], meta["dt"], meta["frame_rate"]) == (10, 0.4, 25.0)
    assert meta["files"] == [{"source": str(path), "rows": 9, "pedestrians": 3,
                              "trajectories": 4}]
    assert meta["split_at_gaps"] == {"tracks": 1, "trajectories": 2, "ids": ["walk.txt:2"]}
    assert meta["rows"] == 9 and meta["trajectories_read"] == 3
    assert data.default_target() == ("px", "py")
    one = read_file(path)
    assert one.trajectory_names == data.trajectory_names
    np.testing.assert_array_equal(one.observations, data.observations)


def test_floats_tabs_spaces_and_blank_lines(tmp_path):
    scene, _ = scene_with(tmp_path, "  0 3 1.5 -2\n\n10.0\t3.0   1.9\t-2.25\n\n")
    data = read_split(scene, "train")
    assert data.trajectory_names == ("walk.txt:3",)
    np.testing.assert_array_equal(data.times, [0.0, 0.4])
    np.testing.assert_array_equal(data.observations, [[1.5, -2.0], [1.9, -2.25]])


# --- a synthetic release ---------------------------------------------------------------------
def test_release_round_trip(tmp_path):
    root = make_release(tmp_path / "release")
    truth = release_tracks()
    assert available_scenes(root) == ["eth", "hotel"]
    lengths, gaps = [], 0
    for scene in ("eth", "hotel"):
        splits = read_scene(root, scene)
        assert list(splits) == ["train", "val", "test"]
        for split, data in splits.items():
            files = sorted(f for (s, sp, f) in truth if (s, sp) == (scene, split))
            assert 2 <= len(files) <= 3
            expected = {}
            for f in files:
                expected.update(expected_pieces(truth[(scene, split, f)], f))
            assert sorted(data.trajectory_names) == sorted(expected)
            assert len(data) == len(expected)
            assert data.num_points == sum(len(t) for t, _ in expected.values())
            for m, name in enumerate(data.trajectory_names):
                times, xy = expected[name]
                np.testing.assert_allclose(data[m].times, times, rtol=0, atol=1e-9)
                np.testing.assert_array_equal(data[m].observations, xy)
                if len(times) > 1:
                    np.testing.assert_allclose(np.diff(data[m].times), 0.4, atol=1e-9)
            tracks = [t for f in files for t in truth[(scene, split, f)]]
            split_tracks = sum(t.gap for t in tracks)
            meta = data.metadata
            assert meta["split_at_gaps"]["tracks"] == split_tracks > 0
            assert meta["trajectories_read"] == len(tracks) == 40 * len(files)
            assert len(data) == len(tracks) + split_tracks  # one-step gaps: two pieces each
            assert [f["source"] for f in meta["files"]] == [str(root / scene / split / f)
                                                              for f in files]
            assert (meta["scene"], meta["split"]) == (scene, split)
            lengths += data.lengths.tolist()
            gaps += split_tracks
    lengths = np.array(lengths)
    assert (lengths < 20).sum() > 50 and (lengths >= 20).sum() > 200 and gaps > 50


def test_the_synthetic_release_looks_like_the_real_one(tmp_path):
    root = make_release(tmp_path, scenes=("zara1",), pedestrians=30, seed=3)
    files = sorted((root / "zara1").glob("*/*.txt"))
    assert {f.parent.name for f in files} == {"train", "val", "test"}
    rows = np.loadtxt(files[0])
    frames, ids = rows[:, 0], rows[:, 1]
    assert np.all(np.diff(frames) >= 0) and np.all(frames % 10 == 0)
    assert any(np.any(np.diff(ids[frames == f]) < 0) for f in np.unique(frames))  # not by id
    assert np.unique(frames, return_counts=True)[1].max() >= 4  # several pedestrians a frame
    assert re.match(r"\d+\.0\t\d+\.0\t-?\d+\.\d\d\t-?\d+\.\d\d\n", files[0].read_text())
    data = read_split(root / "zara1", "train")
    speeds = np.concatenate([np.linalg.norm(np.diff(t.observations, axis=0), axis=1) / 0.4
                             for t in data if len(t.times) > 1])
    assert 1.0 < np.median(speeds) < 1.6


# --- bad input -------------------------------------------------------------------------------
BAD_FILES = [
    ("780 1 1 1\n790 1 2.0\n", 2, "3 values, expected 4 (frame, pedestrian id, x, y)"),
    ("780 1 1 1 1\n", 1, "5 values, expected 4"),
    ("780 1 1 1\n790 1 abc 2\n", 2, "the x 'abc' is not a number"),
    ("780 one 1 1\n", 1, "the pedestrian id 'one' is not a number"),
    ("780 1 1 1\n790 1 1 nan\n", 2, "the y is 'nan', not a finite number"),
    ("inf 1 1 1\n", 1, "the frame is 'inf', not a finite number"),
    ("780 1 1 1\n785 1 1 1\n", 2, "frame 785 is not a multiple of 10"),
    ("780.5 1 1 1\n", 1, "frame 780.5 is not a multiple of 10"),
    ("780 1 1 1\n780 2 1 1\n780 1 2 2\n", 3,
     "pedestrian 1 appears twice in frame 780 (first at line 1)"),
    ("780 1 1 1\n790 1 1 1\n\n780 2 1 1\n", 4,
     "frame 780 after frame 790 (line 2): frames go backwards"),
    (b"780 1 1 1\n790 1 \xff 1\n", 2, "not text"),
]


@pytest.mark.parametrize("text, line, problem", BAD_FILES)
def test_bad_rows_name_the_file_line_and_problem(tmp_path, text, line, problem):
    scene, path = scene_with(tmp_path, text)
    with pytest.raises(EthUcyError) as caught:
        read_split(scene, "train")
    message = str(caught.value)
    assert message.startswith(f"{path}, line {line}: ") and problem in message, message
    assert isinstance(caught.value, DatasetError) and isinstance(caught.value, ValueError)


@pytest.mark.parametrize("text", ["", "\n  \n\t\n"])
def test_an_empty_file_is_refused(tmp_path, text):
    scene, path = scene_with(tmp_path, text)
    with pytest.raises(EthUcyError, match=re.escape(f"{path}: empty file")):
        read_split(scene, "train")


def test_bad_folders(tmp_path):
    root = make_release(tmp_path / "release", scenes=("eth", "hotel"), pedestrians=3)
    for f in (root / "hotel" / "val").iterdir():
        f.unlink()
    (root / "hotel" / "val" / "notes.md").write_text("no recordings here\n")
    with pytest.raises(EthUcyError, match=re.escape(
            f"{root / 'hotel' / 'val'}: no .txt files in the 'val' split")):
        read_scene(root, "hotel")
    (root / "hotel" / "val" / "notes.md").unlink()
    (root / "hotel" / "val").rmdir()
    with pytest.raises(EthUcyError) as caught:
        read_scene(root, "hotel")
    assert str(caught.value).startswith(f"{root / 'hotel'}: the scene folder has no 'val' split")
    with pytest.raises(EthUcyError, match=re.escape(f"{root / 'hotel'}: the scene folder has "
                                                    "no 'val' split folder")):
        read_split(root / "hotel", "val")
    with pytest.raises(EthUcyError, match="no scene folder 'zara1' .*eth, hotel"):
        read_scene(root, "zara1")
    with pytest.raises(EthUcyError, match="unknown scene 'zara3'"):
        read_scene(root, "zara3")
    with pytest.raises(EthUcyError, match="unknown split 'validation'"):
        read_split(root / "eth", "validation")
    with pytest.raises(EthUcyError, match="no such folder"):
        available_scenes(tmp_path / "nowhere")
    assert available_scenes(tmp_path) == [] and set(available_scenes(root)) <= set(SCENES)


# --- the command -----------------------------------------------------------------------------
def test_import_command_writes_a_file_per_split(tmp_path):
    root = make_release(tmp_path / "release", pedestrians=8)
    out = tmp_path / "out"
    runner = CliRunner()
    args = ["import", "--format", "eth-ucy", str(root), "--out", str(out)]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    names = [f"{s}-{p}.h5" for s in ("eth", "hotel") for p in ("train", "val", "test")]
    assert sorted(p.name for p in out.iterdir()) == sorted(names)
    lines = result.output.splitlines()
    assert len(lines) == 6 and all(line.startswith("wrote ") for line in lines)
    for name, line in zip(names, lines, strict=True):
        scene, split = name[:-3].split("-")
        written = hdf5.load(out / name)
        read = read_split(root / scene, split)
        assert written.trajectory_names == read.trajectory_names
        np.testing.assert_array_equal(written.observations, read.observations)
        np.testing.assert_array_equal(written.times, read.times)
        assert written.metadata["scene"] == scene and written.metadata["dt"] == 0.4
        assert line.startswith(f"wrote {out / name}: {len(read)} trajectories, "
                               f"{read.num_points} points")
    # existing files are refused unless --force
    again = runner.invoke(main, args)
    assert again.exit_code == 1 and "exists" in again.output and "--force" in again.output
    assert "Traceback" not in again.output
    assert runner.invoke(main, args + ["--force"]).exit_code == 0
    # some scenes; one scene folder
    result = runner.invoke(main, ["import", "--format", "eth-ucy", str(root), "--out",
                                  str(tmp_path / "hotel"), "--scenes", "hotel"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "hotel").iterdir()) == sorted(names[3:])
    result = runner.invoke(main, ["import", "--format", "eth-ucy", str(root / "eth"),
                                  "--out", str(tmp_path / "eth")])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "eth").iterdir()) == sorted(names[:3])


def test_import_command_errors_are_one_clean_line(tmp_path):
    root = make_release(tmp_path / "release", pedestrians=4)
    bad = root / "hotel" / "test" / "hotel_test_0.txt"
    bad.write_text(bad.read_text() + "99990.0\t1.0\t1.00\n")
    lines = len(bad.read_text().splitlines())
    out = tmp_path / "out"
    (tmp_path / "file.h5").write_text("")
    runner = CliRunner()
    base = ["import", "--format", "eth-ucy", str(root), "--out", str(out)]
    for args, message in [
            (base, f"{bad}, line {lines}: 3 values, expected 4"),
            (base + ["--scenes", "eth,zara1"], "no scene folder 'zara1'"),
            (base + ["--scenes", "eth,zara3"], "unknown scene 'zara3'"),
            (base + ["--obs-cols", "x,y"], "--obs-cols: for CSV and Parquet tables"),
            (["import", "--format", "eth-ucy", str(tmp_path / "nowhere"), "--out", str(out)],
             "no such folder"),
            (["import", "--format", "eth-ucy", str(root / "eth" / "train"), "--out",
              str(out)], "neither the ETH/UCY release's root"),
            (["import", "--format", "eth-ucy", str(root), "--out", str(tmp_path / "file.h5")],
             "is a file"),
            (["import", str(bad), "--out", str(tmp_path / "x.h5"), "--obs-cols", "x",
              "--scenes", "eth"], "--scenes is for --format eth-ucy")]:
        result = runner.invoke(main, args)
        assert result.exit_code == 1, (args, result.output)
        assert result.output.startswith("Error: ") and message in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert not out.exists()  # nothing written when any file is bad
    assert runner.invoke(main, base + ["--scenes", "eth"]).exit_code == 0
    assert sorted(p.name for p in out.iterdir()) == ["eth-test.h5", "eth-train.h5",
                                                     "eth-val.h5"]


# --- the release as import reads it ----------------------------------------------------------
def test_read_release_keys_each_split_by_its_file_and_writes_nothing(tmp_path):
    root = make_release(tmp_path / "release", pedestrians=4)
    out = tmp_path / "out"
    read = read_release(root, out)
    assert list(read) == [out / f"{s}-{p}.h5" for s in ("eth", "hotel")
                          for p in ("train", "val", "test")]
    assert read[out / "hotel-val.h5"].trajectory_names == \
        read_split(root / "hotel", "val").trajectory_names
    assert not out.exists()
    # the scenes as text (import --scenes) or as names; one scene folder
    assert list(read_release(root, out, "hotel")) == list(read_release(root, out, ["hotel"]))
    assert list(read_release(root, out, " hotel ,eth")) == [
        out / f"{s}-{p}.h5" for s in ("hotel", "eth") for p in ("train", "val", "test")]
    assert list(release_folders(root / "eth")) == ["eth"]
    assert release_folders(root / "eth", "eth") == {"eth": root / "eth"}


def test_read_release_refuses_existing_files_unless_forced(tmp_path):
    root = make_release(tmp_path / "release", pedestrians=3)
    out = tmp_path / "out"
    out.mkdir()
    (out / "eth-val.h5").write_text("")
    (out / "hotel-test.h5").write_text("")
    with pytest.raises(FileExistsError, match=re.escape(
            f"{out / 'eth-val.h5'} exists (and 1 more of the outputs); pass --force")):
        read_release(root, out)
    assert len(read_release(root, out, force=True)) == 6
    with pytest.raises(FileExistsError, match=re.escape(f"{out / 'hotel-test.h5'} exists; ")):
        read_release(root, out, ["hotel"])


@pytest.mark.parametrize(("scenes", "message"), [
    ("eth,,hotel", "--scenes takes comma-separated scene names, got 'eth,,hotel'"),
    ("eth,hotel,eth", "--scenes names eth more than once"),
    ("eth,zara3", "--scenes: unknown scene 'zara3'; the scenes are eth, hotel, univ, zara1, "
                  "zara2"),
    ("zara1", "no scene folder 'zara1' (scene folders there: eth, hotel)"),
])
def test_bad_scenes_are_named(tmp_path, scenes, message):
    root = make_release(tmp_path / "release", pedestrians=2)
    with pytest.raises(EthUcyError, match=re.escape(message)):
        read_release(root, tmp_path / "out", scenes)


def test_bad_release_paths_are_named(tmp_path):
    root = make_release(tmp_path / "release", pedestrians=2)
    (tmp_path / "file.txt").write_text("")
    (tmp_path / "empty").mkdir()
    for path, out, message in [
            (tmp_path / "nowhere", tmp_path / "out", f"{tmp_path / 'nowhere'}: no such folder"),
            (tmp_path / "file.txt", tmp_path / "out", "file.txt: not a folder; --format "
                                                      "eth-ucy takes the release's root"),
            (root, tmp_path / "file.txt", "file.txt is a file; with --format eth-ucy it names "
                                          "a folder"),
            (tmp_path / "empty", tmp_path / "out", "empty: neither the ETH/UCY release's root "
                                                   "(no scene folder eth, hotel, univ, zara1, "
                                                   "zara2 in it) nor a scene folder")]:
        with pytest.raises(EthUcyError, match=re.escape(message)):
            read_release(path, out)
    with pytest.raises(EthUcyError, match=re.escape(
            f"{root / 'eth'} is the scene folder of 'eth'; --scenes hotel names other scenes")):
        read_release(root / "eth", tmp_path / "out", "hotel")

