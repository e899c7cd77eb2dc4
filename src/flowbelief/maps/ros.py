"""Map files: ROS map_server's YAML with its PGM or PNG image, and ``.npy`` grids.

A map_server YAML names its ``image`` (relative to the YAML's folder), the ``resolution``
(m per pixel), the ``origin`` ``[x, y, yaw]`` of the image's lower-left pixel, ``negate``,
``occupied_thresh`` and ``free_thresh`` (and optionally ``mode``). A pixel's value ``v``
(0-255; a colour pixel's mean of R, G and B, as map_server takes it, alpha ignored) gives
``p = (255 - v) / 255`` (``v / 255`` with ``negate``); the cell is occupied if ``p >
occupied_thresh``, free if ``p < free_thresh``, unknown otherwise. The image's row 0 is the
map's highest ``y``: it is flipped so that the grid's row 0 is the lowest.
"""

from __future__ import annotations

__all__ = ["FREE_THRESH", "OCCUPIED_THRESH", "RosMapSpec", "classify", "load_npy_map",
           "load_ros_map", "map_from_spec", "read_image", "read_ros_yaml", "save_ros_map"]

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from flowbelief.files import atomic_path
from flowbelief.maps.grid import MapError, OccupancyMap

OCCUPIED_THRESH = 0.65  # map_server's usual thresholds, written by save_ros_map
FREE_THRESH = 0.196
PIXEL_OCCUPIED, PIXEL_FREE, PIXEL_UNKNOWN = 0, 254, 205  # map_saver's trinary values
REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
MODES = ("trinary", "scale")  # "scale" classifies cells as "trinary" does
IMAGE_FORMATS = {"pgm": "PPM", "png": "PNG"}  # suffix: Pillow's writer
WIDE_MODES = ("I", "I;16", "I;16B", "I;16L", "I;16N", "F")  # not 8-bit


