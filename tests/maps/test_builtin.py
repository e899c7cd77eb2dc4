"""The built-in maps: connected free space, walls, and the ambiguity each is made for."""

import numpy as np
import pytest
from scipy import ndimage

from flowbelief.maps import BUILTIN, MapError, OccupancyMap, builtin_map


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_free_space_is_one_connected_region_inside_a_wall(name):
    m = builtin_map(name)
    assert isinstance(m, OccupancyMap) and m.name == name and m.resolution == 0.1
    _, regions = ndimage.label(m.free)
    assert regions == 1
    assert m.occupied[:2].all() and m.occupied[-2:].all()
    assert m.occupied[:, :2].all() and m.occupied[:, -2:].all()
    assert (m.occupied | m.free).all()  # no unknown cell


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_walls_are_at_least_two_cells_thick(name):
    """No wall one cell thick: every occupied cell has an occupied neighbour across each
    axis (left or right, and above or below)."""
    occupied = np.pad(builtin_map(name).occupied, 1, constant_values=True)
    core = occupied[1:-1, 1:-1]
    across_x = occupied[1:-1, :-2] | occupied[1:-1, 2:]
    across_y = occupied[:-2, 1:-1] | occupied[2:, 1:-1]
    assert (~core | (across_x & across_y)).all()


def test_the_hall_is_symmetric_under_a_half_turn_only():
    m = builtin_map("hall")
    assert np.array_equal(m.occupied, m.occupied[::-1, ::-1])
    assert np.array_equal(m.free, m.free[::-1, ::-1])
    assert not np.array_equal(m.occupied, m.occupied[::-1])      # no mirror image: two
    assert not np.array_equal(m.occupied, m.occupied[:, ::-1])   # modes, not four
    x0, x1, y0, y1 = m.extent
    assert np.isclose(x0, -x1) and np.isclose(y0, -y1)  # the centre is (0, 0)
    assert np.isclose(x1 - x0, 12.4) and np.isclose(y1 - y0, 8.4)  # 12 m x 8 m inside
    assert ndimage.label(m.occupied[2:-2, 2:-2])[1] == 6  # six pillars


def test_the_corridors_rooms_are_identical():
    m = builtin_map("corridor")
    corridor = np.flatnonzero(m.free.sum(1) == m.free.sum(1).max())
    assert len(corridor) == 20 and m.free.sum(1).max() == 200  # 2 m x 20 m
    above = corridor.max() + 1
    labels, rooms = ndimage.label(m.free[above:])
    assert rooms == 4
    blocks = []
    for rows, cols in ndimage.find_objects(labels):
        assert cols.stop - cols.start == 40  # 4 m wide, 4 m deep plus the door's 2 rows
        assert rows.stop - rows.start == 42
        blocks.append(m.occupied[above:, cols.start - 2:cols.stop + 2])
    for block in blocks[1:]:
        assert np.array_equal(block, blocks[0])
    door = m.free[above]
    assert door.sum() == 4 * 10  # four doors 1 m wide


def test_an_unknown_name_lists_the_built_in_maps():
    with pytest.raises(MapError, match="corridor, hall"):
        builtin_map("maze")
