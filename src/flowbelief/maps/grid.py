"""The occupancy grid a robot localizes in: which cells are occupied, free or unknown.

Conventions (those of ROS's map_server once its image is read): cell ``[i, j]`` covers
``x in origin_x + [j, j + 1) * resolution`` and ``y in origin_y + [i, i + 1) *
resolution``, so row 0 is the map's lowest ``y`` (an image's row 0 is its highest: the
readers flip it). A cell that is neither occupied nor free is unknown; ray casting treats
it as occupied (as AMCL does) and start poses are drawn from free cells only.
"""

from __future__ import annotations

__all__ = ["MapError", "OccupancyMap"]

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt
from torch import Tensor


class MapError(ValueError):
    """A map that cannot be used (a missing or corrupt file, bad fields, no free space),
    with the reason."""


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """An occupancy grid.

    Args:
        occupied: ``[H, W]`` bool, row 0 at the lowest ``y``.
        free: ``[H, W]`` bool, known free cells (never also occupied).
        resolution: the side of a cell (m).
        origin: ``(x, y)`` of the lower-left corner of cell ``[0, 0]`` (m).
        name: where it came from (a built-in map's name or a file's path).

    Raises:
        MapError: arrays of the wrong kind or shape, a bad resolution or origin, a cell
            both occupied and free, no free cell.
    """

    occupied: np.ndarray
    free: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        label = self.name or "the map"
        for field in ("occupied", "free"):
            value = np.asarray(getattr(self, field))
            if value.ndim != 2 or min(value.shape) < 1:
                raise MapError(f"{label}: {field} must be a 2-D grid, got shape {value.shape}")
            if value.dtype != np.bool_:
                raise MapError(f"{label}: {field} must be boolean, got {value.dtype}")
            object.__setattr__(self, field, np.ascontiguousarray(value))
        if self.occupied.shape != self.free.shape:
            raise MapError(f"{label}: occupied {self.occupied.shape} and free "
                           f"{self.free.shape} differ in shape")
        resolution = self.resolution
        if isinstance(resolution, bool) or not isinstance(resolution, int | float) or \
                not math.isfinite(resolution) or resolution <= 0:
            raise MapError(f"{label}: resolution must be a positive number of metres per "
                           f"cell, got {resolution!r}")
        origin = tuple(self.origin)
        if len(origin) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                       and math.isfinite(v) for v in origin):
            raise MapError(f"{label}: origin must be two finite numbers (x, y), got "
                           f"{self.origin!r}")
        object.__setattr__(self, "resolution", float(resolution))
        object.__setattr__(self, "origin", (float(origin[0]), float(origin[1])))
        if (self.occupied & self.free).any():
            raise MapError(f"{label}: {int((self.occupied & self.free).sum())} cells are both "
                           "occupied and free")
        if not self.free.any():
            raise MapError(f"{label} has no free space: a robot cannot be placed in it")

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` cells."""
        return self.occupied.shape

    @property
    def blocked(self) -> np.ndarray:
        """``[H, W]`` cells a beam stops at: occupied or unknown."""
        return ~self.free

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the grid (m)."""
        h, w = self.shape
        x0, y0 = self.origin
        return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

    def fingerprint(self) -> str:
        """SHA-256 of the grid, its resolution and origin (what a run records)."""
        digest = hashlib.sha256()
        digest.update(np.asarray(self.shape, np.int64).tobytes())
        digest.update(np.packbits(self.occupied).tobytes())
        digest.update(np.packbits(self.free).tobytes())
        digest.update(np.asarray([self.resolution, *self.origin], np.float64).tobytes())
        return digest.hexdigest()

    def cells(self, xy: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(row, col, inside)`` ``[n]`` of the cells under the points ``xy`` ``[n, 2]``
        (clamped to the grid where ``inside`` is false)."""
        h, w = self.shape
        col = torch.floor((xy[..., 0] - self.origin[0]) / self.resolution).long()
        row = torch.floor((xy[..., 1] - self.origin[1]) / self.resolution).long()
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        return row.clamp(0, h - 1), col.clamp(0, w - 1), inside

    def room(self, margin: float) -> np.ndarray:
        """``[H, W]`` bool: free cells whose every point lies at least ``margin`` metres
        from every blocked cell (and the grid's edge): centres at least ``margin +
        sqrt(2)`` cells' widths apart."""
        if margin <= 0:
            return self.free
        padded = np.pad(self.free, 1, constant_values=False)
        cells = distance_transform_edt(padded)[1:-1, 1:-1]
        return self.free & (cells - math.sqrt(2.0) >= margin / self.resolution)

    def is_free(self, xy: Tensor) -> Tensor:
        """``[n]`` bool: the points ``xy`` ``[n, 2]`` lie in free cells of the grid."""
        row, col, inside = self.cells(xy)
        free = torch.as_tensor(self.free)
        return inside & free[row, col]

    def sample_free(self, n: int, generator: torch.Generator, margin: float = 0.0) -> Tensor:
        """``[n, 2]`` float64 points uniform over the area of the free cells whose every
        point lies at least ``margin`` metres from any blocked cell (a robot's radius).

        Raises:
            MapError: no cell has that much room.
        """
        rows, cols = np.nonzero(self.room(margin))
        if not len(rows):
            raise MapError(f"{self.name or 'the map'} has no free cell {margin} m from every "
                           "wall")
        pick = torch.randint(len(rows), (n,), generator=generator)
        within = torch.rand(n, 2, generator=generator, dtype=torch.float64)
        x = self.origin[0] + (torch.as_tensor(cols)[pick] + within[:, 0]) * self.resolution
        y = self.origin[1] + (torch.as_tensor(rows)[pick] + within[:, 1]) * self.resolution
        return torch.stack([x, y], dim=-1)
