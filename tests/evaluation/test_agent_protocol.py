"""The runner speaks to an agent only through the ``Agent`` Protocol (reset, act, summary): a minimal fake agent
with nothing but those three members runs a whole episode, and what the result records comes from its summary."""

from __future__ import annotations

import math

import pytest

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import AgentSummary, Candidate, NavigateTo, Observation, Ranking, Rotate
from hsgon_local.types.interfaces import Agent
from hsgon_local.types.protocol import Setting

GRAPH = {"countertop(ws_0)": ["kettle(obj_0)"]}
QUERIES = {"frames": 3, "rank_decisions": 1}


class WalkingAgent:
    """Scans three times, then walks to a point it was told about; no graph, no ranker, no timer of the agent's."""

    __slots__ = ("goal", "observations", "resets")

    def __init__(self, goal: tuple[float, float]) -> None:
        self.goal = goal
        self.observations: list[Observation] = []
        self.resets: list[tuple] = []

    def reset(self, target: str, grid: ReachableGrid, setting: Setting | None = None, seed: int = 0) -> None:
        self.resets.append((target, len(grid.points), setting.name if setting else None, seed))
        self.observations.clear()

    def act(self, observation: Observation) -> Rotate | NavigateTo:
        self.observations.append(observation)
        if len(self.observations) < 3:
            return Rotate(120.0)
        ranking = Ranking([Candidate("ws_0", "countertop", 0.5, (self.goal[0], 0.9, self.goal[1]))], ranker="walker")
        return NavigateTo(self.goal, self.goal, "workspace", "ws_0", ranking)

    def summary(self) -> AgentSummary:
        timing = {"think": {"adapter": "walker", "calls": len(self.observations), "seconds": 0.0, "frames": 3}}
        return AgentSummary("walker", dict(GRAPH), dict(QUERIES), timing)


@pytest.fixture(scope="module")
def env(ithor_scenes) -> OfflineEnvironment:
    return OfflineEnvironment(ithor_scenes)


def _near_target(env: OfflineEnvironment, scene: str, target: str) -> tuple[float, float]:
    env.reset(scene)
    x, z = env.truth().target_positions(target)[0]
    return min((tuple(p) for p in env.grid.points), key=lambda p: math.dist(p, (x, z)))  # type: ignore[return-value]


def test_a_fake_agent_with_only_reset_act_and_summary_runs_an_episode(env) -> None:
    goal = _near_target(env, "FloorPlan1", "Kettle")
    agent = WalkingAgent(goal)
    assert isinstance(agent, Agent)
    result = run_episode(env, agent, EpisodeSpec("FloorPlan1", "Kettle", seed=7), SETTINGS["unconstrained"])
    assert agent.resets == [("kettle", len(env.grid.points), "unconstrained", 7)]
    assert result.success and len(result.steps) == 1 and result.steps[0]["goal"]["id"] == "ws_0"
    assert (result.ranker, result.graph, result.queries) == ("walker", GRAPH, QUERIES)  # all from the summary
    # the agent's stages, then the runner's own spans of the environment and of the whole episode
    assert list(result.timing) == ["think", "render", "move", "episode"] and result.timing["think"]["frames"] == 3
    assert result.timing["render"]["calls"] == 3  # two rotations and the look on arrival
    assert result.seconds == result.timing["episode"]["seconds"]


def test_an_agent_answering_something_else_than_an_action_is_refused(env) -> None:
    class Confused(WalkingAgent):
        __slots__ = ()

        def act(self, observation: Observation):  # type: ignore[override]
            return "go left"

    with pytest.raises(TypeError, match="act\\(\\) must return a Rotate or a NavigateTo"):
        run_episode(env, Confused((0.0, 0.0)), EpisodeSpec("FloorPlan1", "Kettle"), SETTINGS["constrained"])


def test_the_hsgon_agent_is_an_agent_and_its_summary_is_the_episode_since_reset(env) -> None:
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.perception.pipeline import Perception
    from hsgon_local.ranking.rankers import RandomRanker

    agent = HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), RandomRanker())
    assert isinstance(agent, Agent)
    first = run_episode(env, agent, EpisodeSpec("FloorPlan1", "Kettle"), SETTINGS["constrained"])
    again = run_episode(env, agent, EpisodeSpec("FloorPlan1", "Kettle"), SETTINGS["constrained"])
    assert again.queries == first.queries and again.queries["frames"] == agent.summary().queries["frames"]
    assert first.ranker == "random" and first.graph == agent.graph.to_paper_dict()
    assert "render" not in agent.summary().timing  # the environment's spans are the runner's, not the agent's
