"""The episode runner and its metrics, checked against computations of our own from the scene:
success, steps, the 1.2 m cut, the 5-step limit, shortest paths, SPL, errors and reproducibility."""

from __future__ import annotations

import heapq
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent, PerceptionCache
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.runner import (
    MAX_STEPS,
    SETTINGS,
    SUCCESS_DISTANCE,
    EpisodeError,
    EpisodeSpec,
    run_episode,
    shortest_path_length,
    spl,
    target_positions,
)
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.rankers import NearestRanker, NonHierarchicalRanker, RandomRanker, SemanticRanker
from hsgon_local.types import Pose, Ranking
from hsgon_local.types.protocol import setting_for
from hsgon_local.world.scenes import SceneError
from hsgon_local.world.truth import SceneTruth

# (scene, target): kitchens and bedrooms, near and far targets, successes and failures
EPISODES = [
    ("FloorPlan1", "Pot"),
    ("FloorPlan5", "Pot"),
    ("FloorPlan301", "Laptop"),
    ("FloorPlan301", "CD"),
]
FAR_EPISODE = ("FloorPlan311", "Mug")  # more than 5 x 1.2 m of path from the start: constrained can't succeed


@pytest.fixture(scope="module")
def encoder():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    return MiniLMTextEncoder()


def oracle() -> Perception:
    return Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter())


# ---------------------------------------------------------------- our own computations


def my_targets(scene, target: str) -> list[tuple[float, float]]:
    return [(o.aabb_center[0], o.aabb_center[2]) for o in scene.objects if o.type == target]


def my_distance(point, targets) -> float:
    return min(math.hypot(point[0] - x, point[1] - z) for x, z in targets)


def my_cells(scene) -> set[tuple[int, int]]:
    return {(round(x / scene.grid_size), round(z / scene.grid_size)) for x, z in scene.reachable}


def my_dijkstra(scene, start_xz) -> dict[tuple[int, int], float]:
    """Metres from the start's cell to every cell: 8-connected, no corner cutting."""
    cells, g = my_cells(scene), scene.grid_size
    start = (round(start_xz[0] / g), round(start_xz[1] / g))
    assert start in cells
    dist = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[(i, j)]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                n = (i + di, j + dj)
                if (di, dj) == (0, 0) or n not in cells:
                    continue
                if di and dj and ((i + di, j) not in cells or (i, j + dj) not in cells):
                    continue
                nd = d + (math.sqrt(2.0) if di and dj else 1.0)
                if nd < dist.get(n, math.inf) - 1e-12:
                    dist[n] = nd
                    heapq.heappush(heap, (nd, n))
    return {c: v * g for c, v in dist.items()}


def my_shortest(scene, start_xz, target: str) -> float:
    g, targets = scene.grid_size, my_targets(scene, target)
    dist = my_dijkstra(scene, start_xz)
    return min(d for (i, j), d in dist.items() if my_distance((i * g, j * g), targets) <= 1.2)


def my_start(scene) -> tuple[float, float]:
    x, z = scene.agent_start.x, scene.agent_start.z
    return min(((float(px), float(pz)) for px, pz in scene.reachable), key=lambda p: math.hypot(p[0] - x, p[1] - z))


def check_trajectory_on_grid(scene, trajectory) -> float:
    """Every point reachable, every move one 8-neighbour step with no corner cut; returns its length."""
    cells, g = my_cells(scene), scene.grid_size
    length = 0.0
    for a, b in zip(trajectory, trajectory[1:], strict=False):
        ca, cb = (round(a[0] / g), round(a[1] / g)), (round(b[0] / g), round(b[1] / g))
        assert ca in cells and cb in cells
        di, dj = cb[0] - ca[0], cb[1] - ca[1]
        assert max(abs(di), abs(dj)) == 1, (a, b)
        if di and dj:
            assert (ca[0] + di, ca[1]) in cells and (ca[0], ca[1] + dj) in cells, "corner cut"
        length += math.hypot(b[0] - a[0], b[1] - a[1])
    return length


_SHARED_ENVS: dict[int, OfflineEnvironment] = {}


