"""Built-in maps, made procedurally, where a scan alone cannot tell some poses apart.

Both have a resolution of 0.1 m, walls 2 cells (0.2 m) thick and an outer wall, every
cell inside either free or occupied (none unknown), and one connected free space:

- ``corridor``: a corridor 20 m long and 2 m wide (origin ``(0, 0)``, the corridor along
  ``x``) with four identical 4 m x 4 m rooms side by side above it, each with a 1 m door
  at the middle of its lower wall: from inside, one room looks like another.
- ``hall``: a 12 m x 8 m hall centred on ``(0, 0)`` with three pairs of pillars, each pillar
  paired with its rotation by 180 degrees about the centre (and no mirror image): a pose
  and its rotation by 180 degrees see the same scan, so the belief stays bimodal.
"""

from __future__ import annotations

__all__ = ["BUILTIN", "RESOLUTION", "WALL", "builtin_map", "corridor", "hall"]

from collections.abc import Callable

import numpy as np

from flowbelief.maps.grid import MapError, OccupancyMap

RESOLUTION = 0.1  # m per cell
WALL = 2  # cells, every wall's thickness
CORRIDOR_LENGTH, CORRIDOR_WIDTH = 200, 20  # cells (20 m x 2 m)
ROOMS, ROOM, DOOR = 4, 40, 10  # rooms above the corridor; a room's side and a door (cells)
HALL_WIDTH, HALL_HEIGHT = 120, 80  # cells (12 m x 8 m)
# pillars (row, col, rows, cols) in the hall's grid; each also stands rotated by 180 degrees
PILLARS = ((20, 30, 6, 6), (52, 48, 4, 10), (10, 100, 4, 4))


def _grid(free: np.ndarray, name: str, origin: tuple[float, float]) -> OccupancyMap:
    """The map whose ``[H, W]`` ``free`` cells are those given and every other is a wall."""
    return OccupancyMap(~free, free, RESOLUTION, origin, name=name)


def corridor() -> OccupancyMap:
    """``[66, 204]`` cells: the corridor (rows 2-21) and four identical rooms above it."""
    height = WALL + CORRIDOR_WIDTH + WALL + ROOM + WALL
    free = np.zeros((height, WALL + CORRIDOR_LENGTH + WALL), bool)
    free[WALL:WALL + CORRIDOR_WIDTH, WALL:WALL + CORRIDOR_LENGTH] = True
    span = ROOMS * ROOM + (ROOMS - 1) * WALL
    first = WALL + (CORRIDOR_LENGTH - span) // 2
    door_row = WALL + CORRIDOR_WIDTH
    for room in range(ROOMS):
        left = first + room * (ROOM + WALL)
        free[door_row + WALL:door_row + WALL + ROOM, left:left + ROOM] = True
        door = left + (ROOM - DOOR) // 2
        free[door_row:door_row + WALL, door:door + DOOR] = True
    return _grid(free, "corridor", (0.0, 0.0))


def hall() -> OccupancyMap:
    """``[84, 124]`` cells: the hall and its pillars, symmetric under a rotation by 180
    degrees about its centre (``(0, 0)``)."""
    height, width = HALL_HEIGHT + 2 * WALL, HALL_WIDTH + 2 * WALL
    free = np.zeros((height, width), bool)
    free[WALL:WALL + HALL_HEIGHT, WALL:WALL + HALL_WIDTH] = True
    for row, col, rows, cols in PILLARS:
        free[row:row + rows, col:col + cols] = False
        free[height - row - rows:height - row, width - col - cols:width - col] = False
    return _grid(free, "hall", (-width * RESOLUTION / 2, -height * RESOLUTION / 2))


BUILTIN: dict[str, Callable[[], OccupancyMap]] = {"corridor": corridor, "hall": hall}


def builtin_map(name: str) -> OccupancyMap:
    """The built-in map called ``name``.

    Raises:
        MapError: an unknown name (the message lists the built-in maps).
    """
    if not isinstance(name, str) or name not in BUILTIN:
        raise MapError(f"no built-in map called {name!r}; the built-in maps are "
                       f"{', '.join(BUILTIN)}")
    return BUILTIN[name]()
