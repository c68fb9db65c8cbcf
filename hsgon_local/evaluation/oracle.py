"""The ``oracle`` ranker (the oracle reference: not an optimum) and its config: only the episode runner may fill it.

It reads the evaluator's ``SceneTruth`` (and, on the agent's own map, the world's true reachable grid). Its adapter
config builds an empty ``OracleSlot``; the runner
(``hsgon_local.evaluation.runs.run_configured_episode``) fills the slot with an ``OracleRanker`` for one episode
and empties it afterwards, so no agent-side object holds the truth outside an oracle episode, and a slot used
outside the runner fails with a clear error.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from hsgon_local.config.adapter_registry import AdapterConfig, BuildContext, register_adapter
from hsgon_local.evaluation.runner import SUCCESS_DISTANCE, EpisodeSpec
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.ranking.frontier import FRONTIER_PREFIX
from hsgon_local.ranking.rankers import sort_candidates  # best first, ties by id (one order for all rankers)
from hsgon_local.types import Candidate, Pose, Ranking
from hsgon_local.types.errors import UserError
from hsgon_local.types.interfaces import Environment, GroundTruthSource, Ranker
from hsgon_local.world.truth import SceneTruth

UNREACHABLE_METRES = 1e6  # a candidate with no true path to the target ranks last (a finite score for the records)


class OracleOutsideRunnerError(RuntimeError):
    """The oracle ranker was asked to rank by something other than the episode runner."""


class OracleRanker:
    """The oracle reference: the agent's own candidates ordered by their true distance to the nearest instance
    of the target, closest first. Two definitions, by map mode (docs/protocol.md, "Rankers"):

    * given map (``grid`` None; the room set's committed definition): the unvisited workspaces, by straight-line
      (x-z) distance from each workspace's position to the nearest target box centre;
    * observed map (``grid`` the world's true reachable grid): every candidate the agent has, its unvisited
      workspaces **and** its unvisited frontiers, by the true geodesic distance to the nearest target instance:
      the straight step from the candidate to its nearest true grid point, plus the shortest grid path from
      there to a grid point within the success distance of an instance, plus the straight line from that point
      to the instance's box centre (``target_distances``). A frontier cell that is not a true grid point (floor
      the agent saw where the world lets no one stand) has no such distance and ranks last.

    Built only by ``run_configured_episode`` from the evaluator's ``SceneTruth``; it sees the agent's graph and
    frontiers, so it is bounded by what the agent perceived, like every other ranker."""

    name = "oracle"

    def __init__(self, truth: SceneTruth, target: str, grid: ReachableGrid | None = None,
                 success_distance: float = SUCCESS_DISTANCE) -> None:
        self.truth = truth
        self.targets = truth.target_positions(target)  # (N, 2) x, z of the target's instances (box centres)
        self.grid = grid
        self.geodesic = None if grid is None else target_distances(grid, self.targets, success_distance)

    def distance(self, x: float, z: float) -> float:
        """The distance this oracle ranks by (straight line on a given map, geodesic on the observed one)."""
        if self.grid is None or self.geodesic is None:
            return float(min(((self.targets[:, 0] - x) ** 2 + (self.targets[:, 1] - z) ** 2) ** 0.5))
        points = self.grid.points
        gaps = np.hypot(points[:, 0] - x, points[:, 1] - z)
        nearest = int(np.argmin(gaps))
        return float(min(gaps[nearest] + self.geodesic[nearest], UNREACHABLE_METRES))

    def frontier_distance(self, x: float, z: float) -> float:
        """A frontier is a floor cell the agent would stand on: its geodesic distance when the cell is on the true
        grid; a cell the world doesn't hold (floor the agent saw where it can't stand) ranks after every other."""
        assert self.grid is not None
        if float(np.min(np.hypot(self.grid.points[:, 0] - x, self.grid.points[:, 1] - z))) > self.grid.grid_size / 2:
            return UNREACHABLE_METRES
        return self.distance(x, z)

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str],
             frontiers: Sequence[Candidate] = ()) -> Ranking:
        candidates = [Candidate(w.id, w.name, -self.distance(w.position[0], w.position[2]), w.position)
                      for w in graph.workspaces.values() if w.id not in visited]
        if self.grid is not None:
            candidates += [Candidate(f.node_id, f.name, -self.frontier_distance(f.position[0], f.position[2]), f.position)
                           for f in frontiers if f.node_id not in visited]
        return Ranking(sort_candidates(candidates), ranker=self.name)


def target_distances(grid: ReachableGrid, targets: np.ndarray, success_distance: float) -> np.ndarray:
    """Per true grid point, the geodesic distance to the nearest target instance: the shortest grid path to a
    point within ``success_distance`` of an instance's box centre plus the straight line from there to that
    centre (the last stretch, which the success rule measures straight). inf where nothing is reachable."""
    points = grid.points
    gaps = np.min(np.hypot(points[:, None, 0] - targets[None, :, 0], points[:, None, 1] - targets[None, :, 1]), axis=1)
    near = gaps <= success_distance
    if not near.any():
        return np.full(len(points), np.inf)
    return grid.distances_to(points[near], gaps[near])


def frontier_candidates(grid: ReachableGrid, frontier: np.ndarray) -> list[Candidate]:
    """The agent's frontier cells as candidates, named as the ``vlfm`` ranker names them (``frontier_<i>_<j>``)."""
    points = grid.points
    return [Candidate(f"{FRONTIER_PREFIX}{i}_{j}", "frontier", 0.0, (float(points[k, 0]), 0.0, float(points[k, 1])))
            for k, (i, j) in enumerate(grid.cells) if frontier[k]]


