"""ROS map_server maps (YAML + PGM/PNG) and .npy grids: orientation, thresholds, negate,
unknown cells, the round trip, and one clear MapError per bad input."""

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from flowbelief.maps import (
    BUILTIN,
    MapError,
    OccupancyMap,
    builtin_map,
    load_npy_map,
    load_ros_map,
    save_ros_map,
)

FIELDS = {"resolution": 0.5, "origin": [1.0, 2.0, 0.0], "negate": 0,
          "occupied_thresh": 0.65, "free_thresh": 0.196}


def pgm(path, pixels, plain=False):
    """Write ``pixels`` ``[rows, cols]`` (image order) as an 8-bit PGM by hand."""
    pixels = np.asarray(pixels, np.uint8)
    rows, cols = pixels.shape
    if plain:
        body = "\n".join(" ".join(str(v) for v in row) for row in pixels)
        path.write_bytes(f"P2\n# a comment\n{cols} {rows}\n255\n{body}\n".encode())
    else:
        path.write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + pixels.tobytes())
    return path


def ros_map(tmp_path, pixels=None, image="map.pgm", **fields):
    """A YAML (its fields: FIELDS updated by ``fields``; None removes one) and, given
    ``pixels``, its PGM."""
    if pixels is not None:
        pgm(tmp_path / (image if isinstance(image, str) else "map.pgm"), pixels)
    data = {"image": image, **FIELDS, **fields}
    path = tmp_path / "map.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in data.items() if v is not None}))
    return path


# 3 rows x 4 columns, image order: occupied at the top-left, unknown at the bottom-right
PIXELS = [[0, 254, 254, 254],
          [254, 254, 254, 254],
          [254, 254, 254, 205]]


def check_orientation(m):
    assert m.shape == (3, 4)
    assert m.occupied[-1, 0] and m.occupied.sum() == 1  # the image's top is the last row
    assert not m.free[0, -1] and not m.occupied[0, -1]  # unknown at the grid's row 0
    assert m.free.sum() == 10


def test_a_pgm_is_read_with_row_zero_at_the_lowest_y(tmp_path):
    m = load_ros_map(ros_map(tmp_path, PIXELS))
    check_orientation(m)
    assert m.resolution == 0.5 and m.origin == (1.0, 2.0)
    assert m.name == str(tmp_path / "map.yaml")
    # the occupied pixel covers x in [1, 1.5), y in [3, 3.5): the map's top-left corner
    points = torch.tensor([[1.2, 3.4], [1.2, 2.9], [2.9, 2.1]], dtype=torch.float64)
    row, col, inside = m.cells(points)
    assert row.tolist() == [2, 1, 0] and col.tolist() == [0, 0, 3] and inside.all()
    assert m.is_free(points).tolist() == [False, True, False]


def test_a_plain_pgm_and_an_absolute_image_path(tmp_path):
    image = pgm(tmp_path / "plain.pgm", PIXELS, plain=True)
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "map.yaml"
    path.write_text(yaml.safe_dump({"image": str(image), **FIELDS}))
    check_orientation(load_ros_map(path))


def test_pngs_grey_rgb_and_rgba(tmp_path):
    grey = np.asarray(PIXELS, np.uint8)
    Image.fromarray(grey).save(tmp_path / "grey.png")
    check_orientation(load_ros_map(ros_map(tmp_path, image="grey.png")))
    rgba = np.stack([grey, grey, grey, np.full_like(grey, 255)], axis=-1)
    rgba[0, 0, 3] = 0  # alpha is ignored: the black pixel stays occupied
    rgba[2, 0] = (0, 255, 0, 255)  # R, G, B's mean 85: p = 0.667, occupied
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    m = load_ros_map(ros_map(tmp_path, image="rgba.png"))
    assert m.occupied[-1, 0] and m.occupied[0, 0] and m.occupied.sum() == 2
    Image.fromarray(rgba[..., :3]).save(tmp_path / "rgb.png")
    assert np.array_equal(load_ros_map(ros_map(tmp_path, image="rgb.png")).occupied,
                          m.occupied)