@dataclass(frozen=True)
class RosMapSpec:
    """A map_server YAML's fields, checked (``image`` resolved against the YAML's folder)."""

    yaml: Path
    image: Path
    resolution: float
    origin: tuple[float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str = "trinary"


def _number(where: str, name: str, value: object) -> float:
    """``value`` as a float if it is a finite real number (not a bool)."""
    number = math.nan
    if not isinstance(value, bool) and isinstance(value, numbers.Real):
        try:
            number = float(value)
        except OverflowError:  # an integer beyond float's range
            number = math.inf
    if not math.isfinite(number):
        raise MapError(f"{where}: {name} must be a finite number, got {value!r}")
    return number


def _resolution(where: str, value: object) -> float:
    resolution = _number(where, "resolution", value)
    if resolution <= 0:
        raise MapError(f"{where}: resolution must be a positive number of metres per cell, "
                       f"got {value!r}")
    return resolution


def _thresholds(where: str, occupied: object, free: object) -> tuple[float, float]:
    """``(occupied_thresh, free_thresh)``, each in ``[0, 1]``, free below occupied."""
    values = []
    for name, value in (("occupied_thresh", occupied), ("free_thresh", free)):
        number = _number(where, name, value)
        if not 0.0 <= number <= 1.0:
            raise MapError(f"{where}: {name} must be in [0, 1], got {value!r}")
        values.append(number)
    if values[1] >= values[0]:
        raise MapError(f"{where}: free_thresh ({values[1]}) must be below occupied_thresh "
                       f"({values[0]})")
    return values[0], values[1]


def _negate(where: str, value: object) -> bool:
    if isinstance(value, bool | np.bool_) or (isinstance(value, numbers.Integral)
                                              and value in (0, 1)):
        return bool(value)
    raise MapError(f"{where}: negate must be 0 or 1 (or true/false), got {value!r}")


def _pair(where: str, value: object) -> tuple[float, float]:
    """``(x, y)``: two finite numbers."""
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != 2:
        raise MapError(f"{where}: origin must be two numbers (x, y), got {value!r}")
    return _number(where, "origin x", value[0]), _number(where, "origin y", value[1])


def _origin(where: str, value: object) -> tuple[float, float]:
    """``(x, y)`` of ``[x, y, yaw]``; a nonzero yaw is refused."""
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise MapError(f"{where}: origin must be a list [x, y, yaw], got {value!r}")
    x, y, yaw = (_number(where, f"origin[{i}]", v) for i, v in enumerate(value))
    if abs(yaw) > 1e-9:
        raise MapError(f"{where}: origin's yaw is {yaw}: rotated maps are not supported; "
                       "rotate the image instead and give yaw 0")
    return x, y


def _mode(where: str, value: object) -> str:
    if value == "raw":
        raise MapError(f"{where}: mode raw (pixel values as occupancy numbers) is not "
                       f"supported; use one of {', '.join(MODES)}")
    if not isinstance(value, str) or value not in MODES:
        raise MapError(f"{where}: mode must be one of {', '.join(MODES)}, got {value!r}")
    return value


def _yaml_problem(error: yaml.YAMLError) -> str:
    """What is wrong with a YAML text, and where, in one line."""
    if isinstance(error, yaml.MarkedYAMLError) and error.problem_mark is not None:
        mark = error.problem_mark
        context = f" ({error.context})" if error.context else ""
        return f"{error.problem}{context} at line {mark.line + 1}, column {mark.column + 1}"
    if isinstance(error, yaml.reader.ReaderError):
        encoding = f"not {error.encoding} text: " if error.encoding else ""
        return f"{encoding}{error.reason} at byte {error.position}"
    return " ".join(str(error).split())[:300]


def _read_mapping(path: Path) -> dict:
    """The YAML file at ``path`` as a mapping."""
    if not path.exists():
        raise MapError(f"{path}: no such map file")
    try:
        data = yaml.safe_load(path.read_bytes())
    except OSError as error:
        raise MapError(f"{path}: cannot be read ({error.strerror or error})") from None
    except yaml.YAMLError as error:
        raise MapError(f"{path}: not valid YAML ({_yaml_problem(error)})") from None
    if not isinstance(data, dict):
        raise MapError(f"{path}: a map_server YAML must be a mapping of fields "
                       f"({', '.join(REQUIRED)}), got {type(data).__name__}")
    missing = [field for field in REQUIRED if field not in data]
    if missing:
        raise MapError(f"{path}: missing field{'s' * (len(missing) > 1)} "
                       f"{', '.join(missing)} (a map_server YAML has {', '.join(REQUIRED)})")
    return data


def _image_path(where: str, folder: Path, value: object) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise MapError(f"{where}: image must be the image file's path, got {value!r}")
    image = folder / os.path.expanduser(value)  # an absolute path stays as it is
    if not image.exists():
        raise MapError(f"{where}: its image {image} does not exist")
    if not image.is_file():
        raise MapError(f"{where}: its image {image} is not a file")
    return image


def read_ros_yaml(path: str | os.PathLike) -> RosMapSpec:
    """Read and check a map_server YAML (not its image).

    Raises:
        MapError: a missing or unparsable file, a missing or bad field, a missing image;
            the message names the file and the problem.
    """
    path = Path(path)
    data, where = _read_mapping(path), str(path)
    resolution, origin = _resolution(where, data["resolution"]), _origin(where, data["origin"])
    occupied, free = _thresholds(where, data["occupied_thresh"], data["free_thresh"])
    negate, mode = _negate(where, data["negate"]), _mode(where, data.get("mode", "trinary"))
    return RosMapSpec(yaml=path, image=_image_path(where, path.parent, data["image"]),
                      resolution=resolution, origin=origin, negate=negate,
                      occupied_thresh=occupied, free_thresh=free, mode=mode)


def _gray(image: Image.Image, where: str) -> np.ndarray:
    """``[rows, cols]`` float64 values 0-255 of a loaded 8-bit image (a colour pixel's mean
    of R, G and B; alpha ignored)."""
    if image.mode in WIDE_MODES:
        raise MapError(f"{where}: a 16-bit or floating-point image (mode {image.mode}); "
                       "map images are 8-bit")
    if image.mode in ("1", "L", "LA", "La"):
        return np.asarray(image.convert("L"), dtype=np.float64)
    rgb = np.asarray(image.convert("RGB"), dtype=np.float64)
    return rgb.sum(axis=-1) / 3.0


def read_image(path: Path, where: str) -> np.ndarray:
    """``[rows, cols]`` float64 pixel values 0-255 of the one-frame image at ``path``, in
    the image's row order (row 0 at the top).

    Raises:
        MapError: an unreadable, corrupt, multi-frame or 16-bit image.
    """
    where = f"{where}: image {path}"
    try:
        with Image.open(path) as image:
            frames = getattr(image, "n_frames", 1)
            if frames != 1:
                raise MapError(f"{where} has {frames} frames: a map is one 2-D image")
            image.load()
            values = _gray(image, where)
    except MapError:
        raise
    except Exception as error:  # noqa: BLE001 - Pillow raises many kinds for a bad file
        text = " ".join(str(error).split())
        raise MapError(f"{where} is not a readable image ({type(error).__name__}: "
                       f"{text[:200]})") from None
    if values.ndim != 2 or min(values.shape) < 1:
        raise MapError(f"{where} is not a 2-D image (shape {values.shape})")
    return values


def classify(p: np.ndarray, occupied_thresh: float, free_thresh: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(occupied, free)`` ``[H, W]`` bool of occupancy probabilities ``p`` ``[H, W]``
    (NaN: unknown): occupied above ``occupied_thresh``, free below ``free_thresh``."""
    with np.errstate(invalid="ignore"):
        return p > occupied_thresh, p < free_thresh


def _no_free(where: str, detail: str) -> MapError:
    return MapError(f"{where} has no free space: no cell is free ({detail}); a robot cannot "
                    "be placed in it (an inverted image needs negate, a picture that is not "
                    "a map has no free cells)")


def map_from_spec(spec: RosMapSpec) -> OccupancyMap:
    """The occupancy grid a checked map_server YAML describes (its image read and flipped).

    Raises:
        MapError: a bad image or no free cell, naming the files.
    """
    where = str(spec.yaml)
    values = read_image(spec.image, where)
    p = values / 255.0 if spec.negate else (255.0 - values) / 255.0
    occupied, free = classify(np.flipud(p), spec.occupied_thresh, spec.free_thresh)
    if not free.any():
        raise _no_free(f"{where} (image {spec.image})",
                       f"no pixel has p < free_thresh {spec.free_thresh}, negate "
                       f"{int(spec.negate)}")
    return OccupancyMap(occupied, free, spec.resolution, spec.origin, name=where)


def load_ros_map(path: str | os.PathLike) -> OccupancyMap:
    """Read a ROS map_server map: its YAML at ``path`` and the image it names.

    Returns:
        The grid, row 0 at the lowest ``y``, named by ``path``.

    Raises:
        MapError: any bad file or field (one message naming the file and the problem).
    """
    return map_from_spec(read_ros_yaml(path))


def _pixels(grid: OccupancyMap) -> np.ndarray:
    """``[H, W]`` uint8 trinary image of ``grid``, image row order (row 0 at the top)."""
    pixels = np.full(grid.shape, PIXEL_UNKNOWN, np.uint8)
    pixels[grid.free] = PIXEL_FREE
    pixels[grid.occupied] = PIXEL_OCCUPIED
    return np.ascontiguousarray(np.flipud(pixels))


def save_ros_map(grid: OccupancyMap, yaml_path: str | os.PathLike,
                 image_format: str = "pgm") -> Path:
    """Write ``grid`` as a map_server map: a trinary image (occupied 0, free 254, unknown
    205) named after the YAML (``STEM.pgm`` or ``STEM.png``) beside it, then the YAML
    (each written to a temporary and renamed). ``load_ros_map`` reads back the same grid.

    Returns:
        The YAML's path.

    Raises:
        MapError: an image format other than ``pgm`` or ``png``.
        OutputError: a file that cannot be written.
    """
    if image_format not in IMAGE_FORMATS:
        raise MapError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got "
                       f"{image_format!r}")
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_name(f"{yaml_path.stem}.{image_format}")
    with atomic_path(image_path) as tmp:
        Image.fromarray(_pixels(grid)).save(tmp, format=IMAGE_FORMATS[image_format])
    fields = {"image": image_path.name, "mode": "trinary", "resolution": grid.resolution,
              "origin": [grid.origin[0], grid.origin[1], 0.0], "negate": 0,
              "occupied_thresh": OCCUPIED_THRESH, "free_thresh": FREE_THRESH}
    with atomic_path(yaml_path) as tmp:
        tmp.write_text(yaml.safe_dump(fields, sort_keys=False, default_flow_style=None))
    return yaml_path


def _read_npy(path: Path) -> np.ndarray:
    if not path.exists():
        raise MapError(f"{path}: no such map file")
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as error:  # noqa: BLE001 - numpy raises many kinds for a bad file
        text = " ".join(str(error).split())
        raise MapError(f"{path}: not a readable .npy array ({type(error).__name__}: "
                       f"{text[:200]})") from None
    if not isinstance(array, np.ndarray):
        raise MapError(f"{path}: holds several arrays (an .npz archive?); a map is one "
                       ".npy array")
    return array


def _probabilities(path: Path, array: np.ndarray) -> np.ndarray:
    """``[H, W]`` float64 occupancy probabilities of a grid (NaN: unknown)."""
    if array.ndim != 2 or min(array.shape) < 1:
        raise MapError(f"{path}: a map is a 2-D grid, got an array of shape {array.shape}")
    if not (array.dtype == np.bool_ or np.issubdtype(array.dtype, np.integer)
            or np.issubdtype(array.dtype, np.floating)):
        raise MapError(f"{path}: a map holds occupancy probabilities (numbers or booleans), "
                       f"got dtype {array.dtype}")
    p = array.astype(np.float64)
    p[p == -1] = np.nan
    with np.errstate(invalid="ignore"):
        bad = ~np.isnan(p) & ((p < 0) | (p > 1))
    if bad.any():
        hint = " (an OccupancyGrid's 0-100? divide by 100)" if p[bad].max() <= 100 else ""
        raise MapError(f"{path}: {int(bad.sum())} values are outside [0, 1] (e.g. "
                       f"{float(p[bad][0])!r}); only -1 and NaN mark unknown cells{hint}")
    return p


def load_npy_map(path: str | os.PathLike, resolution: float,
                 origin: tuple[float, float] = (0.0, 0.0),
                 occupied_thresh: float = OCCUPIED_THRESH, free_thresh: float = FREE_THRESH,
                 negate: bool = False) -> OccupancyMap:
    """Read a ``.npy`` grid: ``[H, W]`` occupancy probabilities in ``[0, 1]`` (-1 or NaN:
    unknown) or booleans (True: occupied), row 0 at the lowest ``y`` (not flipped).

    Args:
        resolution: the side of a cell (m); ``origin``: ``(x, y)`` of cell ``[0, 0]``'s
            lower-left corner (m); ``negate``: read ``1 - p`` instead of ``p``.

    Raises:
        MapError: a missing or corrupt file, not 2-D, not numbers, values outside
            ``[0, 1]``, bad thresholds or resolution, no free cell.
    """
    path = Path(path)
    where = str(path)
    resolution, origin = _resolution(where, resolution), _pair(where, origin)
    occupied_thresh, free_thresh = _thresholds(where, occupied_thresh, free_thresh)
    negate = _negate(where, negate)
    p = _probabilities(path, _read_npy(path))
    occupied, free = classify(1.0 - p if negate else p, occupied_thresh, free_thresh)
    if not free.any():
        raise _no_free(where, f"no value is below free_thresh {free_thresh}, negate "
                              f"{int(negate)}")
    return OccupancyMap(occupied, free, resolution, origin, name=where)