def shared_env(scenes) -> OfflineEnvironment:
    if id(scenes) not in _SHARED_ENVS:
        _SHARED_ENVS[id(scenes)] = OfflineEnvironment(scenes)
    return _SHARED_ENVS[id(scenes)]


def run(scenes, encoder, scene, target, setting="constrained", ranker=None, seed=0, cache=None, fresh=False, rule=None):
    """One episode with a new agent; the environment is shared per scene set (rendering is pure and
    cached by pose) unless ``fresh``; ``rule``: the constrained rule (default: the protocol's, radius)."""
    env = OfflineEnvironment(scenes) if fresh else shared_env(scenes)
    agent = HSGONAgent(oracle(), ranker or SemanticRanker(encoder), cache=cache)
    movement = setting_for(setting, rule) if rule else SETTINGS[setting]
    result = run_episode(env, agent, EpisodeSpec(scene, target, f"{scene}/{target}", seed=seed), movement)
    return result, SimpleNamespace(pose=env.pose, trajectory=list(env.trajectory))  # the env is reused


@pytest.fixture(scope="module")
def episodes(ithor_scenes, encoder):
    out = {}
    for setting in ("constrained", "unconstrained"):
        for scene, target in EPISODES:
            out[(scene, target, setting)] = run(ithor_scenes, encoder, scene, target, setting)
    return out


# ---------------------------------------------------------------- SPL and settings


def test_spl_hand_cases():
    assert spl(True, 2.0, 4.0) == pytest.approx(0.5)
    assert spl(True, 2.0, 2.0) == pytest.approx(1.0)
    assert spl(True, 3.0, 1.5) == pytest.approx(1.0)  # walked can't beat the shortest path: capped at 1
    assert spl(True, 1.25, 5.0) == pytest.approx(0.25)
    assert spl(False, 2.0, 2.0) == 0.0
    assert spl(False, 2.0, 10.0) == 0.0
    assert spl(True, 0.0, 0.0) == 1.0


def test_settings_and_protocol_constants():
    assert SETTINGS["constrained"].max_step_metres == 1.2 and SETTINGS["constrained"].depth_range == 1.2
    assert SETTINGS["unconstrained"].max_step_metres is None and SETTINGS["unconstrained"].depth_range >= 10.0
    assert MAX_STEPS == 5 and SUCCESS_DISTANCE == 1.2


# ---------------------------------------------------------------- targets and shortest paths


def test_target_positions_are_the_instances_of_the_type(ithor_scenes):
    scene = ithor_scenes["FloorPlan1"]
    truth = SceneTruth.from_scene(scene)
    np.testing.assert_allclose(target_positions(truth, "Pot"), my_targets(scene, "Pot"))
    assert len(target_positions(truth, "Mug")) == len(my_targets(scene, "Mug"))
    with pytest.raises(EpisodeError, match="did you mean 'Pot'"):
        target_positions(truth, "pot ")


def test_shortest_path_matches_our_dijkstra_over_all_scenes(ithor_scenes):
    compared = 0
    for name in ithor_scenes:
        scene = ithor_scenes[name]
        stand_in = ReachableGrid(scene.reachable, scene.grid_size)
        start = my_start(scene)
        for target in scene.types[::5]:
            targets = my_targets(scene, target)
            if my_distance(start, targets) <= 1.2:
                continue
            try:
                mine = my_shortest(scene, start, target)
            except ValueError:  # no reachable point within 1.2 m
                with pytest.raises(EpisodeError):
                    shortest_path_length(stand_in, start, np.array(targets))
                continue
            assert shortest_path_length(stand_in, start, np.array(targets)) == pytest.approx(mine, abs=1e-9)
            compared += 1
    assert compared > 80


# ---------------------------------------------------------------- end-to-end on real scenes


