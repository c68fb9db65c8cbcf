"""Where the agent can go on its own map: approach points, planned paths, exploration goals and blocked moves.

With a **given** map (the whole reachable grid, or the robot's own occupancy map handed in) it does what the
agent always did: a candidate's approach point is the grid point nearest it, exploration heads for the grid
point farthest from every scan position, and the runner plans the path on the environment's grid.

With the **observed** map (``mapping.occupancy.ObservedMap``) the agent plans on the free cells it has seen
plus where it stood, and nothing else:

* a candidate's approach point is the grid point nearest it among those its path can reach from where it
  stands (none reachable: the candidate is passed over);
* exploration goes to a **frontier** (a free cell with an unknown 8-neighbour) by this rule: among the
  reachable frontier cells farther than the arrival tolerance, those in a frontier of at least
  ``MIN_FRONTIER_CELLS`` 8-connected cells (a gap, not a speck) when there are any, the one with the
  shortest path, ties to the first in (x, z) order; it faces onwards, 1 m past the frontier. With no
  frontier left, the reachable point farthest from every scan position (the given-map rule on its own map);
* every move carries the path it planned on its own map, which the runner walks on the environment.

A **blocked** move (the environment refused a step: the agent stands short of where its walk, cut at the
setting's step limit, should have ended; or a robot reported it with ``report_blocked``) marks the first cell
of the path it did not enter as occupied, and the goal's approach point is never chosen again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hsgon_local.mapping.free_space import FreeSpaceMap
from hsgon_local.mapping.grid import ReachableGrid, UnreachableGoalError, cut_movement
from hsgon_local.mapping.occupancy import NEIGHBOURS, ObservedMap

MIN_FRONTIER_CELLS = 2  # an 8-connected frontier this many cells long is a way onwards; one cell is a speck
FACE_BEYOND = 1.0  # metres past an exploration goal to face on arrival (into the unknown side)

Point = tuple[float, float]
AgentMap = FreeSpaceMap | ObservedMap


class Navigator:
    """The agent's planner on its own map (module docstring)."""

    def __init__(self, space: AgentMap, arrive_tolerance: float, max_step_metres: float | None,
                 constrained_rule: str = "path") -> None:
        self.map = space
        self.arrive_tolerance, self.max_step_metres = arrive_tolerance, max_step_metres
        self.constrained_rule = constrained_rule
        self.blocked_goals: set[Point] = set()
        self._reach: tuple[int, Point, np.ndarray] | None = None  # (map version, from, path length per grid point)

    @property
    def observed_mode(self) -> bool:
        return isinstance(self.map, ObservedMap)

    # -------------------------------------------------------------- goals

    def approach(self, x: float, z: float, here: Point, exact: bool = False) -> Point | None:
        """The point to go to for a candidate at (x, z): on a given map its nearest grid point; on the observed
        map its nearest reachable one (None when nothing is reachable, or, ``exact``, when that is not the
        candidate's own cell: a frontier is gone to, not approached); never a blocked goal."""
        grid = self.map.grid
        if not self.observed_mode:
            point = grid.nearest(x, z)
            return None if point in self.blocked_goals else point
        usable = np.isfinite(self.reach(here)) & ~self._blocked_mask(grid)
        if not usable.any():
            return None
        distances = np.where(usable, np.hypot(grid.points[:, 0] - x, grid.points[:, 1] - z), np.inf)
        nearest = int(np.argmin(distances))
        if exact and distances[nearest] > grid.grid_size / 2:
            return None
        return (float(grid.points[nearest, 0]), float(grid.points[nearest, 1]))

    def path(self, here: Point, point: Point) -> tuple[Point, ...] | None:
        """The path planned on the observed map (starting exactly where the agent stands), None on a given map."""
        if not self.observed_mode:
            return None
        steps = self.map.grid.path(here, point)
        return (here, *steps[1:])

    def explore(self, here: Point, scan_positions: Sequence[Point]) -> tuple[Point, Point]:
        """An exploration goal and what to face there (module docstring's rules)."""
        grid = self.map.grid
        scans = np.asarray(scan_positions, dtype=float).reshape(-1, 2)
        gaps = np.min(np.linalg.norm(grid.points[:, None, :] - scans[None, :, :], axis=2), axis=1)
        if not self.observed_mode:
            point = tuple(grid.points[int(np.argmax(gaps))])
            return point, point  # type: ignore[return-value]
        reach = self.reach(here)
        away = np.hypot(grid.points[:, 0] - here[0], grid.points[:, 1] - here[1]) > self.arrive_tolerance
        usable = np.isfinite(reach) & away & ~self._blocked_mask(grid)
        frontier = self.map.frontier_mask() & usable
        if frontier.any():
            wide = frontier & _wide_frontiers(grid, self.map.frontier_mask(), MIN_FRONTIER_CELLS)
            chosen = wide if wide.any() else frontier
            index = int(np.argmin(np.where(chosen, reach, np.inf)))
        elif usable.any():
            index = int(np.argmax(np.where(usable, gaps, -np.inf)))
        else:
            return here, here  # nowhere to go on what it has seen: stay and look again
        point = (float(grid.points[index, 0]), float(grid.points[index, 1]))
        return point, beyond(here, point, FACE_BEYOND)

    def reach(self, here: Point) -> np.ndarray:
        """Path length from ``here`` to every point of the map's grid (inf: not reachable), cached per map."""
        version = self.map.version
        if self._reach is None or self._reach[0] != version or self._reach[1] != here:
            self._reach = (version, here, self.map.grid.geodesic_distances(here))
        return self._reach[2]

    def _blocked_mask(self, grid: ReachableGrid) -> np.ndarray:
        if not self.blocked_goals:
            return np.zeros(len(grid.points), dtype=bool)
        return np.array([(float(x), float(z)) in self.blocked_goals for x, z in grid.points])

    # -------------------------------------------------------------- blocked moves

    def expected_stop(self, path: Sequence[Point]) -> Point:
        """Where a walk along ``path`` ends when nothing refuses a step (cut by the setting's movement rule)."""
        return cut_movement(path, self.max_step_metres, self.constrained_rule)[-1]

    def note_blocked(self, goal: Point, path: Sequence[Point] | None, here: Point) -> None:
        """The move to ``goal`` stopped at ``here``: the first cell of its path not entered is occupied from now
        on and ``goal`` is never chosen again. Without a recorded path one is planned on the map from ``here``."""
        self.blocked_goals.add(goal)
        if path is None:
            try:
                path = self.map.grid.path(here, goal)
            except UnreachableGoalError:
                return
        if len(path) < 2:
            return
        stopped = int(np.argmin([math.dist(point, here) for point in path]))
        if stopped + 1 < len(path):
            size = self.map.grid.grid_size
            x, z = path[stopped + 1]
            self.map.block([(round(x / size), round(z / size))])


def beyond(origin: Point, point: Point, metres: float = 1.0) -> Point:
    """A floor point ``metres`` past ``point`` on the line from ``origin`` (what to face on arriving there)."""
    dx, dz = point[0] - origin[0], point[1] - origin[1]
    length = math.hypot(dx, dz) or 1.0
    return (point[0] + metres * dx / length, point[1] + metres * dz / length)


def _wide_frontiers(grid: ReachableGrid, frontier: np.ndarray, min_cells: int) -> np.ndarray:
    """The frontier points whose 8-connected frontier has at least ``min_cells`` cells."""
    index = {cell: i for i, cell in enumerate(grid.cells) if frontier[i]}
    wide = np.zeros(len(grid.points), dtype=bool)
    seen: set[int] = set()
    for start in index.values():
        if start in seen:
            continue
        part, queue = [start], [start]
        seen.add(start)
        while queue:
            ci, cj = grid.cells[queue.pop()]
            for di, dj in NEIGHBOURS:
                n = index.get((ci + di, cj + dj))
                if n is not None and n not in seen:
                    seen.add(n)
                    part.append(n)
                    queue.append(n)
        if len(part) >= min_cells:
            wide[part] = True
    return wide
