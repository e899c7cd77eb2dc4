"""The occupancy grid: its checks, cell lookup, free-space draws and fingerprint."""

import numpy as np
import pytest
import torch
from scipy import stats

from flowbelief.maps import MapError, OccupancyMap


def grid(h=4, w=5, resolution=0.5, origin=(1.0, -2.0)):
    occupied = np.zeros((h, w), bool)
    occupied[0, :] = True
    free = ~occupied
    free[1, 0] = False  # unknown
    return OccupancyMap(occupied, free, resolution, origin, name="test")


def test_fields_and_extent():
    m = grid()
    assert m.shape == (4, 5)
    assert m.resolution == 0.5 and m.origin == (1.0, -2.0)
    assert m.extent == (1.0, 3.5, -2.0, 0.0)
    assert m.blocked[1, 0] and m.blocked[0, 3] and not m.blocked[2, 2]


@pytest.mark.parametrize("kwargs, message", [
    ({"occupied": np.zeros(5, bool)}, "2-D"),
    ({"occupied": np.zeros((0, 5), bool), "free": np.ones((0, 5), bool)}, "2-D"),
    ({"free": np.ones((4, 5), np.uint8)}, "boolean"),
    ({"free": np.ones((4, 6), bool), "occupied": np.zeros((4, 5), bool)}, "differ in shape"),
    ({"resolution": 0.0}, "resolution"),
    ({"resolution": float("nan")}, "resolution"),
    ({"resolution": True}, "resolution"),
    ({"origin": (0.0, float("inf"))}, "origin"),
    ({"origin": (0.0, 1.0, 2.0)}, "origin"),
    ({"occupied": np.ones((4, 5), bool)}, "both occupied and free"),
    ({"free": np.zeros((4, 5), bool)}, "no free space"),
])
def test_bad_grids_are_refused(kwargs, message):
    fields = {"occupied": np.zeros((4, 5), bool), "free": np.ones((4, 5), bool),
              "resolution": 0.1, "origin": (0.0, 0.0), "name": "bad", **kwargs}
    with pytest.raises(MapError, match=message):
        OccupancyMap(**fields)


def test_cells_and_is_free_at_known_points():
    m = grid()
    xy = torch.tensor([[1.01, -1.99],   # cell [0, 0]: occupied
                       [1.01, -1.49],   # cell [1, 0]: unknown
                       [2.3, -0.6],     # cell [2, 2]: free
                       [3.49, -0.01],   # cell [3, 4]: free, the last one
                       [0.9, -1.0],     # left of the grid
                       [2.0, 0.0]],     # the top edge: outside
                      dtype=torch.float64)
    row, col, inside = m.cells(xy)
    assert row[:4].tolist() == [0, 1, 2, 3] and col[:4].tolist() == [0, 0, 2, 4]
    assert inside.tolist() == [True, True, True, True, False, False]
    assert m.is_free(xy).tolist() == [False, False, True, True, False, False]


def two_rooms() -> OccupancyMap:
    """Free cells: a 2 x 3 block and a 4 x 4 block, apart."""
    free = np.zeros((8, 12), bool)
    free[1:3, 1:4] = True
    free[2:6, 6:10] = True
    return OccupancyMap(~free, free, 0.25, (-1.0, 3.0))


def test_sample_free_lands_in_free_cells_uniformly():
    m = two_rooms()
    n = 40_000
    xy = m.sample_free(n, torch.Generator().manual_seed(1))
    assert xy.shape == (n, 2) and xy.dtype == torch.float64
    assert bool(m.is_free(xy).all())
    row, col, _ = m.cells(xy)
    small = (col < 5).double().mean().item()
    assert abs(small - 6 / 22) < 4 * np.sqrt(6 / 22 * 16 / 22 / n)
    counts = np.bincount((row * m.shape[1] + col).numpy(), minlength=m.free.size)
    counts = counts[m.free.reshape(-1)]
    assert stats.chisquare(counts).pvalue > 1e-3
    # within a cell, uniform too: the fractional position's mean is a half
    within = ((xy - torch.tensor(m.origin, dtype=torch.float64)) / m.resolution) % 1
    assert torch.allclose(within.mean(0), torch.full((2,), 0.5, dtype=torch.float64),
                          atol=0.01)


def test_sample_free_is_reproducible():
    m = two_rooms()
    a = m.sample_free(10, torch.Generator().manual_seed(3))
    b = m.sample_free(10, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_fingerprint_changes_with_one_cell_and_with_the_frame():
    m = grid()
    assert m.fingerprint() == grid().fingerprint()
    free = m.free.copy()
    free[3, 3] = False
    assert OccupancyMap(m.occupied, free, m.resolution, m.origin).fingerprint() != \
        m.fingerprint()
    assert grid(resolution=0.25).fingerprint() != m.fingerprint()
    assert grid(origin=(1.0, -2.5)).fingerprint() != m.fingerprint()