@pytest.mark.parametrize("setting", ["constrained", "unconstrained"])
@pytest.mark.parametrize("scene_name,target", EPISODES)
def test_episode_outcome_matches_our_computation(ithor_scenes, episodes, scene_name, target, setting):
    result, env = episodes[(scene_name, target, setting)]
    scene = ithor_scenes[scene_name]
    targets = my_targets(scene, target)
    steps = result.steps
    assert 1 <= len(steps) <= 5
    # success iff the final position is within 1.2 m of an instance; the runner stops at the first success
    final = tuple(steps[-1]["position"])
    assert final == pytest.approx(env.pose.xz, abs=1e-4)
    assert result.success == (my_distance(env.pose.xz, targets) <= 1.2)
    for step in steps[:-1]:
        assert my_distance(step["position"], targets) > 1.2 and not step["success"]
    if not result.success:
        assert len(steps) == 5
    for k, step in enumerate(steps, start=1):
        assert step["step"] == k
        assert step["distance_to_target"] == pytest.approx(my_distance(step["position"], targets), abs=1e-4)
    # the path: on the grid, its length is what was walked, and the sum of the steps
    walked = check_trajectory_on_grid(scene, env.trajectory)
    assert result.path_length == pytest.approx(walked, abs=1e-9)
    assert sum(step["walked"] for step in steps) == pytest.approx(walked, abs=1e-5)
    assert env.trajectory[0] == my_start(scene)
    # shortest path and SPL
    shortest = my_shortest(scene, my_start(scene), target)
    assert result.shortest_path == pytest.approx(shortest, abs=1e-9)
    expected_spl = shortest / max(walked, shortest) if result.success else 0.0
    assert result.spl == pytest.approx(expected_spl, abs=1e-9)
    # one 360 degree scan (12 frames) before each movement
    assert result.queries["frames"] == 12 * len(steps)
    assert result.queries["rank_decisions"] >= len(steps)
    # the record says what happened
    record = result.to_json(with_timing=False)
    assert record["num_steps"] == len(steps) and record["success"] == result.success
    assert record["scene"] == scene_name and record["target"] == target and record["setting"] == setting


def test_episodes_cover_success_and_failure(episodes):
    outcomes = {result.success for result, _ in episodes.values()}
    assert outcomes == {True, False}


def test_the_radius_rule_ends_every_movement_within_12m_straight_line_of_where_it_began(ithor_scenes, encoder):
    env = OfflineEnvironment(ithor_scenes)
    longer = 0
    for scene, target in [*EPISODES, FAR_EPISODE]:
        agent = HSGONAgent(oracle(), SemanticRanker(encoder))
        spec = EpisodeSpec(scene, target, f"{scene}/{target}")
        result = run_episode(env, agent, spec, setting_for("constrained", "radius"))
        here = env.trajectory[0]
        for step in result.steps:
            assert math.dist(here, step["position"]) <= 1.2 + 1e-6
            longer += step["walked"] > 1.2 + 1e-6  # around furniture the path is longer than the circle
            here = tuple(step["position"])
    assert longer > 0


def test_under_the_path_rule_constrained_steps_never_walk_more_than_12m(episodes, ithor_scenes, encoder):
    cut_steps = 0
    for scene, target in EPISODES:
        result, _ = run(ithor_scenes, encoder, scene, target, "constrained", rule="path")
        for step in result.steps:
            assert step["walked"] <= 1.2 + 1e-9
            if step["cut"]:
                cut_steps += 1
                assert step["walked"] >= 1.2 - math.sqrt(2) * 0.25 - 1e-9  # stops on the last grid point within 1.2 m
    assert cut_steps > 0
    unconstrained = [s["walked"] for (_, _, st), (r, _) in episodes.items() if st == "unconstrained" for s in r.steps]
    assert max(unconstrained) > 1.2 and not any(
        s["cut"] for (_, _, st), (r, _) in episodes.items() if st == "unconstrained" for s in r.steps
    )


def test_visited_workspaces_are_never_chosen_again(episodes):
    for (_, _, setting), (result, _) in episodes.items():
        if setting != "unconstrained":  # no cut: every workspace move arrives
            continue
        goals = [s["goal"]["id"] for s in result.steps if s["kind"] == "workspace"]
        assert len(goals) == len(set(goals))


