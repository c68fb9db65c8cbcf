"""The oracle ranker (the oracle reference): its order is the true distance to the target, only the runner builds it,
and no agent-side object ever holds the evaluator's truth except the oracle the runner injected."""

from __future__ import annotations

import math
import types
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hsgon_local.agent.assembly import make_agent, make_backend
from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import RANKER_CHOICES, make_run_config
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.oracle import OracleOutsideRunnerError, OracleRanker, OracleSlot
from hsgon_local.evaluation.runner import EpisodeSpec, distance_to_target
from hsgon_local.evaluation.runs import run_configured_episode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import Intrinsics, NavigateTo, Observation
from hsgon_local.world.scenes import Scene, load_scenes
from hsgon_local.world.truth import SceneTruth, TruthObject
from tests.fakes import TinyEncoder, add_workspace

SCENE, TARGET = "DemoKitchen", "Bread"
EVALUATOR_SIDE = (SceneTruth, TruthObject, Scene, OfflineEnvironment)


def truth_with(*instances: tuple[str, float, float]) -> SceneTruth:
    return SceneTruth("built", tuple(TruthObject(f"{t}|{i}", t, (x, 0.9, z), (0.2, 0.2, 0.2))
                                     for i, (t, x, z) in enumerate(instances)))


def test_the_oracle_orders_the_agents_workspaces_by_true_distance_to_the_nearest_instance() -> None:
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (0.0, 0.9, 0.0))
    add_workspace(graph, "ws_1", "dining table", (3.0, 0.7, 0.0))
    add_workspace(graph, "ws_2", "shelf", (0.0, 1.2, 2.1))
    add_workspace(graph, "ws_3", "desk", (5.0, 0.7, 5.0))
    truth = truth_with(("Bread", 3.0, 0.5), ("Bread", 0.0, 2.0), ("Apple", 5.0, 5.0))
    oracle = OracleRanker(truth, "Bread")
    ranking = oracle.rank("bread", graph, visited={"ws_2"})
    # ws_2 (0.1 m from a bread) is visited; ws_1 0.5 m; ws_0 2.0 m; ws_3 sits on an apple, 4.61 m from a bread
    assert [c.node_id for c in ranking.candidates] == ["ws_1", "ws_0", "ws_3"]
    assert [c.score for c in ranking.candidates] == pytest.approx([-0.5, -2.0, -np.hypot(2.0, 4.5)])
    assert ranking.ranker == "oracle"
    targets = truth.target_positions("Bread")
    for candidate in ranking.candidates:  # the score is the runner's own distance rule, negated
        assert -candidate.score == pytest.approx(distance_to_target(candidate.position[0], candidate.position[2], targets))
    # the same candidates as the semantic ranker: every unvisited workspace, never an object
    assert {c.node_id for c in oracle.rank("bread", graph, set()).candidates} == set(graph.workspaces)
    assert oracle.rank("bread", HierarchicalSceneGraph(), set()).candidates == []
    with pytest.raises(Exception, match="not in scene"):
        OracleRanker(truth, "Laptop")


def test_the_oracle_is_a_ranker_choice_whose_config_builds_only_an_empty_slot() -> None:
    assert "oracle" in RANKER_CHOICES
    config = make_run_config("local", "oracle")
    assert config.ranker.type_name == "oracle" and config.ranker_label() == "oracle"
    assert make_run_config("openai", "oracle").ranker.type_name == "oracle"
    backend = make_backend(config, text_encoder=TinyEncoder())
    assert isinstance(backend.ranker, OracleSlot) and backend.ranker.oracle is None
    agent = make_agent(backend)
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (0.0, 0.9, 0.0))
    with pytest.raises(OracleOutsideRunnerError, match="only hsgon_local.evaluation.runs.run_configured_episode"):
        agent.ranker.rank("bread", graph, set())


class _NoTruth:
    """An environment with no ground truth to give (a robot without labels)."""

    name = "robot"


def test_the_oracle_needs_a_world_with_ground_truth() -> None:
    from hsgon_local.types.errors import UserError

    backend = make_backend(make_run_config("local", "oracle"), text_encoder=TinyEncoder())
    with pytest.raises(UserError, match="ground truth"):
        run_configured_episode(_NoTruth(), backend, EpisodeSpec(SCENE, TARGET))  # type: ignore[arg-type]


# ---------------------------------------------------------------- what the agent can reach


def references(root: object, kinds: tuple[type, ...], skip: tuple[type, ...] = ()) -> list[str]:
    """Attribute paths from ``root`` to every object of ``kinds`` (through attributes, containers and closures)."""
    found: list[str] = []
    seen: set[int] = set()
    queue: deque[tuple[object, str]] = deque([(root, "agent")])
    while queue:
        obj, path = queue.popleft()
        if id(obj) in seen or isinstance(obj, (str, bytes, int, float, complex, bool, type(None), type,
                                               types.ModuleType)):
            continue
        seen.add(id(obj))
        if isinstance(obj, kinds):
            found.append(path)
            continue
        if isinstance(obj, skip):
            continue
        queue.extend(_children(obj, path))
    return found


