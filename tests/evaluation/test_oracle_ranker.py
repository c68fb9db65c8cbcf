"""The oracle ranker (the oracle reference): its order is the true distance to the target, only the runner builds it,
and no agent-side object ever holds the evaluator's truth except the oracle the runner injected."""

from __future__ import annotations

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