def test_negate_reads_dark_pixels_as_free(tmp_path):
    m = load_ros_map(ros_map(tmp_path, [[255, 0, 0], [0, 0, 128]], negate=1))
    assert m.occupied[-1, 0] and m.occupied.sum() == 1
    assert m.free.sum() == 4 and not m.free[0, 2]  # 128: p = 0.502, unknown
    assert load_ros_map(ros_map(tmp_path, negate=True)).occupied.sum() == 1


@pytest.mark.parametrize("occupied_thresh, free_thresh, expected", [
    (0.65, 0.196, "unknown"), (0.4, 0.196, "occupied"), (0.9, 0.6, "free")])
def test_thresholds_classify_grey_pixels(tmp_path, occupied_thresh, free_thresh, expected):
    path = ros_map(tmp_path, [[254, 128]], occupied_thresh=occupied_thresh,
                   free_thresh=free_thresh)  # 128: p = 127 / 255 = 0.498
    m = load_ros_map(path)
    kind = "occupied" if m.occupied[0, 1] else "free" if m.free[0, 1] else "unknown"
    assert kind == expected


def test_unknown_and_scale_mode(tmp_path):
    m = load_ros_map(ros_map(tmp_path, [[205, 254, 0], [60, 240, 254]], mode="scale"))
    assert m.free.tolist() == [[False, True, True], [False, True, False]]
    assert m.occupied.tolist() == [[True, False, False], [False, False, True]]


@pytest.mark.parametrize("name", sorted(BUILTIN))
@pytest.mark.parametrize("image_format", ["pgm", "png"])
def test_save_and_load_round_trip_exactly(tmp_path, name, image_format):
    m = builtin_map(name)
    path = save_ros_map(m, tmp_path / f"{name}.yaml", image_format)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"{name}.yaml", f"{name}.{image_format}"])  # no temporary left
    back = load_ros_map(path)
    assert np.array_equal(back.occupied, m.occupied) and np.array_equal(back.free, m.free)
    assert back.resolution == m.resolution and back.origin == m.origin
    assert back.fingerprint() == m.fingerprint()


def test_save_writes_map_servers_trinary_values(tmp_path):
    occupied = np.zeros((3, 5), bool)
    occupied[0, 0] = True
    free = ~occupied
    free[2, 4] = False
    m = OccupancyMap(occupied, free, 0.05, (-3.7, 12.1))
    path = save_ros_map(m, tmp_path / "out.yaml")
    fields = yaml.safe_load(path.read_text())
    assert fields == {"image": "out.pgm", "mode": "trinary", "resolution": 0.05,
                      "origin": [-3.7, 12.1, 0.0], "negate": 0, "occupied_thresh": 0.65,
                      "free_thresh": 0.196}
    assert (tmp_path / "out.pgm").read_bytes().startswith(b"P5")
    pixels = np.asarray(Image.open(tmp_path / "out.pgm"))
    assert pixels[-1, 0] == 0 and pixels[0, -1] == 205 and set(np.unique(pixels)) == \
        {0, 205, 254}
    back = load_ros_map(path)
    assert np.array_equal(back.free, free) and back.origin == (-3.7, 12.1)
    with pytest.raises(MapError, match="image_format"):
        save_ros_map(m, tmp_path / "out.yaml", "jpg")


# one clear MapError per bad input, naming the file and the problem

def refused(path, match):
    with pytest.raises(MapError, match=match) as caught:
        load_ros_map(path)
    assert str(path) in str(caught.value)
    return str(caught.value)


def test_missing_yaml(tmp_path):
    refused(tmp_path / "none.yaml", "no such map file")


