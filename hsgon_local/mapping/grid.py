"""A* and geodesic distances over the reachable grid.

Connectivity: 8-connected, diagonals allowed only when both side neighbours are reachable
(no corner cutting through an obstacle). 4-connected grid paths overestimate true walking
distance by up to 41 % (a staircase for a diagonal), which would deflate SPL's shortest path
less than the agent's path and distort the metric; 8 connections bound that error at about 8 %.
Path lengths are in metres; the heuristic is the octile distance, exact on an empty grid.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence

import numpy as np

from hsgon_local.types.errors import UserError

SQRT2 = math.sqrt(2.0)
Cell = tuple[int, int]


class UnreachableGoalError(UserError, ValueError):
    """No path exists between two points of the grid."""


class ReachableGrid:
    def __init__(self, points: np.ndarray, grid_size: float = 0.25) -> None:
        if len(points) == 0:
            raise ValueError("the reachable grid is empty")
        self.grid_size = grid_size
        points = np.asarray(points, dtype=float)
        self.points = points[np.lexsort((points[:, 1], points[:, 0]))]  # (x, z) order: nearest() ties are stable
        # np.rint rounds half to even, as round() in cell_of does: the same cells, without a Python loop
        self.cells: list[Cell] = [(i, j) for i, j in np.rint(self.points / grid_size).astype(np.int64).tolist()]
        self._cell_set = set(self.cells)
        self._neighbour_cache: dict[Cell, list[tuple[Cell, float]]] = {}  # filled as searches reach cells

    def _neighbours(self, cell: Cell) -> list[tuple[Cell, float]]:
        found = self._neighbour_cache.get(cell)
        if found is None:
            found = self._neighbour_cache[cell] = self._cell_neighbours(cell)
        return found

    def cell_of(self, x: float, z: float) -> Cell:
        return (round(x / self.grid_size), round(z / self.grid_size))

    def point_of(self, cell: Cell) -> tuple[float, float]:
        return (cell[0] * self.grid_size, cell[1] * self.grid_size)

    def _cell_neighbours(self, cell: Cell) -> list[tuple[Cell, float]]:
        i, j = cell
        result = []
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if (di, dj) == (0, 0) or (i + di, j + dj) not in self._cell_set:
                    continue
                if di and dj and ((i + di, j) not in self._cell_set or (i, j + dj) not in self._cell_set):
                    continue  # no corner cutting
                result.append(((i + di, j + dj), SQRT2 if di and dj else 1.0))
        return result

    def can_step(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Whether one move from point ``a`` to point ``b`` is an edge of the grid (8-connected, no corner cutting)."""
        source, target = self.cell_of(*a), self.cell_of(*b)
        return source in self._cell_set and any(cell == target for cell, _ in self._neighbours(source))

    def nearest(self, x: float, z: float) -> tuple[float, float]:
        """The reachable grid point nearest (straight line) to a world point; ties go to the first in (x, z) order."""
        distances = np.hypot(self.points[:, 0] - x, self.points[:, 1] - z)
        x_near, z_near = self.points[int(np.argmin(distances))]
        return (float(x_near), float(z_near))

    def _snap(self, point: tuple[float, float], what: str) -> Cell:
        cell = self.cell_of(*point)
        if cell not in self._cell_set:
            nx, nz = self.nearest(*point)
            if math.hypot(nx - point[0], nz - point[1]) > self.grid_size * 0.75:
                raise UnreachableGoalError(
                    f"{what} ({point[0]:.2f}, {point[1]:.2f}) is not on the reachable grid "
                    f"(nearest reachable point ({nx:.2f}, {nz:.2f})); use ReachableGrid.nearest() first"
                )
            cell = self.cell_of(nx, nz)
        return cell

    def path(self, start: tuple[float, float], goal: tuple[float, float]) -> list[tuple[float, float]]:
        """The shortest grid path from start to goal, both ends included (A*)."""
        source, target = self._snap(start, "start"), self._snap(goal, "goal")
        came_from: dict[Cell, Cell] = {}
        cost = {source: 0.0}
        frontier = [(self._octile(source, target), 0.0, source)]
        while frontier:
            _, so_far, cell = heapq.heappop(frontier)
            if cell == target:
                return self._unwind(came_from, cell)
            if so_far > cost[cell] + 1e-12:
                continue
            for neighbour, step in self._neighbours(cell):
                new_cost = so_far + step
                if new_cost < cost.get(neighbour, math.inf) - 1e-12:
                    cost[neighbour], came_from[neighbour] = new_cost, cell
                    heapq.heappush(frontier, (new_cost + self._octile(neighbour, target), new_cost, neighbour))
        raise UnreachableGoalError(
            f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is unreachable from ({start[0]:.2f}, {start[1]:.2f}): "
            "they are in different parts of the reachable grid"
        )

    def _unwind(self, came_from: dict[Cell, Cell], cell: Cell) -> list[tuple[float, float]]:
        cells = [cell]
        while cells[-1] in came_from:
            cells.append(came_from[cells[-1]])
        return [self.point_of(c) for c in reversed(cells)]

    @staticmethod
    def _octile(a: Cell, b: Cell) -> float:
        dx, dz = abs(a[0] - b[0]), abs(a[1] - b[1])
        return max(dx, dz) + (SQRT2 - 1.0) * min(dx, dz)

    def geodesic_distances(self, start: tuple[float, float]) -> np.ndarray:
        """Path length in metres from ``start`` to every grid point (``self.points`` order); inf if unreachable."""
        return self._dijkstra({self._snap(start, "start"): 0.0})

    def distances_to(self, seeds: np.ndarray, seed_metres: np.ndarray) -> np.ndarray:
        """Path length in metres to the nearest seed, every seed counted from its own start cost: ``seeds`` are
        (N, 2) grid points, ``seed_metres`` (N,) metres already travelled there (a multi-source Dijkstra; the
        grid is undirected, so it is also the distance from each point to its best seed). inf if unreachable."""
        costs: dict[Cell, float] = {}
        for (x, z), metres in zip(np.asarray(seeds, dtype=float).reshape(-1, 2), np.asarray(seed_metres, dtype=float),
                                  strict=True):
            cell = self._snap((float(x), float(z)), "seed")
            costs[cell] = min(costs.get(cell, math.inf), float(metres) / self.grid_size)
        return self._dijkstra(costs)

    def _dijkstra(self, sources: dict[Cell, float]) -> np.ndarray:
        """Dijkstra from ``sources`` (cell -> start cost in cells); metres per ``self.points`` entry."""
        cost = dict(sources)
        frontier = [(so_far, cell) for cell, so_far in sorted(sources.items())]
        heapq.heapify(frontier)
        while frontier:
            so_far, cell = heapq.heappop(frontier)
            if so_far > cost[cell] + 1e-12:
                continue
            for neighbour, step in self._neighbours(cell):
                if so_far + step < cost.get(neighbour, math.inf) - 1e-12:
                    cost[neighbour] = so_far + step
                    heapq.heappush(frontier, (so_far + step, neighbour))
        return np.array([cost.get(c, math.inf) * self.grid_size for c in self.cells])


