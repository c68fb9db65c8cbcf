"""The agent's own 2-D occupancy grid, from depth alone (``map = "observed"``).

Every cell of the ``grid_size`` lattice (cell ``(i, j)`` is centred on ``(i, j) * grid_size``, as the reachable
grids are) is one of three states:

* **free**: the agent stood in it; or floor was seen in it (a depth point within ``FLOOR_BAND`` of the floor) or
  it is beside where the agent stood (its footprint: the 8 cells around, which a camera tilted 30° down never
  sees), and nothing was seen above the floor in it;
* **occupied**: something was seen in it above the floor, up to ``OBSTACLE_TOP`` (what an agent 1.8 m tall
  would hit: furniture, a wall), or below the floor (a drop), or the robot reported it could not enter it, or
  (with ``robot_radius`` > 0, off by default) its centre lies within ``robot_radius`` of such an obstacle point
  (the robot's footprint: the classic inflated occupancy map);
* **unknown**: nothing was seen in it.

The floor's height comes from the camera: ``camera height above the floor`` (default AI2-THOR's standing agent,
0.901 m + 0.675 m) below the camera. Every ``OCCUPANCY_STRIDE``-th pixel row and column with a valid depth
within the setting's range counts; readings beyond it say nothing.

Why the footprint is off by default (issue 24, measured; docs/protocol.md, "The agent's map"): the world
(AI2-THOR's reachable positions, replayed by the offline world) lets the agent stand where its 0.2 m capsule
clears the *real* meshes, but the box world draws axis-aligned boxes bigger than those meshes, and reachable cells
lie 0.10-0.20 m from a drawn box; and 38 % of the refused steps are onto cells >= 0.5 m from anything seen.
Inflating by ``ROBOT_RADIUS`` cut the refused movements on the development houses (oracle 87 % -> 73 %, random
72 % -> 55 %) but lost the approach cells beside counters in the rooms (room set, observed map, 20 episodes: the
oracle's constrained SR 0.85 -> 0.60, semantic's 0.60 -> 0.35). Obstacle points inflate, not obstacle cells: a
point near a cell's edge must not push the robot a whole cell farther away.

The agent plans on the **free cells it has seen** plus where it stood (``plannable``); a **frontier** is a free
cell with an unknown 8-neighbour (the classic definition, as in VLFM). Cells are counted, not overwritten: once
something was seen in a cell it stays occupied (a robot should not drive into what it once saw).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import CAMERA_HEIGHT, Observation
from hsgon_local.types.geometry import backproject_strided

FLOOR_BAND = 0.1  # metres; a depth point this close to the floor's height is floor
OBSTACLE_TOP = 1.8  # metres above the floor; higher points (the ceiling, a shelf over free floor) say nothing
OCCUPANCY_STRIDE = 4  # every 4th pixel row and column (56 x 56 at 224 x 224: a 25 cm cell gets hits to ~5 m)
AGENT_Y_ABOVE_FLOOR = 0.901  # AI2-THOR: a standing agent's y over the floor
DEFAULT_CAMERA_HEIGHT = AGENT_Y_ABOVE_FLOOR + CAMERA_HEIGHT  # 1.576 m: the camera over the floor
ROBOT_RADIUS = 0.2  # metres; AI2-THOR's agent capsule (CharacterController radius 0.2 m): a robot's footprint to pass
_GROW = 16  # cells of slack added around the arrays when a point falls outside them

FREE, OCCUPIED, UNKNOWN = 0, 1, 2
NEIGHBOURS = tuple((di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0))


class OccupancyGrid:
    """Floor and obstacle hit counts per lattice cell, in arrays that grow as the agent sees farther."""

    def __init__(self, grid_size: float = 0.25, camera_height: float = DEFAULT_CAMERA_HEIGHT,
                 robot_radius: float = 0.0) -> None:
        if not 0.01 <= grid_size <= 5.0:
            raise ValueError(f"grid_size must be 0.01..5 metres, got {grid_size}")
        if not 0.05 <= camera_height <= 5.0:
            raise ValueError(f"camera_height must be 0.05..5 metres above the floor, got {camera_height}")
        if not 0.0 <= robot_radius <= 2.0:  # NaN fails too
            raise ValueError(f"robot_radius must be 0..2 metres, got {robot_radius}")
        self.grid_size, self.camera_height, self.robot_radius = grid_size, camera_height, robot_radius
        self._offsets = _disc_offsets(robot_radius, grid_size)
        self.origin = np.zeros(2, dtype=np.int64)  # the lattice cell of array index (0, 0)
        self.floor = np.zeros((0, 0), dtype=np.int32)
        self.obstacle = np.zeros((0, 0), dtype=np.int32)
        self.stood = np.zeros((0, 0), dtype=bool)
        self.footprint = np.zeros((0, 0), dtype=bool)
        self.blocked = np.zeros((0, 0), dtype=bool)
        self.crowded = np.zeros((0, 0), dtype=bool)  # centre within robot_radius of an obstacle point seen
        self.version = 0  # bumped whenever a cell's state may have changed

    # -------------------------------------------------------------- evidence

    def integrate(self, observation: Observation, depth_range: float | None) -> None:
        """One depth frame: the floor and obstacle points it shows, and the footprint of where it was taken."""
        pose = observation.pose
        self.stand(pose.xz)
        points = backproject_strided(observation.depth, pose, observation.intrinsics, OCCUPANCY_STRIDE, depth_range)
        if not len(points):
            return
        height = points[:, 1] - (pose.camera_position[1] - self.camera_height)
        floor = np.abs(height) <= FLOOR_BAND
        obstacle = ~floor & (height <= OBSTACLE_TOP)
        cells = np.rint(points[:, [0, 2]] / self.grid_size).astype(np.int64)
        self.record(cells[floor], cells[obstacle], points[obstacle][:, [0, 2]])

    def record(self, floor_cells: np.ndarray, obstacle_cells: np.ndarray,
               obstacle_points: np.ndarray | None = None) -> None:
        """One more floor hit in each of ``floor_cells`` and one more obstacle hit in each of ``obstacle_cells``
        ((N, 2) lattice cells; a cell may repeat); the cells within the robot's radius of ``obstacle_points``
        ((M, 2) x, z; by default the obstacle cells' centres) are crowded."""
        obstacle_cells = np.asarray(obstacle_cells, dtype=np.int64).reshape(-1, 2)
        self._count("floor", np.asarray(floor_cells, dtype=np.int64).reshape(-1, 2))
        self._count("obstacle", obstacle_cells)
        self._crowd(obstacle_cells * self.grid_size if obstacle_points is None
                    else np.asarray(obstacle_points, dtype=float).reshape(-1, 2))
        self.version += 1

    def _crowd(self, points: np.ndarray) -> None:
        """Mark crowded every cell whose centre lies closer than ``robot_radius`` to one of ``points`` (x, z)."""
        if not len(points) or not len(self._offsets):
            return
        around = np.rint(points / self.grid_size).astype(np.int64)[:, None, :] + self._offsets[None, :, :]
        gaps = around * self.grid_size - points[:, None, :]
        cells = around[gaps[..., 0] ** 2 + gaps[..., 1] ** 2 < (self.robot_radius - 1e-9) ** 2]
        if not len(cells):
            return
        self._cover(cells)
        index = cells - self.origin  # repeated cells are set twice: cheaper than sorting them out
        self.crowded[index[:, 0], index[:, 1]] = True

    def stand(self, xz: tuple[float, float]) -> None:
        """The agent stands here: its cell is free, the 8 around it are its footprint (free unless seen occupied)."""
        cell = np.rint(np.asarray(xz) / self.grid_size).astype(np.int64)
        around = cell + np.array([(0, 0), *NEIGHBOURS])
        self._cover(around)
        index = around - self.origin
        if not self.stood[index[0, 0], index[0, 1]]:
            self.stood[index[0, 0], index[0, 1]] = True
            self.footprint[index[:, 0], index[:, 1]] = True
            self.version += 1

    def block(self, cells: Iterable[tuple[int, int]]) -> None:
        """Cells the robot could not enter: occupied from now on, whatever was seen in them."""
        array = np.asarray(list(cells), dtype=np.int64).reshape(-1, 2)
        if not len(array):
            return
        self._cover(array)
        index = array - self.origin
        self.blocked[index[:, 0], index[:, 1]] = True
        self.version += 1

    def _count(self, name: str, cells: np.ndarray) -> None:
        """One more hit in each cell given (``name``: the ``floor`` or ``obstacle`` counts)."""
        if not len(cells):
            return
        self._cover(cells)  # may replace the arrays: look the counts up after it
        index = cells - self.origin
        np.add.at(getattr(self, name), (index[:, 0], index[:, 1]), 1)

    def _cover(self, cells: np.ndarray) -> None:
        """Grow the arrays so that every cell given has a place."""
        low, high = cells.min(axis=0), cells.max(axis=0)
        end = self.origin + np.asarray(self.floor.shape)
        if self.floor.size and (low >= self.origin).all() and (high < end).all():
            return
        new_low = np.minimum(low, self.origin) - _GROW if self.floor.size else low - _GROW
        new_end = np.maximum(high + 1, end) + _GROW if self.floor.size else high + 1 + _GROW
        shape = tuple(int(v) for v in new_end - new_low)
        at = self.origin - new_low
        for name in ("floor", "obstacle", "stood", "footprint", "blocked", "crowded"):
            old = getattr(self, name)
            grown = np.zeros(shape, dtype=old.dtype)
            grown[at[0]: at[0] + old.shape[0], at[1]: at[1] + old.shape[1]] = old
            setattr(self, name, grown)
        self.origin = new_low

    # -------------------------------------------------------------- states

    def states(self) -> np.ndarray:
        """The state (FREE, OCCUPIED, UNKNOWN) of every array cell."""
        occupied = ((self.obstacle > 0) | self.blocked | self.crowded) & ~self.stood
        free = ((self.floor > 0) | self.footprint) & ~occupied | self.stood
        return np.where(occupied, OCCUPIED, np.where(free, FREE, UNKNOWN)).astype(np.int8)

    def state_of(self, cell: tuple[int, int]) -> int:
        index = np.asarray(cell) - self.origin
        if (index < 0).any() or (index >= np.asarray(self.floor.shape)).any():
            return UNKNOWN
        return int(self.states()[index[0], index[1]])

    def free_cells(self) -> np.ndarray:
        """(N, 2) lattice cells that are free, in (i, j) order."""
        return self._cells(self.states() == FREE)

    def frontier_cells(self) -> np.ndarray:
        """(N, 2) free cells with at least one unknown 8-neighbour (outside the arrays is unknown), in (i, j) order."""
        states = self.states()
        unknown = np.pad(states == UNKNOWN, 1, constant_values=True)
        near_unknown = np.zeros(states.shape, dtype=bool)
        rows, cols = states.shape
        for di, dj in NEIGHBOURS:
            near_unknown |= unknown[1 + di: 1 + di + rows, 1 + dj: 1 + dj + cols]
        return self._cells((states == FREE) & near_unknown)

    def _cells(self, mask: np.ndarray) -> np.ndarray:
        return np.argwhere(mask).astype(np.int64) + self.origin


class ObservedMap:
    """``map = "observed"``: the agent's free-space map is its own occupancy grid. It plans on the free cells
    (``OccupancyGrid``'s states: floor seen, or its footprint, and nothing above the floor) and where it stood;
    every point of that grid is observed by construction. Built again from the occupancy only when it changed."""

    def __init__(self, grid_size: float = 0.25, depth_range: float | None = None,
                 camera_height: float = DEFAULT_CAMERA_HEIGHT, robot_radius: float = 0.0) -> None:
        self.occupancy = OccupancyGrid(grid_size, camera_height, robot_radius)
        self.depth_range = depth_range
        self.grid_size = grid_size
        self.positions: list[tuple[float, float]] = []
        self._grid: ReachableGrid | None = None
        self._built = -1  # the occupancy version the grid was built from

    @property
    def version(self) -> int:
        return self.occupancy.version

    @property
    def grid(self) -> ReachableGrid:
        """The free cells as a grid to plan on (at least where the agent stood: ask after its first frame)."""
        if self._grid is None or self._built != self.occupancy.version:
            cells = self.occupancy.free_cells()
            if not len(cells):
                raise ValueError("the observed map is empty: the agent has not seen a frame yet")
            self._grid = ReachableGrid(cells * self.grid_size, self.grid_size)
            self._built = self.occupancy.version
        return self._grid

    @property
    def observed(self) -> np.ndarray:
        return np.ones(len(self.grid.points), dtype=bool)

    def look_from(self, position: tuple[float, float]) -> None:
        if position not in self.positions:
            self.positions.append(position)
        self.occupancy.stand(position)

    def mark_rays(self, observation: Observation) -> None:
        self.occupancy.integrate(observation, self.depth_range)

    def block(self, cells: Iterable[tuple[int, int]]) -> None:
        self.occupancy.block(cells)

    def frontier_mask(self) -> np.ndarray:
        """Which points of ``grid`` are frontiers: free cells with an unknown 8-neighbour."""
        grid = self.grid
        frontier = {(int(i), int(j)) for i, j in self.occupancy.frontier_cells().tolist()}
        return np.array([cell in frontier for cell in grid.cells], dtype=bool)


def _disc_offsets(radius: float, grid_size: float) -> np.ndarray:
    """(K, 2) cell offsets around a point's own cell that a disc of ``radius`` about the point may reach."""
    if radius <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    reach = math.floor(radius / grid_size + 0.5)  # a point lies within half a cell of its own cell's centre
    span = range(-reach, reach + 1)
    return np.array([(di, dj) for di in span for dj in span], dtype=np.int64)
