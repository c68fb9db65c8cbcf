"""The agent's own occupancy grid (``map = "observed"``): cell states from floor and obstacle hits, the frontier
definition on a small built grid, the map built from real depth frames, and bad input refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.mapping.occupancy import (
    FREE,
    NEIGHBOURS,
    OCCUPIED,
    ROBOT_RADIUS,
    UNKNOWN,
    ObservedMap,
    OccupancyGrid,
)
from hsgon_local.types import Intrinsics, Pose
from hsgon_local.world.scenes import Scene, SceneObject, SceneSet, load_scenes


def built_grid() -> OccupancyGrid:
    """A 6 x 5 room of seen floor (i 0..5, j 0..4) whose column i = 6 is a wall, with one table cell at (2, 2)."""
    grid = OccupancyGrid(0.25)
    floor = [(i, j) for i in range(6) for j in range(5)]
    grid.record(np.array(floor * 2), np.array([(6, j) for j in range(-1, 6)] + [(2, 2)]))
    return grid


def test_frontiers_are_exactly_the_free_cells_with_an_unknown_neighbour() -> None:
    grid = built_grid()
    frontier = {tuple(c) for c in grid.frontier_cells().tolist()}
    states = {(i, j): grid.state_of((i, j)) for i in range(-2, 9) for j in range(-2, 8)}
    expected = {cell for cell, state in states.items() if state == FREE
                and any(states[(cell[0] + di, cell[1] + dj)] == UNKNOWN for di, dj in NEIGHBOURS)}
    assert frontier == expected
    assert (5, 2) not in frontier  # by the wall: only occupied and free neighbours
    assert grid.state_of((5, 2)) == FREE and grid.state_of((6, 2)) == OCCUPIED
    assert (1, 2) not in frontier and grid.state_of((2, 2)) == OCCUPIED  # beside the table: not a frontier either
    assert {(0, 0), (0, 2), (3, 0), (5, 4), (5, 0)} <= frontier  # along the unknown sides, corners by the wall too
    assert grid.state_of((20, 20)) == UNKNOWN  # far outside the arrays


def test_obstacles_win_stood_cells_stay_free_and_blocked_cells_are_occupied() -> None:
    grid = built_grid()
    grid.stand((0.5, 0.5))  # cell (2, 2) is the table: the agent stood beside it
    assert grid.state_of((2, 2)) == FREE  # where the agent stood is free, whatever was seen there
    grid.stand((-0.5, 0.5))  # beyond the seen floor: its footprint (8 cells around) counts as free
    assert grid.state_of((-3, 2)) == FREE and grid.state_of((-4, 2)) == UNKNOWN
    grid.block([(1, 1)])
    assert grid.state_of((1, 1)) == OCCUPIED
    assert {tuple(c) for c in grid.free_cells().tolist()} >= {(0, 0), (2, 2), (-2, 2)}


def test_bad_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="grid_size"):
        OccupancyGrid(0.0)
    with pytest.raises(ValueError, match="camera_height"):
        OccupancyGrid(0.25, camera_height=-1.0)
    with pytest.raises(ValueError, match="not seen a frame"):
        _ = ObservedMap(0.25).grid


@pytest.fixture(scope="module")
def scan() -> tuple[OfflineEnvironment, ObservedMap]:
    env = OfflineEnvironment(load_scenes(None), Intrinsics(224, 224, 90.0))
    start = env.start_pose("FloorPlan1")
    observation = env.reset("FloorPlan1", Pose(start.x, start.y, start.z, start.yaw, 30.0))
    space = ObservedMap(0.25, depth_range=1.2)
    for _ in range(12):
        space.look_from(observation.pose.xz)
        space.mark_rays(observation)
        observation = env.rotate(30.0)
    return env, space


def test_a_scan_of_a_real_room_maps_free_floor_near_the_agent_and_its_walls(scan) -> None:
    env, space = scan
    start = env.pose.xz
    cells = set(space.grid.cells)
    truth = set(env.grid.cells)
    assert env.grid.cell_of(*start) in cells
    assert len(cells & truth) >= 0.6 * len(cells)  # mostly floor the simulator calls reachable (the rest: its walls
    # stand inside the scene bounds where the box world draws them, and clearance; a refused step teaches the agent)
    reach = np.hypot(space.grid.points[:, 0] - start[0], space.grid.points[:, 1] - start[1])
    assert reach.max() <= 1.2 * np.sqrt(2) + 0.25  # nothing beyond what the 1.2 m depth range can show
    assert (space.occupancy.states() == OCCUPIED).any()
    assert np.isfinite(space.grid.geodesic_distances(start)).sum() > 9  # the agent can leave its footprint


def test_the_observed_map_marks_its_frontiers_on_its_own_grid(scan) -> None:
    _, space = scan
    mask = space.frontier_mask()
    frontier = {tuple(c) for c in space.occupancy.frontier_cells().tolist()}
    assert mask.shape == (len(space.grid.points),) and mask.any()
    assert {cell for cell, on in zip(space.grid.cells, mask, strict=True) if on} == frontier
    assert space.observed.all()  # the grid is what it saw: all of it observed


# ------------------------------------------------------------------ the robot's footprint (issue 24)


def _clear_of(cells, boxes, radius: float, size: float) -> set[tuple[int, int]]:
    """The world's rule, as AI2-THOR's reachable positions follow it: a cell is standable when its centre keeps
    ``radius`` from every box footprint (x, z: (low, high) pairs; walls included)."""
    kept = set()
    for i, j in cells:
        x, z = i * size, j * size
        gaps = [math.hypot(max(lo[0] - x, 0.0, x - hi[0]), max(lo[1] - z, 0.0, z - hi[1])) for lo, hi in boxes]
        if min(gaps) >= radius - 1e-9:
            kept.add((i, j))
    return kept


def _box_room() -> tuple[Scene, list]:
    """A 4 x 4 m room (walls at its bounds) with one dresser; its reachable grid is the world's clearance rule."""
    dresser = SceneObject(id="Dresser|1", type="Dresser", position=(2.0, 0.4, 1.95), rotation=(0.0, 0.0, 0.0),
                          aabb_center=(2.0, 0.4, 1.95), aabb_size=(0.6, 0.8, 0.6), receptacle=True)
    walls = [((-1.0, -1.0), (0.0, 5.0)), ((4.0, -1.0), (5.0, 5.0)), ((-1.0, -1.0), (5.0, 0.0)), ((-1.0, 4.0), (5.0, 5.0))]
    boxes = [((1.7, 1.65), (2.3, 2.25)), *walls]
    lattice = [(i, j) for i in range(17) for j in range(17)]
    reachable = sorted(_clear_of(lattice, boxes, ROBOT_RADIUS, 0.25))
    scene = Scene("Built", "Bedroom", (dresser,), np.array(reachable, dtype=float) * 0.25, 0.25, (0.0, 0.0, 0.0),
                  (4.0, 2.5, 4.0), Pose(2.0, 0.901, 1.25, 0.0, 30.0))
    return scene, boxes


