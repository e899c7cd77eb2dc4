"""Maps a robot localizes in: the occupancy grid (``grid``), its files (``ros``: ROS
map_server's YAML with a PGM or PNG image; ``.npy`` grids), the built-in maps
(``builtin``: ``corridor`` and ``hall``), one loader for all three (``loading.load_map``,
cached per process) and ray casting (``raycast``)."""

from flowbelief.maps.builtin import BUILTIN, builtin_map
from flowbelief.maps.grid import MapError, OccupancyMap
from flowbelief.maps.loading import load_map
from flowbelief.maps.ros import load_npy_map, load_ros_map, save_ros_map

__all__ = ["BUILTIN", "MapError", "OccupancyMap", "builtin_map", "load_map", "load_npy_map",
           "load_ros_map", "save_ros_map"]