def test_far_target_stops_at_exactly_five_steps(ithor_scenes, encoder):
    scene_name, target = FAR_EPISODE
    scene = ithor_scenes[scene_name]
    assert my_shortest(scene, my_start(scene), target) > 5 * 1.2  # can't be reached in 5 cut steps
    for ranker, rule in ((RandomRanker(), "path"), (SemanticRanker(encoder), "path"), (SemanticRanker(encoder), None)):
        result, env = run(ithor_scenes, encoder, scene_name, target, "constrained", ranker=ranker, rule=rule)
        assert not result.success and result.spl == 0.0
        assert len(result.steps) == 5
        if rule == "path":  # the radius rule (the default) bounds the straight line, not the path: its own test
            assert all(step["walked"] <= 1.2 + 1e-9 for step in result.steps)
            assert result.path_length <= 5 * 1.2 + 1e-9


class NeverHelps:
    """A ranker with nothing to offer: every step is an exploration move."""

    name = "never"

    def rank(self, target, graph, visited) -> Ranking:
        return Ranking([], self.name)


def test_step_limit_with_a_ranker_that_never_helps(ithor_scenes):
    env = shared_env(ithor_scenes)
    agent = HSGONAgent(oracle(), NeverHelps())
    result = run_episode(env, agent, EpisodeSpec(*FAR_EPISODE), SETTINGS["constrained"])
    assert len(result.steps) == 5 and not result.success
    assert [s["kind"] for s in result.steps] == ["explore"] * 5
    assert all(s["goal"] == {"id": None, "name": "explore", "score": None} for s in result.steps)
    shorter = run_episode(env, HSGONAgent(oracle(), NeverHelps()), EpisodeSpec(*FAR_EPISODE), SETTINGS["constrained"],
                          max_steps=2)
    assert len(shorter.steps) == 2


def test_nonhierarchical_and_nearest_rankers_run_real_episodes(ithor_scenes, encoder):
    for ranker, kind in ((NonHierarchicalRanker(encoder), "object"), (NearestRanker(), "workspace")):
        result, env = run(ithor_scenes, encoder, "FloorPlan5", "Pot", "constrained", ranker=ranker)
        assert result.ranker == ranker.name
        assert {s["kind"] for s in result.steps} <= {kind, "explore"}
        assert result.success == (my_distance(env.pose.xz, my_targets(ithor_scenes["FloorPlan5"], "Pot")) <= 1.2)


def test_graph_in_result_has_no_simulator_ids(episodes, ithor_scenes):
    for (scene_name, _, _), (result, _) in episodes.items():
        text = json.dumps(result.to_json())
        for obj in ithor_scenes[scene_name].objects:
            assert obj.id not in text


# ---------------------------------------------------------------- errors


def test_unknown_scene(ithor_scenes, encoder):
    with pytest.raises(SceneError, match="FloorPlan999"):
        run(ithor_scenes, encoder, "FloorPlan999", "Pot")


def test_unknown_target(ithor_scenes, encoder):
    with pytest.raises(EpisodeError, match="Unicorn") as info:
        run(ithor_scenes, encoder, "FloorPlan1", "Unicorn")
    assert "FloorPlan1" in str(info.value)


def test_target_absent_from_scene(ithor_scenes, encoder):
    with pytest.raises(EpisodeError, match="'Bed' is not in scene FloorPlan1"):
        run(ithor_scenes, encoder, "FloorPlan1", "Bed")


def test_target_with_wrong_case_gets_a_hint(ithor_scenes, encoder):
    with pytest.raises(EpisodeError, match="did you mean 'SoapBottle'"):
        run(ithor_scenes, encoder, "FloorPlan1", "soapbottle")


def test_start_already_at_the_target(ithor_scenes, encoder):
    scene = ithor_scenes["FloorPlan1"]
    assert my_distance(my_start(scene), my_targets(scene, "Bread")) <= 1.2
    with pytest.raises(EpisodeError, match="already within"):
        run(ithor_scenes, encoder, "FloorPlan1", "Bread")


def test_explicit_start_pose_is_used(ithor_scenes, encoder):
    scene = ithor_scenes["FloorPlan1"]
    x, z = max(map(tuple, scene.reachable), key=lambda p: my_distance(p, my_targets(scene, "Bread")))
    env = shared_env(ithor_scenes)
    spec = EpisodeSpec("FloorPlan1", "Bread", start=Pose(float(x), scene.agent_start.y, float(z), 90.0))
    result = run_episode(env, HSGONAgent(oracle(), SemanticRanker(encoder)), spec, SETTINGS["constrained"])
    assert env.trajectory[0] == (x, z)
    assert result.shortest_path == pytest.approx(my_shortest(scene, (x, z), "Bread"))


