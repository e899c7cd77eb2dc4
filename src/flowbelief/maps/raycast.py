"""Ray casting in an occupancy grid: the one range function that the simulator and Monte
Carlo localization share (so the particle filter is the exact model).

``RangeTable`` casts, once per map, a ray from the centre of every free cell in each of
``angle_bins`` directions to the first blocked cell (occupied, unknown or off the grid),
exactly: each ray walks the grid cell by cell (Amanatides and Woo's traversal, vectorized
over rays) and leaps through open space by the distance transform, capped at
``max_range``. The range of a beam from any pose is then the table's trilinear
interpolation: bilinear between the four nearest cell centres, linear between the two
nearest directions (a beam from inside a blocked cell reads 0). The table costs ``H W
angle_bins`` float32 values (a 200 x 100 grid at 360 directions: 29 MB).

References:
    Amanatides, Woo. A fast voxel traversal algorithm for ray tracing (1987).
    Thrun, Burgard, Fox. Probabilistic Robotics (2005), ch. 6.
"""

from __future__ import annotations

__all__ = ["RangeTable", "cast_rays", "clearance_cells", "range_table"]

import functools
import math

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt
from torch import Tensor

from flowbelief.maps.grid import MapError, OccupancyMap

CAST_BLOCK = 1_000_000  # rays walked at once while the table is built


def clearance_cells(blocked: np.ndarray) -> Tensor:
    """``[H, W]`` the distance (in cells) from each cell's centre to the nearest blocked
    cell's centre, the grid's outside counting as blocked."""
    padded = np.pad(~np.asarray(blocked, bool), 1, constant_values=False)
    return torch.as_tensor(distance_transform_edt(padded)[1:-1, 1:-1])


