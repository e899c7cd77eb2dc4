"""One way to name a map: a built-in map's name, a ROS map_server YAML or a ``.npy`` grid.

Loaded maps are cached per process (a simulator and a particle filter load the same map
many times): a file's map is read again only when the file (for a YAML, the YAML or its
image) changes path, modification time or size. The cached map is shared between callers:
do not modify its arrays.
"""

from __future__ import annotations

__all__ = ["CACHE_SIZE", "clear_cache", "load_map"]

import numbers
import os
from functools import lru_cache
from pathlib import Path

from flowbelief.maps.builtin import BUILTIN, builtin_map
from flowbelief.maps.grid import MapError, OccupancyMap
from flowbelief.maps.ros import RosMapSpec, load_npy_map, map_from_spec, read_ros_yaml

CACHE_SIZE = 16  # maps kept per kind of source
Stamp = tuple[int, int] | None  # a file's (mtime_ns, size); None when it cannot be read

FORMS = (f"a built-in map's name ({', '.join(BUILTIN)}), a ROS map_server YAML (.yaml or "
         ".yml, naming its .pgm or .png image) or a .npy occupancy grid (with resolution)")


def _stamp(path: Path) -> Stamp:
    """``(mtime_ns, size)`` of the file at ``path``."""
    try:
        status = os.stat(path)
    except OSError:
        return None
    return status.st_mtime_ns, status.st_size


@lru_cache(maxsize=CACHE_SIZE)
def _builtin(name: str) -> OccupancyMap:
    return builtin_map(name)


@lru_cache(maxsize=CACHE_SIZE)
def _spec(path: Path, stamp: Stamp) -> RosMapSpec:
    """The checked YAML at ``path`` (read again when its stamp changes)."""
    return read_ros_yaml(path)


@lru_cache(maxsize=CACHE_SIZE)
def _ros(spec: RosMapSpec, yaml_stamp: Stamp, image_stamp: Stamp) -> OccupancyMap:
    return map_from_spec(spec)


@lru_cache(maxsize=CACHE_SIZE)
def _npy(path: Path, stamp: Stamp, resolution: float,
         origin: tuple[float, float]) -> OccupancyMap:
    return load_npy_map(path, resolution, origin)


def clear_cache() -> None:
    """Forget every cached map."""
    for cached in (_builtin, _spec, _ros, _npy):
        cached.cache_clear()


def _is_default(origin: object) -> bool:
    """``origin`` is ``(0, 0)``."""
    try:
        return tuple(origin) == (0.0, 0.0)
    except TypeError:
        return False


def _only_npy(source: object, resolution: float | None, origin: tuple[float, float]) -> None:
    """Refuse ``resolution`` or ``origin`` for a map that carries its own."""
    if resolution is not None or not _is_default(origin):
        raise MapError(f"{source}: resolution and origin are options of .npy grids only; "
                       "this map carries its own")


def _npy_options(path: Path, resolution: float | None,
                 origin: tuple[float, float]) -> tuple[float, tuple[float, float]]:
    """``(resolution, origin)`` as floats, hashable (the cache's key)."""
    if resolution is None:
        raise MapError(f"{path}: a .npy grid needs its resolution (m per cell): pass "
                       "resolution")
    try:
        x, y = origin
        if isinstance(resolution, bool) or not isinstance(resolution, numbers.Real):
            raise TypeError
        return float(resolution), (float(x), float(y))
    except (TypeError, ValueError):
        raise MapError(f"{path}: resolution must be a number and origin two numbers (x, y), "
                       f"got {resolution!r} and {origin!r}") from None


def load_map(source: str | os.PathLike, *, resolution: float | None = None,
             origin: tuple[float, float] = (0.0, 0.0)) -> OccupancyMap:
    """The map ``source`` names: a built-in map (``corridor``, ``hall``), a ROS map_server
    YAML (``.yaml``/``.yml``) or a ``.npy`` grid, which needs ``resolution`` (m per cell)
    and may take ``origin`` (``(x, y)`` of its cell ``[0, 0]``'s lower-left corner, m).

    Raises:
        MapError: anything else, or a bad file (the message names it and the problem).
    """
    if isinstance(source, str) and source in BUILTIN:
        _only_npy(source, resolution, origin)
        return _builtin(source)
    path = Path(source).expanduser()
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        _only_npy(path, resolution, origin)
        resolved = path.resolve()
        spec = _spec(resolved, _stamp(resolved))
        return _ros(spec, _stamp(spec.yaml), _stamp(spec.image))
    if suffix == ".npy":
        resolution, origin = _npy_options(path, resolution, origin)
        return _npy(path.resolve(), _stamp(path), resolution, origin)
    raise MapError(f"{source}: not a map; give {FORMS}")