def path_length(path: Sequence[tuple[float, float]]) -> float:
    """Length in metres of a polyline in the x-z plane."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(path, path[1:], strict=False)))


def cut_movement(path: Sequence[tuple[float, float]], max_metres: float | None,
                 rule: str = "path") -> list[tuple[float, float]]:
    """Where one movement along ``path`` stops (docs/protocol.md, "Settings"): the whole path without a limit;
    ``rule`` "path": after ``max_metres`` of path (``cut_path``); "radius": at ``radius_cut`` of ``max_metres``."""
    if max_metres is None:
        return list(path)
    if rule == "radius":
        return radius_cut(path, max_metres)
    if rule != "path":
        raise ValueError(f"the constrained rule must be path or radius, got {rule!r}")
    return cut_path(path, max_metres)


def radius_cut(path: Sequence[tuple[float, float]], radius: float) -> list[tuple[float, float]]:
    """The prefix of ``path`` up to its last point before it first leaves the ``radius`` circle (straight line,
    x-z) around its first point: the paper's "stops once it reaches a point within 1.2 m from the initial position".

    Around furniture or through a doorway this walks more than ``radius`` metres of path, never ends farther
    than ``radius`` from the start, and ends on a grid point of the path."""
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    kept = list(path[:1])
    for point in path[1:]:
        if math.dist(point, path[0]) > radius + 1e-9:
            break
        kept.append(point)
    return kept


def cut_path(path: Sequence[tuple[float, float]], max_metres: float) -> list[tuple[float, float]]:
    """The prefix of ``path`` no longer than ``max_metres``, ending on a grid point.

    Stopping on a grid point (not mid-edge) keeps the agent on reachable ground, so the
    walked distance is at most ``max_metres`` and at least ``max_metres`` minus one diagonal.
    """
    if max_metres < 0:
        raise ValueError(f"max_metres must be >= 0, got {max_metres}")
    kept = list(path[:1])
    walked = 0.0
    for a, b in zip(path, path[1:], strict=False):
        step = math.hypot(b[0] - a[0], b[1] - a[1])
        if walked + step > max_metres + 1e-9:
            break
        walked += step
        kept.append(b)
    return kept
