"""A VLFM-style baseline: frontier exploration on the observed grid, steered by a semantic value map.

VLFM (Yokoyama et al., 2024) paints a vision-language value on the map cells each view covers and walks to
the frontier of highest value. Ours does the same on the agent's own knowledge (docs/protocol.md, "VLFM-style
baseline"):

* **observed**: a reachable grid point within the setting's depth range of a scan position (all of them
  when the range is unlimited);
* **frontier**: an observed point with an unobserved reachable 8-neighbour;
* **value map**: every graph object within the depth range of a scan position counts as seen from there; the
  cosine between its name and the target (the run's text encoder) is painted on the observed cells of that
  scan position that lie within ``view_half_angle`` of the direction to the object, with VLFM's confidence
  cos²(θ / half-angle · π/2) (1 on the line of sight, 0 at the edge); a cell's value is the
  confidence-weighted mean of what was painted on it, 0 where nothing was;
* candidates are the unvisited frontiers (``frontier_<grid index>``), highest value first, then nearest to
  the agent's latest scan position, then by grid index.
* with the agent's own occupancy map (``map = "observed"``) the grid is the free floor it has seen, and the
  frontiers are the ones the agent gives (free cells with an unknown neighbour: ``ExplorationAware``'s
  ``frontier``), named by their cell (``frontier_<i>_<j>``: the grid changes between decisions, a cell does not);
  nothing of the true reachable set enters. With no frontier left (the whole grid observed, as
  after one scan in the unconstrained setting), the unvisited observed objects by cosine stand in for VLFM's
  "go to the detected target" (our detector never names a zero-shot target).

It reads only what the agent knows (its graph, grid, scan positions and depth range: ``ExplorationAware``),
never the evaluator's truth, and refuses to rank before the agent told it where it has been.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.ranking.rankers import SimilarityTable, sort_candidates
from hsgon_local.types import Candidate, Ranking
from hsgon_local.types.interfaces import TextEncoder

FRONTIER_PREFIX = "frontier_"
NEIGHBOURS = tuple((di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0))


def observed_mask(points: np.ndarray, scan_positions: np.ndarray, depth_range: float | None) -> np.ndarray:
    """Which grid points lie within the depth range of some scan position (all, when the range is unlimited)."""
    if depth_range is None:
        return np.ones(len(points), dtype=bool)
    if len(scan_positions) == 0:
        return np.zeros(len(points), dtype=bool)
    return (_distances(points, scan_positions) <= depth_range + 1e-9).any(axis=1)


def frontier_mask(grid: ReachableGrid, observed: np.ndarray) -> np.ndarray:
    """Observed grid points with at least one unobserved reachable 8-neighbour."""
    index = {cell: i for i, cell in enumerate(grid.cells)}
    frontier = np.zeros(len(grid.cells), dtype=bool)
    for i, (ci, cj) in enumerate(grid.cells):
        if not observed[i]:
            continue
        frontier[i] = any((n := index.get((ci + di, cj + dj))) is not None and not observed[n] for di, dj in NEIGHBOURS)
    return frontier


def value_map(points: np.ndarray, scan_positions: np.ndarray, depth_range: float | None,
              object_positions: np.ndarray, object_values: np.ndarray, view_half_angle_deg: float = 45.0) -> np.ndarray:
    """The confidence-weighted mean value painted on each grid point (0 where nothing was painted)."""
    total = np.zeros(len(points))
    weight = np.zeros(len(points))
    if len(object_positions) == 0 or len(scan_positions) == 0:
        return total
    half = math.radians(view_half_angle_deg)
    reach = math.inf if depth_range is None else depth_range + 1e-9
    for scan in scan_positions:
        to_cells = points - scan
        cell_distance = np.hypot(to_cells[:, 0], to_cells[:, 1])
        covered = (cell_distance <= reach) & (cell_distance > 1e-9)  # the scan's own cell has no direction
        for position, value in zip(object_positions, object_values, strict=True):
            to_object = position - scan
            object_distance = math.hypot(*to_object)
            if object_distance > reach or object_distance <= 1e-9:
                continue  # not seen from this scan position (or no direction to paint along)
            cosine = (to_cells @ to_object) / np.maximum(cell_distance * object_distance, 1e-12)
            angle = np.arccos(np.clip(cosine, -1.0, 1.0))
            inside = covered & (angle <= half)
            confidence = np.where(inside, np.cos(np.minimum(angle / half, 1.0) * math.pi / 2) ** 2, 0.0)
            total += confidence * value
            weight += confidence
    return np.divide(total, weight, out=np.zeros_like(total), where=weight > 1e-12)


def _distances(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points[:, None, :] - others[None, :, :], axis=2)


class FrontierNotReadyError(RuntimeError):
    """The frontier ranker was asked to rank before the agent gave it its grid and scan positions."""


class FrontierRanker:
    """VLFM-style: the unvisited frontier of the observed grid with the highest semantic value."""

    name = "vlfm"

    def __init__(self, encoder: TextEncoder, view_half_angle: float = 45.0) -> None:
        self.similarity = SimilarityTable(encoder)
        self.view_half_angle = view_half_angle
        self._grid: ReachableGrid | None = None
        self._scans = np.zeros((0, 2))
        self._depth_range: float | None = None
        self._frontier: np.ndarray | None = None

    def set_exploration(self, grid: ReachableGrid, scan_positions: Sequence[tuple[float, float]],
                        depth_range: float | None, frontier: np.ndarray | None = None) -> None:
        if frontier is not None and frontier.shape != (len(grid.points),):
            raise ValueError(f"frontier must be a mask over the grid's {len(grid.points)} points, got {frontier.shape}")
        self._grid = grid
        self._scans = np.asarray(scan_positions, dtype=float).reshape(-1, 2)
        self._depth_range = depth_range
        self._frontier = frontier

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        if self._grid is None:
            raise FrontierNotReadyError("the vlfm ranker needs the agent's grid and scan positions "
                                        "(set_exploration) before it can rank; use it through HSGONAgent")
        objects = list(graph.objects.values())
        sims = self.similarity.to_target(target, [o.name for o in objects])
        frontiers = self.frontiers(objects, sims, visited)
        candidates = frontiers or sort_candidates(  # all observed: the object most like the target stands in for a detection
            [Candidate(o.id, o.name, sims[o.name], o.position) for o in objects if o.id not in visited])
        return Ranking(candidates, ranker=self.name, info={"frontiers": len(frontiers)})

    def frontiers(self, objects: list, sims: dict[str, float], visited: set[str]) -> list[Candidate]:
        """The unvisited frontiers, best first: value, then distance from the latest scan position, then index."""
        grid = self._grid
        assert grid is not None
        points = grid.points
        observed = observed_mask(points, self._scans, self._depth_range)
        frontier = frontier_mask(grid, observed) if self._frontier is None else self._frontier
        names = ([f"{FRONTIER_PREFIX}{i}" for i in range(len(points))] if self._frontier is None
                 else [f"{FRONTIER_PREFIX}{i}_{j}" for i, j in grid.cells])
        positions = np.array([(o.position[0], o.position[2]) for o in objects]).reshape(-1, 2)
        values = value_map(points, self._scans, self._depth_range, positions,
                           np.array([sims[o.name] for o in objects]), self.view_half_angle)
        here = self._scans[-1] if len(self._scans) else points[0]
        order = []
        for i in np.flatnonzero(frontier):
            if names[i] not in visited:
                order.append((-round(float(values[i]), 9), round(math.dist(points[i], here), 9), int(i)))
        order.sort()
        return [Candidate(names[i], "frontier", -negative, (float(points[i, 0]), 0.0, float(points[i, 1])))
                for negative, _, i in order]