def cast_rays(blocked: Tensor, start: Tensor, angle: Tensor, max_cells: float,
              clearance: Tensor | None = None) -> Tensor:
    """``[R]`` distances (in cells) from ``start`` ``[R, 2]`` (grid units: ``(col, row)``;
    cell ``[i, j]`` covers ``[j, j + 1) x [i, i + 1)``) along ``angle`` ``[R]`` to the first
    cell of ``blocked`` ``[H, W]`` (off the grid counts as blocked), capped at
    ``max_cells``; 0 where the start cell is blocked.

    Each ray walks the grid cell by cell (the exact traversal) but leaps where the grid is
    open: from a cell whose centre lies ``e`` cells from the nearest blocked cell's centre
    (``clearance``, the Euclidean distance transform; computed when not given), no blocked
    cell is nearer than ``e - sqrt(2)`` to any point of it, so the ray may skip that far.
    """
    h, w = blocked.shape
    if clearance is None:
        clearance = clearance_cells(blocked.numpy())
    leap = (clearance.reshape(-1).to(torch.float64) - math.sqrt(2.0))
    flat = blocked.reshape(-1)
    direction = torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)  # [R, 2]
    out = torch.full((len(angle),), float(max_cells), dtype=torch.float64)
    travelled = torch.zeros(len(angle), dtype=torch.float64)
    live = torch.arange(len(angle))
    origin = start.to(torch.float64)
    while len(live):
        point = origin + travelled[:, None] * direction
        cell = torch.floor(point).long()
        outside = (cell[:, 0] < 0) | (cell[:, 0] >= w) | (cell[:, 1] < 0) | (cell[:, 1] >= h)
        index = cell[:, 1].clamp(0, h - 1) * w + cell[:, 0].clamp(0, w - 1)
        hit = outside | flat[index]
        far = travelled >= max_cells
        out[live[hit & ~far]] = travelled[hit & ~far]
        keep = ~(hit | far)
        live, origin, direction = live[keep], origin[keep], direction[keep]
        travelled, point, cell, index = travelled[keep], point[keep], cell[keep], index[keep]
        # the distance to the cell's exit along the ray (a little beyond, into the next)
        bound = torch.where(direction > 0, cell + 1.0, cell.to(torch.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            exits = torch.where(direction != 0, (bound - point) / direction, math.inf)
        step = torch.maximum(exits.amin(-1) + 1e-9, leap[index])
        travelled = travelled + step
    return out


class RangeTable:
    """The ranges of a map (see the module docstring).

    Args:
        grid: the map; max_range: the laser's maximum range (m); angle_bins: directions
            per cell (``2 pi / angle_bins`` apart, the first along ``+x``).

    Raises:
        MapError: a max_range or angle_bins that is not positive.
    """

    def __init__(self, grid: OccupancyMap, max_range: float, angle_bins: int = 360) -> None:
        if not (math.isfinite(max_range) and max_range > 0):
            raise MapError(f"max_range must be a positive number of metres, got {max_range!r}")
        if isinstance(angle_bins, bool) or not isinstance(angle_bins, int) or angle_bins < 4:
            raise MapError(f"angle_bins must be an integer of at least 4, got {angle_bins!r}")
        self.grid, self.max_range, self.angle_bins = grid, float(max_range), angle_bins
        h, w = grid.shape
        blocked = torch.as_tensor(grid.blocked)
        free = torch.nonzero(~blocked)  # [F, 2] (row, col)
        angles = torch.arange(angle_bins, dtype=torch.float64) * (2 * math.pi / angle_bins)
        table = torch.zeros(h * w, angle_bins, dtype=torch.float32)
        centres = free.flip(-1).to(torch.float64) + 0.5  # (col, row) + half a cell
        rows_per_block = max(1, CAST_BLOCK // angle_bins)
        max_cells = self.max_range / grid.resolution
        clearance = clearance_cells(grid.blocked)
        for part in range(0, len(free), rows_per_block):
            start = centres[part:part + rows_per_block]
            ray_start = start.repeat_interleave(angle_bins, dim=0)
            ray_angle = angles.repeat(len(start))
            cells = cast_rays(blocked, ray_start, ray_angle, max_cells, clearance)
            index = free[part:part + rows_per_block]
            table[index[:, 0] * w + index[:, 1]] = (cells * grid.resolution).reshape(
                len(start), angle_bins).to(torch.float32)
        self.table = table.reshape(-1)  # [(H W) A]

    def ranges(self, pose: Tensor, offsets: Tensor) -> Tensor:
        """``[n, K]`` float64 ranges of beams at ``offsets`` ``[K]`` (rad, from the
        heading) from ``pose`` ``[n, 3]`` ``(x, y, heading)``: trilinear in the table."""
        grid, bins = self.grid, self.angle_bins
        h, w = grid.shape
        gx = (pose[:, 0] - grid.origin[0]) / grid.resolution - 0.5  # cell-centre units
        gy = (pose[:, 1] - grid.origin[1]) / grid.resolution - 0.5
        j0, i0 = torch.floor(gx), torch.floor(gy)
        fx, fy = (gx - j0)[:, None], (gy - i0)[:, None]
        j0, i0 = j0.long(), i0.long()
        a = torch.remainder(pose[:, 2:3] + offsets[None], 2 * math.pi) * (bins / (2 * math.pi))
        a0 = torch.floor(a)
        fa = a - a0
        a0 = a0.long() % bins
        a1 = (a0 + 1) % bins
        out = torch.zeros(pose.shape[0], offsets.shape[0], dtype=torch.float64)
        for di, wy in ((0, 1 - fy), (1, fy)):
            for dj, wx in ((0, 1 - fx), (1, fx)):
                i, j = i0 + di, j0 + dj
                inside = ((i >= 0) & (i < h) & (j >= 0) & (j < w))[:, None]
                cell = (i.clamp(0, h - 1) * w + j.clamp(0, w - 1))[:, None] * bins
                near = self.table[cell + a0].double()
                next_ = self.table[cell + a1].double()
                value = (1 - fa) * near + fa * next_
                out = out + torch.where(inside, wx * wy * value, 0.0)
        blocked = ~grid.is_free(pose[:, :2])
        return torch.where(blocked[:, None], torch.zeros_like(out), out)


@functools.lru_cache(maxsize=8)
def _table(grid: OccupancyMap, max_range: float, angle_bins: int) -> RangeTable:
    return RangeTable(grid, max_range, angle_bins)


def range_table(grid: OccupancyMap, max_range: float, angle_bins: int = 360) -> RangeTable:
    """The ``RangeTable`` of ``grid``, built once per process per map and options."""
    return _table(grid, float(max_range), int(angle_bins))