def test_unparsable_yaml(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_text("image: [map.pgm\nresolution: 0.1\n")
    refused(path, "not valid YAML")
    path.write_bytes(b"image: \xff\xfe\x00map")
    refused(path, "not valid YAML")


def test_yaml_not_a_mapping(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_text("- map.pgm\n- 0.1\n")
    refused(path, "must be a mapping.*got list")
    path.write_text("")
    refused(path, "must be a mapping.*got NoneType")


@pytest.mark.parametrize("field", ["image", "resolution", "origin", "negate",
                                   "occupied_thresh", "free_thresh"])
def test_missing_field(tmp_path, field):
    refused(ros_map(tmp_path, PIXELS, **{field: None}), f"missing field {field}")


@pytest.mark.parametrize("value", [0, -0.1, float("nan"), float("inf"), "fine", True, [0.1]])
def test_bad_resolution(tmp_path, value):
    refused(ros_map(tmp_path, PIXELS, resolution=value), "resolution must be a")


@pytest.mark.parametrize("fields, match", [
    ({"occupied_thresh": 1.5}, r"occupied_thresh must be in \[0, 1\]"),
    ({"free_thresh": -0.1}, r"free_thresh must be in \[0, 1\]"),
    ({"free_thresh": "low"}, "free_thresh must be a finite number"),
    ({"free_thresh": 0.7}, "free_thresh .* must be below occupied_thresh"),
    ({"free_thresh": 0.65}, "free_thresh .* must be below occupied_thresh"),
])
def test_bad_thresholds(tmp_path, fields, match):
    refused(ros_map(tmp_path, PIXELS, **fields), match)


@pytest.mark.parametrize("value", [2, -1, "maybe", 0.5])
def test_bad_negate(tmp_path, value):
    refused(ros_map(tmp_path, PIXELS, negate=value), "negate must be 0 or 1")


def test_bad_origin(tmp_path):
    refused(ros_map(tmp_path, PIXELS, origin=[1.0, 2.0]), r"origin must be a list \[x, y, yaw")
    refused(ros_map(tmp_path, PIXELS, origin="0 0 0"), "origin must be a list")
    refused(ros_map(tmp_path, PIXELS, origin=[1.0, "a", 0.0]), "origin.1. must be a finite")
    message = refused(ros_map(tmp_path, PIXELS, origin=[1.0, 2.0, 0.5]),
                      "rotated maps are not supported")
    assert "rotate the image" in message
    assert load_ros_map(ros_map(tmp_path, PIXELS, origin=[1, 2, 1e-12])).origin == (1.0, 2.0)


def test_bad_mode(tmp_path):
    refused(ros_map(tmp_path, PIXELS, mode="raw"), "mode raw .* not supported")
    refused(ros_map(tmp_path, PIXELS, mode="ternary"), "mode must be one of trinary, scale")


def test_bad_image_field(tmp_path):
    refused(ros_map(tmp_path, PIXELS, image=5), "image must be the image file's path")


def test_missing_image(tmp_path):
    message = refused(ros_map(tmp_path, image="gone.pgm"), "does not exist")
    assert "gone.pgm" in message
    (tmp_path / "folder.pgm").mkdir()
    refused(ros_map(tmp_path, image="folder.pgm"), "is not a file")


def test_corrupt_image(tmp_path):
    (tmp_path / "map.pgm").write_bytes(b"this is not an image")
    refused(ros_map(tmp_path), "not a readable image")
    (tmp_path / "map.pgm").write_bytes(b"P5\n4 3\n255\n" + bytes(5))  # truncated
    refused(ros_map(tmp_path), "not a readable image.*truncated")


def test_a_16_bit_image(tmp_path):
    (tmp_path / "map.pgm").write_bytes(b"P5\n2 1\n65535\n" + bytes([0, 1, 255, 255]))
    refused(ros_map(tmp_path), "16-bit")


def test_an_image_that_is_not_2d(tmp_path):
    frames = [Image.new("L", (4, 3), value) for value in (254, 0)]
    frames[0].save(tmp_path / "map.png", save_all=True, append_images=frames[1:])
    refused(ros_map(tmp_path, image="map.png"), "has 2 frames: a map is one 2-D image")


def test_an_image_with_no_free_cell(tmp_path):
    message = refused(ros_map(tmp_path, [[0, 205], [128, 0]]), "has no free space")
    assert "map.pgm" in message and "negate" in message
    refused(ros_map(tmp_path, [[254, 254]], negate=1), "has no free space")


# .npy grids

def test_npy_probabilities_are_not_flipped(tmp_path):
    grid = np.array([[0.0, 0.1, 1.0], [np.nan, -1.0, 0.5]])
    np.save(tmp_path / "g.npy", grid)
    m = load_npy_map(tmp_path / "g.npy", 0.2, (3.0, -1.0))
    assert m.occupied.tolist() == [[False, False, True], [False, False, False]]
    assert m.free.tolist() == [[True, True, False], [False, False, False]]
    assert m.resolution == 0.2 and m.origin == (3.0, -1.0) and m.name == str(tmp_path / "g.npy")
    negated = load_npy_map(tmp_path / "g.npy", 0.2, negate=True)
    assert negated.occupied.tolist() == [[True, True, False], [False, False, False]]
    assert negated.free.tolist() == [[False, False, True], [False, False, False]]
    stricter = load_npy_map(tmp_path / "g.npy", 0.2, occupied_thresh=0.4, free_thresh=0.05)
    assert stricter.occupied[1, 2] and not stricter.free[0, 1]


def test_npy_booleans_and_integers(tmp_path):
    walls = np.zeros((3, 4), bool)
    walls[0] = True
    np.save(tmp_path / "b.npy", walls)
    m = load_npy_map(tmp_path / "b.npy", 0.1)
    assert np.array_equal(m.occupied, walls) and np.array_equal(m.free, ~walls)
    np.save(tmp_path / "i.npy", np.array([[0, 1, -1]], np.int8))
    m = load_npy_map(tmp_path / "i.npy", 0.1)
    assert m.free.tolist() == [[True, False, False]]
    assert m.occupied.tolist() == [[False, True, False]]


def npy_refused(path, match, **kwargs):
    with pytest.raises(MapError, match=match) as caught:
        load_npy_map(path, kwargs.pop("resolution", 0.1), **kwargs)
    assert str(path) in str(caught.value)


def test_npy_bad_files(tmp_path):
    npy_refused(tmp_path / "none.npy", "no such map file")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    npy_refused(tmp_path / "bad.npy", "not a readable .npy array")
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}, None], dtype=object))
    npy_refused(tmp_path / "objects.npy", "not a readable .npy array")
    np.savez(tmp_path / "two.npz", a=np.zeros((2, 2)), b=np.ones((2, 2)))
    npy_refused(tmp_path / "two.npz", "several arrays")


