"""The agent's free-space map: the grid it plans on and everything derived from it, owned in one place.

``FreeSpaceMap`` holds the grid (a ``ReachableGrid``), its dense floor lookup, which of its points the agent
has observed, and the lines of sight of its scan positions. The grid changes only through ``grow`` (more free
points) and ``replace`` (a new set: grown, shrunk or different), which remap the derived state by cell: an
observed point that is still on the grid stays observed. A scan position's line of sight is drawn once, on the
grid of its time (drawing every past one again on a 10,000-point map would cost a tenth of a second each).
Nothing else assigns the grid.

Observed floor (the room layer's input, ``agent/hsgon_agent.py``'s rule 1) is kept up to date incrementally:

* (a) **sight**: when a scan position first appears, the grid points within the depth range of it whose straight
  segment from the grid point nearest it, sampled every ``SIGHT_STEP`` cells, stays on grid cells;
* (b) **rays**: each frame marks the cells its depth rays pass over or end in (every ``RAY_STRIDE``-th pixel row
  and column with a valid depth within the range, from the camera to the point it hit, seen from above and
  sampled every half cell) and nothing else: only the new frame's rays are walked, never the whole grid, and a
  frame is skipped once every grid point is observed (it could add nothing).

``version`` counts the changes of the observed set or the grid, so the room segmentation runs again only when
what it segments changed.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable

import numpy as np

from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import Observation
from hsgon_local.types.geometry import backproject_strided

SIGHT_STEP = 0.5  # grid cells between the samples of a line of sight or a ray: no cell is stepped over
RAY_STRIDE = 8  # every 8th pixel row and column casts a ray (28 x 28 at 224 x 224: ~3 degrees apart, a cell at 5 m)

Position = tuple[float, float]


class FloorLookup:
    """The grid as a dense array of grid-point indices (-1 off the grid), for marking the cells that lines of
    sight and depth rays pass over. ``margin`` cells of -1 around the grid's bounding box let a ray that leaves
    the grid be looked up without a bounds check (``along`` falls back to one when a ray leaves even that)."""

    def __init__(self, grid: ReachableGrid, margin: int = 0) -> None:
        cells = np.asarray(grid.cells)
        self.grid_size, self.margin = grid.grid_size, margin
        self.low = cells.min(axis=0) - margin
        self.index = np.full(tuple(cells.max(axis=0) - self.low + 1 + margin), -1, dtype=np.int64)
        self.index[cells[:, 0] - self.low[0], cells[:, 1] - self.low[1]] = np.arange(len(cells))

    def indices_of(self, cells: np.ndarray) -> np.ndarray:
        """Grid indices of (N, 2) integer cells, -1 for a cell off the grid."""
        steps = np.asarray(cells, dtype=np.int64).reshape(-1, 2) - self.low
        inside = ((steps >= 0) & (steps < np.asarray(self.index.shape))).all(axis=1)
        clipped = np.clip(steps, 0, np.asarray(self.index.shape) - 1)
        return np.where(inside, self.index[clipped[:, 0], clipped[:, 1]], -1)

    def along(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(segments, samples) grid indices (-1: off the grid) of samples every ``SIGHT_STEP`` cells from each
        origin (x, z) to its end, both included. ``origins`` may be one (2,) point shared by every segment."""
        origins = np.asarray(origins, dtype=float)
        delta = ends - origins
        length = float(np.hypot(delta[..., 0], delta[..., 1]).max(initial=0.0))
        fractions = np.linspace(0.0, 1.0, max(1, math.ceil(length / (self.grid_size * SIGHT_STEP))) + 1)
        start = origins[:, None, :] if origins.ndim == 2 else origins[None, None, :]
        path = start + fractions[None, :, None] * delta[:, None, :]
        steps = np.rint(path / self.grid_size).astype(np.int64) - self.low
        shape = np.asarray(self.index.shape)
        if len(steps) and steps.min() >= 0 and (steps.max(axis=(0, 1)) < shape).all():
            return self.index[steps[..., 0], steps[..., 1]]  # every sample inside the margin: no clipping needed
        inside = ((steps >= 0) & (steps < shape)).all(axis=2)
        clipped = np.clip(steps, 0, shape - 1)
        return np.where(inside, self.index[clipped[..., 0], clipped[..., 1]], -1)


def sight_mask(grid: ReachableGrid, position: Position, depth_range: float | None,
               lookup: FloorLookup | None = None) -> np.ndarray:
    """Rule (a) for one scan position: the grid points within ``depth_range`` of it (no limit when None) whose
    straight segment from the grid point nearest it stays on grid cells."""
    lookup = lookup or FloorLookup(grid)
    origin = np.asarray(grid.nearest(*position))
    reach = np.hypot(*(grid.points - origin).T)
    near = np.flatnonzero(reach <= (math.inf if depth_range is None else depth_range + 1e-9))
    on_grid = lookup.along(np.repeat(origin[None, :], len(near), axis=0), grid.points[near]) >= 0
    mask = np.zeros(len(grid.points), dtype=bool)
    mask[near[on_grid.all(axis=1)]] = True
    return mask


def ray_cells(observation: Observation, lookup: FloorLookup, depth_range: float | None) -> np.ndarray:
    """Rule (b) for one frame: the grid indices (unsorted, maybe repeated) whose cell a depth ray passes over or
    ends in, from the camera to what it hit, seen from above."""
    hits = backproject_strided(observation.depth, observation.pose, observation.intrinsics, RAY_STRIDE, depth_range)
    if not len(hits):
        return np.zeros(0, dtype=np.int64)
    crossed = lookup.along(np.asarray(observation.pose.xz, dtype=float), hits[:, [0, 2]])
    return crossed[crossed >= 0]


