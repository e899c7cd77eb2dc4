"""Ray casting: the leaping traversal equals a fine brute-force march, the table's ranges
are exact at cell centres along its directions, and beams from inside walls read 0."""

import math

import numpy as np
import torch

from flowbelief.maps import OccupancyMap
from flowbelief.maps.raycast import RangeTable, cast_rays


def _random_map(seed: int = 0) -> OccupancyMap:
    rng = np.random.default_rng(seed)
    occupied = rng.random((30, 40)) < 0.08
    occupied[:, :1] = occupied[:, -1:] = True
    return OccupancyMap(occupied, ~occupied, 0.25, (-2.0, 1.0), "random")


def _march(blocked: np.ndarray, start: np.ndarray, angle: np.ndarray, max_cells: float,
           step: float = 1e-3) -> np.ndarray:
    """The first blocked cell (or the grid's edge) by tiny steps: a slow reference."""
    h, w = blocked.shape
    t = np.arange(0.0, max_cells + step, step)
    points = start[:, None, :] + t[None, :, None] * np.stack([np.cos(angle), np.sin(angle)],
                                                             -1)[:, None, :]
    col, row = np.floor(points[..., 0]).astype(int), np.floor(points[..., 1]).astype(int)
    outside = (col < 0) | (col >= w) | (row < 0) | (row >= h)
    hit = outside | blocked[row.clip(0, h - 1), col.clip(0, w - 1)]
    first = np.where(hit.any(1), hit.argmax(1), len(t) - 1)
    return np.minimum(t[first], max_cells)


def test_the_traversal_equals_a_fine_march() -> None:
    grid = _random_map()
    rng = np.random.default_rng(1)
    free = np.argwhere(grid.free)[rng.integers(0, grid.free.sum(), 300)]
    start = free[:, ::-1] + rng.random((300, 2))  # (col, row), anywhere in free cells
    angle = rng.uniform(-math.pi, math.pi, 300)
    angle[:8] = [0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 3 * math.pi / 4, 1e-12, 0]
    fast = cast_rays(torch.as_tensor(grid.blocked), torch.as_tensor(start),
                     torch.as_tensor(angle), 12.0).numpy()
    slow = _march(grid.blocked, start, angle, 12.0)
    np.testing.assert_allclose(fast, slow, atol=2e-3)  # the march's step
    assert (fast < 12.0).mean() > 0.5  # most rays hit something


def test_the_table_is_exact_at_cell_centres_and_zero_inside_walls() -> None:
    grid = _random_map(2)
    table = RangeTable(grid, max_range=3.0, angle_bins=16)
    rows, cols = np.nonzero(grid.free)
    pick = np.arange(0, len(rows), 37)
    centre = np.stack([grid.origin[0] + (cols[pick] + 0.5) * grid.resolution,
                       grid.origin[1] + (rows[pick] + 0.5) * grid.resolution], -1)
    heading = np.full(len(pick), 2 * math.pi / 16 * 3)  # along the table's 4th direction
    pose = torch.as_tensor(np.concatenate([centre, heading[:, None]], -1))
    got = table.ranges(pose, torch.zeros(1, dtype=torch.float64))[:, 0].numpy()
    start = np.stack([cols[pick] + 0.5, rows[pick] + 0.5], -1)
    expected = _march(grid.blocked, start, heading, 3.0 / grid.resolution) * grid.resolution
    np.testing.assert_allclose(got, expected, atol=1e-3)
    wall = np.argwhere(grid.occupied)[0]
    inside = torch.tensor([[grid.origin[0] + (wall[1] + 0.5) * grid.resolution,
                            grid.origin[1] + (wall[0] + 0.5) * grid.resolution, 0.3]],
                          dtype=torch.float64)
    assert (table.ranges(inside, torch.zeros(4, dtype=torch.float64)) == 0).all()


def test_ranges_are_continuous_in_the_heading() -> None:
    occupied = np.zeros((40, 40), bool)
    occupied[[0, -1]] = occupied[:, [0, -1]] = True
    grid = OccupancyMap(occupied, ~occupied, 0.1, (0.0, 0.0), "box")
    table = RangeTable(grid, max_range=10.0, angle_bins=360)
    heading = torch.linspace(-0.3, 0.3, 61, dtype=torch.float64)
    pose = torch.stack([torch.full_like(heading, 2.0), torch.full_like(heading, 2.0), heading],
                       -1)
    ranges = table.ranges(pose, torch.zeros(1, dtype=torch.float64))[:, 0]
    # the wall at x = 3.9 seen from x = 2: 1.9 / cos(heading), to within a table step
    np.testing.assert_allclose(ranges.numpy(), 1.9 / np.cos(heading.numpy()), rtol=2e-3)