@pytest.mark.parametrize("array, match", [
    (np.zeros(5), "2-D grid, got an array of shape .5,."),
    (np.zeros((2, 2, 2)), "2-D grid"),
    (np.array([[0.0, 50.0]]), r"outside \[0, 1\].*divide by 100"),
    (np.array([[0.0, -0.5]]), r"outside \[0, 1\]"),
    (np.array([[0.0, np.inf]]), r"outside \[0, 1\]"),
    (np.zeros((2, 2), complex), "numbers or booleans"),
    (np.array([["a", "b"]]), "numbers or booleans"),
    (np.ones((2, 2)), "has no free space"),
    (np.zeros((0, 3)), "2-D grid, got an array of shape .0, 3."),
])
def test_npy_bad_arrays(tmp_path, array, match):
    np.save(tmp_path / "g.npy", array)
    npy_refused(tmp_path / "g.npy", match)


@pytest.mark.parametrize("kwargs, match", [
    ({"resolution": 0.0}, "resolution must be a positive"),
    ({"resolution": "0.1"}, "resolution must be a finite number"),
    ({"occupied_thresh": 0.1}, "free_thresh .* must be below"),
    ({"negate": 3}, "negate must be 0 or 1"),
    ({"origin": (0.0,)}, "origin must be two numbers"),
    ({"origin": (0.0, float("nan"))}, "origin y must be a finite number"),
])
def test_npy_bad_options(tmp_path, kwargs, match):
    np.save(tmp_path / "g.npy", np.zeros((2, 2)))
    npy_refused(tmp_path / "g.npy", match, **kwargs)
