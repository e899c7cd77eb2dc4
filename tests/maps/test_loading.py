"""load_map: a built-in name, a map_server YAML or a .npy grid; cached per process."""

import os

import numpy as np
import pytest

from flowbelief.maps import MapError, builtin_map, load_map, save_ros_map
from flowbelief.maps.loading import clear_cache


@pytest.fixture(autouse=True)
def _fresh_cache():
    clear_cache()
    yield
    clear_cache()


def touch_later(path):
    """Move ``path``'s modification time on by a second (as an edit would)."""
    status = os.stat(path)
    os.utime(path, ns=(status.st_atime_ns, status.st_mtime_ns + 10**9))


def test_the_three_forms(tmp_path):
    hall = load_map("hall")
    assert hall.name == "hall" and hall.fingerprint() == builtin_map("hall").fingerprint()
    save_ros_map(hall, tmp_path / "hall.yml")
    assert load_map(str(tmp_path / "hall.yml")).fingerprint() == hall.fingerprint()
    assert load_map(tmp_path / "hall.yml").fingerprint() == hall.fingerprint()
    np.save(tmp_path / "hall.npy", hall.occupied)
    m = load_map(str(tmp_path / "hall.npy"), resolution=0.1, origin=(-6.2, -4.2))
    assert np.array_equal(m.occupied, hall.occupied) and m.origin == hall.origin


def test_maps_are_cached_until_their_files_change(tmp_path):
    assert load_map("corridor") is load_map("corridor")
    path = save_ros_map(builtin_map("hall"), tmp_path / "map.yaml")
    first = load_map(str(path))
    assert load_map(str(path)) is first
    assert load_map(f"{tmp_path}/./map.yaml") is first  # the same file
    touch_later(tmp_path / "map.pgm")  # the image changes: read again
    second = load_map(str(path))
    assert second is not first and load_map(str(path)) is second
    touch_later(path)
    assert load_map(str(path)) is not second
    np.save(tmp_path / "g.npy", np.zeros((3, 3)))
    grid = load_map(str(tmp_path / "g.npy"), resolution=0.1)
    assert load_map(str(tmp_path / "g.npy"), resolution=0.1) is grid
    assert load_map(str(tmp_path / "g.npy"), resolution=0.2) is not grid
    assert load_map(str(tmp_path / "g.npy"), resolution=0.1, origin=(1, 0)) is not grid
    np.save(tmp_path / "g.npy", np.zeros((4, 3)))  # another size
    assert load_map(str(tmp_path / "g.npy"), resolution=0.1).shape == (4, 3)


def test_a_failed_load_is_not_cached(tmp_path):
    path = tmp_path / "g.npy"
    with pytest.raises(MapError, match="no such map file"):
        load_map(str(path), resolution=0.1)
    np.save(path, np.zeros((2, 2)))
    assert load_map(str(path), resolution=0.1).shape == (2, 2)


@pytest.mark.parametrize("source, kwargs, match", [
    ("maze", {}, "not a map; give a built-in map's name .corridor, hall."),
    ("map.pgm", {}, r"a ROS map_server YAML \(.yaml or .yml"),
    ("grid.npy", {}, "needs its resolution"),
    ("grid.npy", {"resolution": 0.1, "origin": 3}, "origin two numbers"),
    ("grid.npy", {"resolution": "fine"}, "resolution must be a number"),
    ("hall", {"resolution": 0.1}, "options of .npy grids only"),
    ("map.yaml", {"origin": (1.0, 0.0)}, "options of .npy grids only"),
    ("missing.yaml", {}, "no such map file"),
])
def test_what_is_refused(source, kwargs, match):
    with pytest.raises(MapError, match=match):
        load_map(source, **kwargs)
