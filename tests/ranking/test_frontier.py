"""The VLFM-style baseline on small built grids: what counts as observed and as a frontier, the value map by hand,
the frontier of highest value chosen (by the ranker and by the agent), visited frontiers, the fallback, errors."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from hsgon_local.agent.assembly import make_backend
from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent
from hsgon_local.config.run_config import RANKER_CHOICES, ConfigError, make_run_config
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.frontier import (
    FrontierNotReadyError,
    FrontierRanker,
    frontier_mask,
    observed_mask,
    value_map,
)
from hsgon_local.types import Intrinsics, Observation, Pose
from hsgon_local.types.protocol import SETTINGS
from tests.fakes import TinyEncoder, add_object

# cosines with the target "bread": toaster 0.8, sock 0.1, lamp 0.3
COSINES = {"toaster": 0.8, "sock": 0.1, "lamp": 0.3}


class DesignedEncoder:
    """Unit vectors whose cosine with the first text (the target) is the designed one (0 for unknown names)."""

    name = "designed"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        rows = [np.array([1.0, 0.0, 0.0])]
        for text in texts[1:]:
            c = COSINES.get(text, 0.0)
            rows.append(np.array([c, math.sqrt(1 - c * c), 0.0]))
        return np.stack(rows)


def corridor(length_cells: int = 17, width_cells: int = 3) -> ReachableGrid:
    """A straight corridor: x = 0 .. 4 m, z = 0 .. 0.5 m, 0.25 m cells."""
    return ReachableGrid(np.array([(i * 0.25, j * 0.25) for i in range(length_cells) for j in range(width_cells)]))


def test_observed_points_and_frontiers_on_a_built_corridor() -> None:
    grid = corridor()
    scans = np.array([[2.0, 0.25]])
    observed = observed_mask(grid.points, scans, 1.0)
    distance = np.hypot(grid.points[:, 0] - 2.0, grid.points[:, 1] - 0.25)
    assert (observed == (distance <= 1.0 + 1e-9)).all()
    frontier = frontier_mask(grid, observed)
    # a frontier is observed with an unobserved neighbour: the observed points at the two ends of the seen stretch
    expected = {(round(x, 2), round(z, 2)) for (x, z), seen in zip(grid.points, observed, strict=True)
                if seen and any(not observed[k] for k in range(len(grid.points))
                                if 0 < max(abs(grid.points[k, 0] - x), abs(grid.points[k, 1] - z)) <= 0.25 + 1e-9)}
    assert {(round(x, 2), round(z, 2)) for x, z in grid.points[frontier]} == expected
    assert expected and all(abs(x - 2.0) >= 0.75 for x, _ in expected)  # only at the ends, never in the middle
    assert observed_mask(grid.points, scans, None).all()  # unlimited depth: everything is observed
    assert not frontier_mask(grid, observed_mask(grid.points, scans, None)).any()
    assert not observed_mask(grid.points, np.zeros((0, 2)), 1.0).any()


def test_the_value_map_by_hand() -> None:
    points = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [math.cos(math.radians(22.5)), math.sin(math.radians(22.5))],
                       [3.0, 0.0], [0.0, 0.0]])
    scans = np.array([[0.0, 0.0]])
    # one object 0.5 m along +x, cosine 0.8; half-angle 45°
    values = value_map(points, scans, 2.0, np.array([[0.5, 0.0]]), np.array([0.8]), 45.0)
    assert values[0] == pytest.approx(0.8)  # on the line of sight
    assert values[1] == 0.0 and values[2] == 0.0  # 90° and 180° off: nothing painted
    assert values[3] == pytest.approx(0.8)  # a single painter: the weighted mean is its value (confidence cos² 45°)
    assert values[4] == 0.0 and values[5] == 0.0  # beyond the depth range; the scan's own cell has no direction
    # two objects painting the same cell: the confidence-weighted mean, cos²(θ/45°·90°) each
    two = value_map(points[3:4], scans, 2.0, np.array([[0.5, 0.0], [0.0, 0.5]]), np.array([0.8, 0.2]), 45.0)
    w_x, w_z = math.cos(math.pi / 4) ** 2, 0.0  # 22.5° off +x, 67.5° off +z (outside 45°: weight 0)
    assert two[0] == pytest.approx((w_x * 0.8 + w_z * 0.2) / (w_x + w_z))
    wide = value_map(points[3:4], scans, 2.0, np.array([[0.5, 0.0], [0.0, 0.5]]), np.array([0.8, 0.2]), 90.0)
    w_x, w_z = math.cos(22.5 / 90 * math.pi / 2) ** 2, math.cos(67.5 / 90 * math.pi / 2) ** 2
    assert wide[0] == pytest.approx((w_x * 0.8 + w_z * 0.2) / (w_x + w_z))
    # an object out of the depth range of the scan was not seen from it: it paints nothing
    assert not value_map(points, scans, 0.4, np.array([[0.5, 0.0]]), np.array([0.8]), 45.0).any()
    assert not value_map(points, scans, 2.0, np.zeros((0, 2)), np.zeros(0), 45.0).any()


def ranker_on_corridor(objects: list[tuple[str, str, tuple[float, float, float]]], depth: float | None = 1.0):
    graph = HierarchicalSceneGraph()
    for node_id, name, position in objects:
        add_object(graph, node_id, name, position)
    ranker = FrontierRanker(DesignedEncoder())
    grid = corridor()
    ranker.set_exploration(grid, [(2.0, 0.25)], depth)
    return ranker, graph, grid


def test_it_goes_to_the_frontier_of_highest_value() -> None:
    # a toaster (0.8) seen towards +x, a sock (0.1) towards -x: the +x end of the corridor is worth more
    ranker, graph, grid = ranker_on_corridor([("obj_0", "toaster", (2.6, 0.9, 0.25)), ("obj_1", "sock", (1.4, 0.1, 0.25))])
    ranking = ranker.rank("bread", graph, set())
    best = ranking.candidates[0]
    assert best.node_id.startswith("frontier_") and best.name == "frontier"
    assert best.position[0] >= 2.75  # the +x end
    assert best.score == pytest.approx(max(c.score for c in ranking.candidates))
    assert best.score == pytest.approx(0.8, abs=1e-6)  # painted by the toaster alone
    far_side = [c for c in ranking.candidates if c.position[0] <= 1.25]
    assert far_side and all(c.score == pytest.approx(0.1, abs=1e-6) for c in far_side)
    assert ranking.info["frontiers"] == len(ranking.candidates)
    # every candidate id names its grid point
    for candidate in ranking.candidates:
        index = int(candidate.node_id.removeprefix("frontier_"))
        assert tuple(grid.points[index]) == (candidate.position[0], candidate.position[2])
    # swap the names: the other end wins
    swapped, graph2, _ = ranker_on_corridor([("obj_0", "sock", (2.6, 0.9, 0.25)), ("obj_1", "toaster", (1.4, 0.1, 0.25))])
    assert swapped.rank("bread", graph2, set()).candidates[0].position[0] <= 1.25


def test_ties_go_to_the_nearer_frontier_and_visited_frontiers_are_skipped() -> None:
    ranker, graph, grid = ranker_on_corridor([])  # nothing seen: every frontier is worth 0
    ranker.set_exploration(grid, [(1.5, 0.25)], 1.0)
    ranking = ranker.rank("bread", graph, set())
    distances = [math.dist((c.position[0], c.position[2]), (1.5, 0.25)) for c in ranking.candidates]
    assert distances == sorted(distances) and all(c.score == 0.0 for c in ranking.candidates)
    first = ranking.candidates[0].node_id
    again = ranker.rank("bread", graph, {first})
    assert first not in [c.node_id for c in again.candidates] and len(again.candidates) == len(ranking.candidates) - 1


def test_with_no_frontier_left_the_object_most_like_the_target_stands_in() -> None:
    ranker, graph, _ = ranker_on_corridor([("obj_0", "sock", (2.6, 0.1, 0.25)), ("obj_1", "toaster", (1.4, 0.9, 0.25)),
                                          ("obj_2", "lamp", (3.6, 1.0, 0.25))], depth=None)
    ranking = ranker.rank("bread", graph, {"obj_1"})
    assert [c.node_id for c in ranking.candidates] == ["obj_2", "obj_0"]
    assert ranking.info["frontiers"] == 0


def test_it_refuses_to_rank_before_the_agent_said_where_it_has_been() -> None:
    with pytest.raises(FrontierNotReadyError, match="set_exploration"):
        FrontierRanker(DesignedEncoder()).rank("bread", HierarchicalSceneGraph(), set())


class _NoPerception:
    name = "none"


def test_the_agent_walks_to_the_best_frontier_and_faces_onwards() -> None:
    graph_objects = [("obj_0", "toaster", (2.6, 0.9, 0.25)), ("obj_1", "sock", (1.4, 0.1, 0.25))]
    ranker = FrontierRanker(DesignedEncoder())
    agent = HSGONAgent(Perception(_NoPerception(), _NoPerception(), _NoPerception()), ranker,  # type: ignore[arg-type]
                       AgentConfig())
    grid = corridor()
    agent.reset("bread", grid, SETTINGS["constrained"])
    for node_id, name, position in graph_objects:
        add_object(agent.graph, node_id, name, position)
    agent.scan_positions.append((2.0, 0.25))
    pose = Pose(2.0, 0.9, 0.25, 0.0, 30.0)
    observation = Observation(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.float32), pose, Intrinsics(8, 8))
    action = agent.decide(observation)
    best = ranker.rank("bread", agent.graph, set()).candidates[0]
    assert action.kind == "frontier" and action.node_id == best.node_id
    assert action.point == (best.position[0], best.position[2])
    # it faces onwards, past the frontier, away from where it stands
    assert action.look_at[0] > action.point[0] and math.dist(action.look_at, action.point) == pytest.approx(1.0)
    # arriving there marks the frontier visited
    agent._goal = action
    agent._arrive(Observation(observation.rgb, observation.depth, pose.moved_to(*action.point), observation.intrinsics))
    assert action.node_id in agent.visited


def test_vlfm_is_a_ranker_choice_of_both_backends() -> None:
    assert "vlfm" in RANKER_CHOICES
    for backend in ("local", "openai"):
        config = make_run_config(backend, "vlfm")
        assert config.ranker.type_name == "vlfm"
        assert isinstance(make_backend(config, text_encoder=TinyEncoder()).ranker, FrontierRanker)
    with pytest.raises(ConfigError, match=r"VLFMConfig.view_half_angle must be in \(0, 180\] degrees"):
        make_run_config("local", "vlfm").ranker.with_field("view_half_angle", 0.0)


def test_with_the_agents_own_frontiers_it_ranks_those_named_by_their_cell() -> None:
    """map = "observed": the agent gives its frontiers (free cells with an unknown neighbour); the ranker uses them,
    not the depth-range frontiers of the grid it is given, and names them by cell (the grid changes each decision)."""
    ranker, graph, grid = ranker_on_corridor([("obj_0", "toaster", (2.6, 0.9, 0.25))], depth=None)
    frontier = np.zeros(len(grid.points), dtype=bool)
    ends = [i for i, (x, _) in enumerate(grid.points) if x in (grid.points[:, 0].min(), grid.points[:, 0].max())]
    frontier[ends] = True
    ranker.set_exploration(grid, [(2.0, 0.25)], None, frontier)
    ranking = ranker.rank("bread", graph, set())
    assert len(ranking.candidates) == len(ends) and ranking.info["frontiers"] == len(ends)
    for candidate in ranking.candidates:
        i, j = (int(v) for v in candidate.node_id.removeprefix("frontier_").split("_"))
        assert grid.point_of((i, j)) == (candidate.position[0], candidate.position[2])
    with pytest.raises(ValueError, match="frontier"):
        ranker.set_exploration(grid, [(2.0, 0.25)], None, frontier[:-1])