class OracleSlot:
    """What the ``oracle`` adapter config builds: an empty place the runner fills with an ``OracleRanker`` for
    one episode. Ranking with it empty (outside ``run_configured_episode``) is an error, never a silent guess.

    It is ``ExplorationAware``: the agent tells it its frontiers before each decision (only with its own map,
    ``map = "observed"``; a given map has none), and the oracle ranks them beside the workspaces."""

    name = "oracle"

    def __init__(self) -> None:
        self.oracle: OracleRanker | None = None
        self._frontiers: list[Candidate] = []

    def set_exploration(self, grid: ReachableGrid, scan_positions: Sequence[tuple[float, float]],
                        depth_range: float | None, frontier: np.ndarray | None = None) -> None:
        self._frontiers = [] if frontier is None else frontier_candidates(grid, frontier)

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        if self.oracle is None:
            raise OracleOutsideRunnerError(
                "the oracle ranker is an evaluator-side reference: only "
                "hsgon_local.evaluation.runs.run_configured_episode builds it (from the environment's ground truth) "
                "for the episode it runs; run the episode through it"
            )
        return self.oracle.rank(target, graph, visited, self._frontiers)


@register_adapter("oracle", "ranker")
@dataclass(frozen=True)
class OracleRankerConfig(AdapterConfig):
    """The oracle reference (true distance to the target): it reads the evaluator's ground truth, so ``build()`` gives
    only an empty slot that ``hsgon_local.evaluation.runs.run_configured_episode`` fills for each episode it runs;
    ranking with it anywhere else raises ``OracleOutsideRunnerError``."""

    def build(self, context: BuildContext) -> Any:
        return OracleSlot()


def truth_for_oracle(env: Environment, spec: EpisodeSpec, scan_horizon: float) -> SceneTruth:
    """The evaluator's truth of the episode's scene. A world tells it only once the scene is loaded, so the scene
    is loaded here at the pose ``run_episode`` starts from (its frame is the one the episode begins with)."""
    if not isinstance(env, GroundTruthSource):
        raise UserError(f"--ranker oracle needs the ground truth of the world, and {type(env).__name__} gives none; "
                        "it is a reference for simulated or labelled worlds only")
    start = spec.start or env.start_pose(spec.scene)
    env.reset(spec.scene, Pose(start.x, start.y, start.z, start.yaw, scan_horizon))
    return env.truth()


@contextmanager
def oracle_for_episode(ranker: Ranker, truth: SceneTruth | None, target: str, grid: ReachableGrid | None = None,
                       success_distance: float = SUCCESS_DISTANCE) -> Iterator[None]:
    """Fill the agent's oracle slot (its ranker) for one episode and empty it afterwards, whatever happens.
    ``grid``: the world's true reachable grid, given for the observed map (the geodesic oracle over frontiers)."""
    slot = ranker if isinstance(ranker, OracleSlot) else None
    if slot is None or truth is None:
        yield
        return
    slot.oracle = OracleRanker(truth, target, grid, success_distance)
    try:
        yield
    finally:
        slot.oracle = None