def _children(obj: Any, path: str) -> Iterator[tuple[object, str]]:
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            yield from ((v, f"{path}[]") for v in obj.ravel())
        return
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield key, f"{path}.key"
            yield value, f"{path}[{key!r}]"
        return
    if isinstance(obj, (list, tuple, set, frozenset, deque)):
        yield from ((v, f"{path}[{i}]") for i, v in enumerate(obj))
        return
    if isinstance(obj, types.MethodType):
        yield obj.__self__, f"{path}.__self__"
        return
    if isinstance(obj, types.FunctionType):
        yield from ((c.cell_contents, f"{path}.<closure>") for c in obj.__closure__ or () if _filled(c))
        return
    for name, value in getattr(obj, "__dict__", {}).items():
        yield value, f"{path}.{name}"
    for name in getattr(type(obj), "__slots__", ()):
        if hasattr(obj, name):
            yield getattr(obj, name), f"{path}.{name}"


def _filled(cell: Any) -> bool:
    try:
        cell.cell_contents  # noqa: B018 - an empty cell raises
    except ValueError:
        return False
    return True


class WatchedAgent(HSGONAgent):
    """The real agent, which records what it can reach at every decision (in the middle of the episode)."""

    reached: list[list[str]]
    decisions: list[NavigateTo]

    def decide(self, observation: Observation) -> NavigateTo:
        self.reached.append(references(self, EVALUATOR_SIDE, skip=(Observation,)))
        self.decisions.append(super().decide(observation))
        return self.decisions[-1]


def watched(backend) -> WatchedAgent:
    plain = make_agent(backend)
    agent = WatchedAgent(plain.perception, plain.ranker, plain.config)
    agent.reached, agent.decisions = [], []
    return agent


@pytest.fixture(scope="module")
def env() -> OfflineEnvironment:
    return OfflineEnvironment(load_scenes(None), Intrinsics(96, 96, 90.0))


@pytest.mark.parametrize("ranker", ["semantic", "random", "nearest", "vlfm", "oracle"])
def test_no_agent_side_object_holds_the_truth_except_the_injected_oracle(env: OfflineEnvironment, ranker: str) -> None:
    backend = make_backend(make_run_config("local", ranker), text_encoder=TinyEncoder())
    agent = watched(backend)
    result = run_configured_episode(env, backend, EpisodeSpec(SCENE, TARGET, f"{SCENE}/{TARGET}"), agent=agent)
    assert result.steps and agent.reached, "the episode made decisions"
    for paths in agent.reached:
        if ranker == "oracle":
            # during the episode the truth is reachable, and only through the oracle the runner put in the slot
            assert paths and all(p.startswith("agent.ranker.oracle.truth") for p in paths), paths
        else:
            assert paths == []
    # after the episode nothing the agent holds (perception, config, graph, ranker) reaches the truth
    assert references(agent, EVALUATOR_SIDE) == []
    assert references(backend, EVALUATOR_SIDE) == []
    if ranker == "oracle":
        assert agent.ranker.oracle is None


def test_an_oracle_episode_goes_to_the_workspace_nearest_the_target(env: OfflineEnvironment) -> None:
    backend = make_backend(make_run_config("local", "oracle", setting="unconstrained"), text_encoder=TinyEncoder())
    agent = watched(backend)
    result = run_configured_episode(env, backend, EpisodeSpec(SCENE, TARGET, f"{SCENE}/{TARGET}"), agent=agent)
    targets = env.truth().target_positions(TARGET)
    assert result.ranker == "oracle" and result.steps[0]["kind"] == "workspace"
    for action in agent.decisions:
        if action.kind == "explore":
            continue
        candidates = action.ranking.candidates
        distances = [distance_to_target(c.position[0], c.position[2], targets) for c in candidates]
        assert [c.score for c in candidates] == pytest.approx([-d for d in distances])
        assert distances == sorted(distances)  # closest first
        assert action.node_id == candidates[0].node_id or candidates[0].node_id in agent.visited


# ---------------------------------------------------------------- the observed map: geodesic, over frontiers


def walled_grid() -> ReachableGrid:
    """Two 2 m x 2 m rooms side by side (x 0..2 and x 2.5..4.5), a wall between them with one opening at
    z = 2.0 (the corridor cells x 2.25, z 2.0): a target just behind the wall is near in a straight line, far
    on foot."""
    points = [(0.25 * i, 0.25 * j) for i in range(9) for j in range(9)]
    points += [(2.5 + 0.25 * i, 0.25 * j) for i in range(9) for j in range(9)]
    points += [(2.25, 2.0)]
    return ReachableGrid(np.array(points), 0.25)


