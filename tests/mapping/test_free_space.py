"""The agent's free-space map: growth, shrinking and replacement remap what was observed (an observed point stays
observed), the incremental ray marking equals the full-mask computation it replaced, and bad maps are refused."""

from __future__ import annotations

import numpy as np
import pytest

from hsgon_local.mapping.free_space import RAY_STRIDE, FloorLookup, FreeSpaceMap, ray_cells, ray_mask, sight_mask
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import Intrinsics, Observation, Pose
from hsgon_local.types.geometry import backproject, backproject_strided

GRID = 0.25
AT_ORIGIN = Pose(0.0, 0.0, 0.0, 0.0, 30.0)


def square(low: int, high: int) -> np.ndarray:
    return np.array([(x * GRID, z * GRID) for x in range(low, high) for z in range(low, high)], dtype=float)


def frame(depth: np.ndarray | float, pose: Pose = AT_ORIGIN) -> Observation:
    intrinsics = Intrinsics(64, 64, 90.0)
    depth = np.broadcast_to(np.asarray(depth, np.float32), (64, 64)).copy()
    return Observation(np.zeros((64, 64, 3), np.uint8), depth, pose, intrinsics)


def cells_of(space: FreeSpaceMap, mask: np.ndarray) -> set[tuple[int, int]]:
    return {cell for cell, on in zip(space.grid.cells, mask, strict=True) if on}


def test_an_observed_point_stays_observed_when_the_map_grows() -> None:
    space = FreeSpaceMap(ReachableGrid(square(-4, 5)), depth_range=1.2)
    space.look_from((0.0, 0.0))
    space.mark_rays(frame(1.0))
    before = cells_of(space, space.observed)
    version = space.version
    assert before and not space.observed.all()
    space.grow(square(-12, 13))
    assert len(space.grid.points) == 25 * 25
    assert before <= cells_of(space, space.observed)
    assert space.version > version  # the room layer segments again
    space.look_from((2.0, 2.0))  # the grown part is observed as the agent sees it
    assert len(cells_of(space, space.observed)) > len(before)


def test_shrinking_keeps_what_is_left_and_replacing_keeps_shared_cells() -> None:
    space = FreeSpaceMap(ReachableGrid(square(-4, 5)), depth_range=None)
    space.look_from((0.0, 0.0))
    assert space.observed.all()
    space.replace(square(-2, 3))
    assert len(space.grid.points) == 25 and space.observed.all()
    space.replace(square(1, 8))  # another map, overlapping in the cells 1..2
    shared = {(i, j) for i in (1, 2) for j in (1, 2)}
    assert cells_of(space, space.observed) == shared
    space.replace(square(-8, 9) * 2.0, grid_size=0.5)  # a coarser grid: the observed old points' cells
    assert cells_of(space, space.observed) == {(0, 0), (0, 1), (1, 0), (1, 1)}  # 0.25 -> 0, 0.5 -> 1 (0.5 m cells)


def test_a_point_given_twice_in_one_cell_is_one_grid_point() -> None:
    space = FreeSpaceMap(ReachableGrid(square(0, 3)))
    space.grow(square(0, 3) + 0.01)  # the same cells again, off by a centimetre
    assert len(space.grid.points) == 9


def test_an_empty_map_is_refused_and_blocked_cells_stay_off_it() -> None:
    space = FreeSpaceMap(ReachableGrid(square(0, 2)))
    with pytest.raises(ValueError, match="empty"):
        space.replace(np.zeros((0, 2)))
    space.block([(0, 0)])
    assert (0, 0) not in space.grid.cells and len(space.grid.points) == 3
    space.grow(square(0, 3))  # the robot's next map has the cell again: it stays off
    assert (0, 0) not in space.grid.cells and len(space.grid.points) == 8
    space.block(space.grid.cells)
    assert len(space.grid.points) == 8  # blocking everything leaves the map as it was, never empty


def test_strided_backprojection_equals_the_masked_one() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.0, 4.0, (64, 64)).astype(np.float32)
    depth[rng.random((64, 64)) < 0.2] = 0.0
    pose = Pose(1.0, 0.9, -2.0, 37.0, 30.0)
    intrinsics = Intrinsics(64, 64, 90.0)
    pixels = np.zeros((64, 64), dtype=bool)
    pixels[RAY_STRIDE // 2::RAY_STRIDE, RAY_STRIDE // 2::RAY_STRIDE] = True
    for limit in (None, 1.2):
        expected = backproject(depth, pose, intrinsics, pixels, limit)
        assert np.array_equal(backproject_strided(depth, pose, intrinsics, RAY_STRIDE, limit), expected)


def test_incremental_marking_equals_the_full_masks_of_every_frame() -> None:
    """The map marks only each new frame's rays and sight lines once; the union is the full per-frame masks'."""
    grid = ReachableGrid(square(-10, 11))
    rng = np.random.default_rng(1)
    frames = [frame(rng.uniform(0.5, 6.0, (64, 64)), Pose(x, 0.9, z, yaw, 30.0))
              for x, z, yaw in ((0.0, 0.0, 0.0), (0.0, 0.0, 120.0), (1.0, -0.5, 250.0), (-1.5, 1.0, 90.0))]
    for depth_range in (1.2, 10.0, None):
        space = FreeSpaceMap(grid, depth_range)
        plain = FloorLookup(grid)  # no margin: every sample bounds-checked
        expected = np.zeros(len(grid.points), dtype=bool)
        for observation in frames:
            space.look_from(observation.pose.xz)
            space.mark_rays(observation)
            expected |= sight_mask(grid, observation.pose.xz, depth_range, plain)
            expected |= ray_mask(observation, plain, len(grid.points), depth_range)
        assert np.array_equal(space.observed, expected)


def test_rays_leaving_the_margin_are_looked_up_with_bounds_checks() -> None:
    grid = ReachableGrid(square(0, 3))
    lookup = FloorLookup(grid, margin=1)
    far = frame(3.0, Pose(10.0, 0.0, 10.0, 225.0, 30.0))  # the camera 14 m away, looking at the grid
    assert len(ray_cells(far, lookup, None)) == len(ray_cells(far, FloorLookup(grid), None))


def test_the_observed_mask_is_read_only() -> None:
    space = FreeSpaceMap(ReachableGrid(square(0, 3)))
    with pytest.raises(ValueError):
        space.observed[0] = True
    with pytest.raises(AttributeError):
        space.grid = ReachableGrid(square(0, 2))  # type: ignore[misc]