# ---------------------------------------------------------------- reproducibility


def _json(result) -> str:
    return json.dumps(result.to_json(with_timing=False), sort_keys=True)


@pytest.mark.parametrize("ranker_name", ["semantic", "random"])
def test_same_seed_same_result_json_with_and_without_cache(ithor_scenes, encoder, ranker_name):
    def ranker():
        return SemanticRanker(encoder) if ranker_name == "semantic" else RandomRanker()

    spec = ("FloorPlan301", "CD")
    plain_a, _ = run(ithor_scenes, encoder, *spec, ranker=ranker(), seed=11, fresh=True)
    plain_b, _ = run(ithor_scenes, encoder, *spec, ranker=ranker(), seed=11, fresh=True)
    cache = PerceptionCache()
    cached_a, _ = run(ithor_scenes, encoder, *spec, ranker=ranker(), seed=11, cache=cache)
    cached_b, _ = run(ithor_scenes, encoder, *spec, ranker=ranker(), seed=11, cache=cache)
    assert cache.scan_hits > 0  # the second run restores the first one's scans
    assert _json(plain_a) == _json(plain_b) == _json(cached_a) == _json(cached_b)


def test_random_ranker_seed_comes_from_the_episode(ithor_scenes, encoder):
    by_seed = {}
    for seed in range(3):
        result, _ = run(ithor_scenes, encoder, "FloorPlan5", "Pot", "constrained", ranker=RandomRanker(), seed=seed)
        by_seed[seed] = [s["goal"]["id"] for s in result.steps]
    again, _ = run(ithor_scenes, encoder, "FloorPlan5", "Pot", "constrained", ranker=RandomRanker(99), seed=2)
    assert [s["goal"]["id"] for s in again.steps] == by_seed[2]  # the constructor's seed is overridden per episode
    assert len({tuple(v) for v in by_seed.values()}) > 1


def test_the_setting_reaches_the_agent_through_reset(ithor_scenes, encoder):
    env = shared_env(ithor_scenes)
    agent = HSGONAgent(oracle(), RandomRanker(), AgentConfig())
    config_before = agent.config
    run_episode(env, agent, EpisodeSpec("FloorPlan5", "Pot"), SETTINGS["constrained"])
    assert agent.depth_range == 1.2
    run_episode(env, agent, EpisodeSpec("FloorPlan5", "Pot"), SETTINGS["unconstrained"])
    assert agent.depth_range == SETTINGS["unconstrained"].depth_range
    assert agent.config is config_before  # the runner never writes the agent's config


def test_timing_is_per_episode(ithor_scenes, encoder):
    env = shared_env(ithor_scenes)
    agent = HSGONAgent(oracle(), SemanticRanker(encoder))
    first = run_episode(env, agent, EpisodeSpec("FloorPlan5", "Pot"), SETTINGS["constrained"])
    second = run_episode(env, agent, EpisodeSpec("FloorPlan5", "Pot"), SETTINGS["constrained"])
    assert first.queries == second.queries
    assert second.timing["detect"]["frames"] == 12 * len(second.steps)
    assert second.seconds > 0 and "seconds" in second.to_json() and "seconds" not in second.to_json(with_timing=False)


def test_close_environment_closes_only_what_declares_close() -> None:
    from hsgon_local.evaluation.runs import close_environment
    from hsgon_local.types.interfaces import Closable

    class LiveWorld:
        closed = 0

        def close(self) -> None:
            self.closed += 1

    class BoxWorld:  # holds nothing: no close, nothing to call
        pass

    live, box = LiveWorld(), BoxWorld()
    assert isinstance(live, Closable) and not isinstance(box, Closable)
    close_environment(live)  # type: ignore[arg-type]
    close_environment(box)  # type: ignore[arg-type]
    assert live.closed == 1