def _scanned(scene: Scene, robot_radius: float) -> tuple[OfflineEnvironment, ObservedMap]:
    """The agent's scan (12 frames, 30 degrees apart) from the start, 0.4 m in front of the dresser."""
    env = OfflineEnvironment(SceneSet([scene], "built"), Intrinsics(224, 224, 90.0))
    observation = env.reset("Built")
    space = ObservedMap(0.25, depth_range=None, robot_radius=robot_radius)
    for _ in range(12):
        space.look_from(observation.pose.xz)
        space.mark_rays(observation)
        observation = env.rotate(30.0)
    return env, space


def test_the_inflated_map_never_holds_free_a_cell_the_world_refuses() -> None:
    scene, _ = _box_room()
    env, space = _scanned(scene, ROBOT_RADIUS)
    truth = set(env.grid.cells)
    free = {tuple(c) for c in space.occupancy.free_cells().tolist()}
    assert free <= truth, sorted(free - truth)
    assert len(free) >= 0.5 * len(truth)  # and it still maps most of the room
    for cell in [(8, 6), (7, 6), (9, 6)]:  # the cells between the start and the dresser: 0.15 m from its front
        assert space.occupancy.state_of(cell) == OCCUPIED
    # without the footprint the same frames hold free floor the world refuses: the test has teeth
    _, bare = _scanned(scene, 0.0)
    assert {tuple(c) for c in bare.occupancy.free_cells().tolist()} - truth


def test_obstacle_points_crowd_the_cells_within_the_robot_radius_only() -> None:
    grid = OccupancyGrid(0.25, robot_radius=0.2)
    grid.record(np.array([(i, j) for i in range(2, 8) for j in range(-2, 3)]), np.array([(4, 0)]),
                np.array([(1.1, 0.0)]))  # floor all round, one obstacle point 0.1 m into cell (4, 0)
    states = {(i, j): grid.state_of((i, j)) for i in range(2, 8) for j in range(-2, 3)}
    crowded = {cell for cell, state in states.items() if state == OCCUPIED}
    assert crowded == {(4, 0), (5, 0)}  # its own cell, and (1.25, 0) 0.15 m away; (3, 0) is 0.35 m, (5, 1) 0.29 m
    edge = OccupancyGrid(0.25, robot_radius=0.2)
    edge.record(np.array([(5, 0), (4, 0)]), np.zeros((0, 2)), np.array([(1.05, 0.0)]))
    assert edge.state_of((5, 0)) == FREE  # exactly the radius away: the robot fits


def test_a_bad_robot_radius_is_refused() -> None:
    with pytest.raises(ValueError, match="robot_radius"):
        OccupancyGrid(0.25, robot_radius=-0.1)
    with pytest.raises(ValueError, match="robot_radius"):
        ObservedMap(0.25, robot_radius=float("nan"))
