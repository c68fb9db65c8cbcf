"""``map = "observed"`` (issue 21): the agent plans only on the free cells it has seen (plus where it stood),
explores to frontiers of its own map, carries its planned path, and learns from a refused step; nothing of the
true reachable set enters it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hsgon_local.agent.assembly import make_agent, make_backend
from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import make_run_config
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runs import run_configured_episode
from hsgon_local.mapping.occupancy import FREE, OCCUPIED, ObservedMap
from hsgon_local.types import Intrinsics, NavigateTo, Observation
from hsgon_local.world.scenes import load_scenes

ROOT = Path(__file__).resolve().parents[2]
HOUSES = ROOT / "benchmarks" / "houses_v1.json.gz"
HOUSE_EPISODES = ROOT / "benchmarks" / "episodes_houses_v1.json"


class CheckedAgent(HSGONAgent):
    """The real agent, checking every decision against its own map at the moment it is made."""

    decisions: list[NavigateTo]
    explorations: list[tuple[tuple[int, int], set[tuple[int, int]]]]
    resets: list[object]

    def reset(self, target, grid, setting=None, seed=0, **options) -> None:  # type: ignore[override]
        self.resets.append(grid)
        super().reset(target, grid, setting, seed, **options)

    def decide(self, observation: Observation) -> NavigateTo:
        space = self.map
        assert isinstance(space, ObservedMap)
        frontier = {tuple(c) for c in space.occupancy.frontier_cells().tolist()}
        action = super().decide(observation)
        size = space.grid_size
        cell = (round(action.point[0] / size), round(action.point[1] / size))
        assert action.path is not None and math.dist(action.path[0], observation.pose.xz) < 1e-9
        for x, z in (action.point, *action.path):
            assert space.occupancy.state_of((round(x / size), round(z / size))) == FREE, (action, x, z)
        if action.kind in ("explore", "frontier"):
            reach = self.navigator.reach(observation.pose.xz)
            away = [math.dist(p, observation.pose.xz) > self.config.arrive_tolerance for p in space.grid.points]
            usable = {c for c, r, a in zip(space.grid.cells, reach, away, strict=True) if c in frontier and a
                      and math.isfinite(r) and space.grid.point_of(c) not in self.navigator.blocked_goals}
            self.explorations.append((cell, usable))
        self.decisions.append(action)
        return action


def checked(backend) -> CheckedAgent:
    plain = make_agent(backend)
    agent = CheckedAgent(plain.perception, plain.ranker, plain.config)
    agent.decisions, agent.explorations, agent.resets = [], [], []
    return agent


@pytest.fixture(scope="module")
def house_env() -> OfflineEnvironment:
    return OfflineEnvironment(load_scenes(HOUSES), Intrinsics(112, 112, 90.0))


@pytest.mark.parametrize(("ranker", "setting"), [("semantic", "constrained"), ("vlfm", "unconstrained"),
                                                 ("random", "constrained")])
def test_no_goal_and_no_path_point_is_ever_outside_the_observed_map(house_env, ranker: str, setting: str) -> None:
    config = make_run_config("local", ranker, setting=setting, map="observed", scenes=str(HOUSES), max_steps=10,
                             width=112, height=112)
    backend = make_backend(config)
    agent = checked(backend)
    spec = load_episodes(HOUSE_EPISODES)[0]
    result = run_configured_episode(house_env, backend, spec, agent=agent)
    assert agent.resets == [None]  # the runner handed it no map
    assert len(agent.decisions) == len(result.steps) >= 5
    assert all("blocked" in step for step in result.steps)  # observed-map steps say whether a step was refused
    for cell, frontier in agent.explorations:
        assert cell in frontier or not frontier  # a frontier of its own map (the fallback only when none is usable)
    if ranker == "vlfm":
        ids = [a.node_id for a in agent.decisions if a.kind == "frontier"]
        assert ids and all(i.count("_") == 2 for i in ids)  # frontier_<i>_<j>: the agent's cells, not grid indices
    assert result.shortest_path > 0  # the evaluator's geodesic on the full grid


def test_a_refused_step_is_recorded_marked_occupied_and_never_the_goal_again() -> None:
    env = OfflineEnvironment(load_scenes(None), Intrinsics(112, 112, 90.0))
    config = make_run_config("local", "semantic", map="observed", width=112, height=112)
    backend = make_backend(config)
    for spec in (s for s in load_episodes(ROOT / "benchmarks" / "episodes_ithor_v1.json") if s.scene == "FloorPlan1"):
        agent = checked(backend)
        result = run_configured_episode(env, backend, spec, agent=agent)
        blocked = [i for i, step in enumerate(result.steps) if step["blocked"]]
        if blocked:
            break
    assert blocked, "FloorPlan1's seen floor reaches past the simulator's reachable points: some step is refused"
    assert len(env.refusals) == len(blocked)
    size = agent.map.grid_size
    for (_, refused), i in zip(env.refusals, blocked, strict=True):
        assert agent.map.occupancy.state_of((round(refused[0] / size), round(refused[1] / size))) == OCCUPIED
        goal = agent.decisions[i].point
        assert all(later.point != goal for later in agent.decisions[i + 1:])


def test_given_map_steps_and_agent_are_as_before() -> None:
    env = OfflineEnvironment(load_scenes(None), Intrinsics(112, 112, 90.0))
    backend = make_backend(make_run_config("local", width=112, height=112))
    agent = make_agent(backend)
    spec = next(s for s in load_episodes(ROOT / "benchmarks" / "episodes_ithor_v1.json") if s.scene == "FloorPlan1")
    result = run_configured_episode(env, backend, spec, agent=agent)
    assert all("blocked" not in step for step in result.steps) and env.refusals == []
    assert agent.map_mode == "given" and agent.grid is env.grid  # handed the whole grid, as the paper's protocol