def test_on_the_observed_map_the_oracle_ranks_workspaces_and_frontiers_by_geodesic_distance() -> None:
    grid = walled_grid()
    truth = truth_with(("Bread", 3.75, 0.0))  # in the right room, 1.75 m from the wall, far from the opening
    oracle = OracleRanker(truth, "Bread", grid, success_distance=1.2)
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "shelf", (1.9, 1.0, 0.1))  # 1.85 m from the bread in a straight line, behind the wall
    add_workspace(graph, "ws_1", "table", (4.0, 0.7, 2.0))  # 2.02 m straight, on the bread's side of the wall
    frontier = np.zeros(len(grid.points), dtype=bool)
    wall_side = grid.cells.index((8, 0))  # (2.0, 0.0): 1.75 m from the bread straight, over 4 m on foot
    door_side = grid.cells.index((8, 8))  # (2.0, 2.0): 2.66 m straight, at the opening
    frontier[[wall_side, door_side]] = True
    slot = OracleSlot()
    slot.oracle = oracle
    slot.set_exploration(grid, [(0.0, 0.0)], None, frontier)
    ranking = slot.rank("bread", graph, set())
    order = [c.node_id for c in ranking.candidates]
    # nearest on foot first: the table (the bread's room), the opening, then the two behind the wall (in a straight
    # line the order would be nearly the reverse: frontier_8_0, ws_0, ws_1, frontier_8_8)
    assert order == ["ws_1", "frontier_8_8", "frontier_8_0", "ws_0"], [(c.node_id, c.score) for c in ranking.candidates]
    # each score is minus the walk to a point within 1.2 m of the bread plus the straight rest: never shorter than
    # the straight line, never longer than the walk to the bread's own nearest cell
    geodesic = grid.geodesic_distances(grid.nearest(3.75, 0.0))
    for candidate in ranking.candidates:
        x, z = candidate.position[0], candidate.position[2]
        assert -candidate.score >= math.hypot(x - 3.75, z) - 1e-9
        nearest = int(np.argmin(np.hypot(grid.points[:, 0] - x, grid.points[:, 1] - z)))
        step = math.hypot(x - grid.points[nearest, 0], z - grid.points[nearest, 1])
        assert -candidate.score <= step + geodesic[nearest] + 1e-9
    assert -ranking.candidates[0].score == pytest.approx(1.0 + math.hypot(0.25, 1.0))  # (4, 2) -> (4, 1), then straight
    assert -ranking.candidates[2].score > 4.0  # around the wall, not through it
    # visited frontiers and workspaces leave; a frontier off the true grid ranks after everything
    assert [c.node_id for c in slot.rank("bread", graph, {"ws_1", "frontier_8_8"}).candidates] == ["frontier_8_0", "ws_0"]
    agent_grid = ReachableGrid(np.vstack([grid.points, [[2.25, 0.0]]]), 0.25)  # the agent believes the wall is floor
    off = np.zeros(len(agent_grid.points), dtype=bool)
    off[agent_grid.cells.index((9, 0))] = True
    slot.set_exploration(agent_grid, [(0.0, 0.0)], None, off)
    assert [c.node_id for c in slot.rank("bread", graph, set()).candidates][-1] == "frontier_9_0"
    # a given map has no frontiers: the room set's definition, workspaces only, by straight line
    slot.set_exploration(grid, [(0.0, 0.0)], None, None)
    given = OracleRanker(truth, "Bread")
    slot.oracle = given
    assert [c.node_id for c in slot.rank("bread", graph, set()).candidates] == ["ws_0", "ws_1"]


def test_an_observed_map_oracle_episode_ranks_every_candidate_by_the_true_geodesic(env: OfflineEnvironment) -> None:
    backend = make_backend(make_run_config("local", "oracle", setting="constrained", map="observed"),
                           text_encoder=TinyEncoder())
    agent = watched(backend)
    result = run_configured_episode(env, backend, EpisodeSpec(SCENE, TARGET, f"{SCENE}/{TARGET}"), agent=agent)
    reference = OracleRanker(env.truth(), TARGET, env.grid)
    kinds = set()
    for action in agent.decisions:
        if action.kind == "explore":
            continue
        candidates = action.ranking.candidates
        kinds |= {c.node_id.split("_")[0] for c in candidates}
        scores = [c.score for c in candidates]
        assert scores == sorted(scores, reverse=True)  # closest on foot first
        for c in candidates:
            rule = reference.frontier_distance if c.node_id.startswith("frontier_") else reference.distance
            assert -c.score == pytest.approx(rule(c.position[0], c.position[2]))
    assert {"ws", "frontier"} <= kinds, kinds  # frontiers and workspaces ranked together
    assert result.ranker == "oracle"
