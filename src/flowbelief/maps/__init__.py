"""Maps a robot localizes in: the occupancy grid (``grid``), its files (``ros``: ROS
map_server's YAML with a PGM or PNG image; ``.npy`` grids), the built-in maps
(``builtin``) and ray casting (``raycast``)."""

from flowbelief.maps.grid import MapError, OccupancyMap

__all__ = ["MapError", "OccupancyMap"]