def ray_mask(observation: Observation, lookup: FloorLookup, points: int, depth_range: float | None) -> np.ndarray:
    """``ray_cells`` as a mask over ``points`` grid points."""
    mask = np.zeros(points, dtype=bool)
    mask[ray_cells(observation, lookup, depth_range)] = True
    return mask


class FreeSpaceMap:
    """The grid the agent plans on, with what it observed of it (module docstring)."""

    def __init__(self, grid: ReachableGrid, depth_range: float | None = None) -> None:
        self.depth_range = depth_range
        self.positions: list[Position] = []  # scan positions, in order, each once
        self.blocked: set[tuple[int, int]] = set()  # cells the robot could not enter: kept off every later grid
        self.version = 0
        self._install(grid, self._lookup_for(grid), np.zeros(len(grid.points), dtype=bool))

    def copy(self) -> FreeSpaceMap:
        """The same map with its own observed floor, scan positions and blocked cells (the grid and its lookup
        are shared: ``replace`` installs new ones, nothing changes them)."""
        twin = copy.copy(self)
        twin.positions, twin.blocked, twin._observed = list(self.positions), set(self.blocked), self._observed.copy()
        return twin

    @property
    def grid(self) -> ReachableGrid:
        return self._grid

    @property
    def grid_size(self) -> float:
        return self._grid.grid_size

    @property
    def observed(self) -> np.ndarray:
        """Which grid points (``grid.points`` order) the agent has observed; read-only."""
        view = self._observed.view()
        view.flags.writeable = False
        return view

    def _lookup_for(self, grid: ReachableGrid) -> FloorLookup:
        # A margin of twice the depth range (a ray's footprint at a frame corner stays inside it: no bounds checks)
        reach = 0 if self.depth_range is None else math.ceil(2.0 * self.depth_range / grid.grid_size) + 2
        return FloorLookup(grid, margin=reach)

    def _install(self, grid: ReachableGrid, lookup: FloorLookup, observed: np.ndarray) -> None:
        self._grid, self.lookup, self._observed = grid, lookup, observed
        self._complete = bool(observed.all())
        self.version += 1

    def _mark(self, indices: np.ndarray) -> None:
        """Mark grid points observed (a mask or indices); a change bumps the version."""
        if self._complete:
            return
        fresh = indices & ~self._observed if indices.dtype == bool else indices[~self._observed[indices]]
        if fresh.any() if fresh.dtype == bool else len(fresh):
            self._observed[fresh] = True
            self._complete = bool(self._observed.all())
            self.version += 1

    # -------------------------------------------------------------- observing

    def look_from(self, position: Position) -> None:
        """A scan position: what is in its line of sight is observed (once per position)."""
        if position in self.positions:
            return
        self.positions.append(position)
        if not self._complete:
            self._mark(sight_mask(self._grid, position, self.depth_range, self.lookup))

    def mark_rays(self, observation: Observation) -> None:
        """One frame's depth rays: the cells they pass over or end in are observed."""
        if not self._complete:
            self._mark(ray_cells(observation, self.lookup, self.depth_range))

    # -------------------------------------------------------------- changing the grid

    def grow(self, points: Iterable[Position] | np.ndarray) -> None:
        """More free points (the map grew): the grid becomes the union; everything observed stays observed."""
        extra = np.asarray(points, dtype=float).reshape(-1, 2)
        self.replace(np.concatenate([self._grid.points, extra]))

    def replace(self, points: Iterable[Position] | np.ndarray, grid_size: float | None = None) -> None:
        """A new set of free points (grown, shrunk or another map, maybe on another grid size): each new point is
        observed when an observed old point lies in its cell."""
        size = self.grid_size if grid_size is None else grid_size
        kept = _unique_cells(np.asarray(points, dtype=float).reshape(-1, 2), size)
        if self.blocked:
            free = np.array([cell not in self.blocked for cell in map(tuple, np.rint(kept / size).astype(int).tolist())])
            kept = kept[free] if free.any() else kept  # never an empty map: a robot stands somewhere
        grid = ReachableGrid(kept, size)
        lookup = self._lookup_for(grid)
        old = self._grid.points[self._observed]
        observed = np.zeros(len(grid.points), dtype=bool)
        if len(old):
            indices = lookup.indices_of(np.rint(old / size).astype(np.int64))
            observed[indices[indices >= 0]] = True
        self._install(grid, lookup, observed)

    def block(self, cells: Iterable[tuple[int, int]]) -> None:
        """Cells the robot could not enter: off the grid now and after every later ``replace``/``grow`` (a map
        left with no cell keeps its last one)."""
        fresh = {(int(i), int(j)) for i, j in cells} - self.blocked
        if fresh:
            self.blocked |= fresh
            self.replace(self._grid.points)

    def frontier_mask(self) -> np.ndarray | None:
        """A given map has no unknown cells to border: no frontiers of its own (the ``vlfm`` ranker draws its
        own from the depth range)."""
        return None


def _unique_cells(points: np.ndarray, grid_size: float) -> np.ndarray:
    """One point per lattice cell (the first given), so a union of overlapping maps plans on each cell once."""
    if len(points) == 0:
        raise ValueError("the free-space map is empty")
    cells = np.rint(points / grid_size).astype(np.int64)
    _, first = np.unique(cells[:, 0] * (1 << 32) + cells[:, 1], return_index=True)
    return points[np.sort(first)]
