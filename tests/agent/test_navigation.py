"""The HSG-ON agent: the scan/act protocol, decisions, exploration, the depth range, the
perception cache, and that the agent itself never reads the ground-truth channel."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence

import numpy as np
import pytest
from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent, PerceptionCache
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.graph.nodes import WorkspaceNode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.rankers import NearestRanker, RandomRanker, SemanticRanker
from hsgon_local.types import Candidate, Detection, Intrinsics, NavigateTo, Observation, Pose, Ranking, Rotate, Segment
from hsgon_local.types.geometry import project_points
from hsgon_local.types.protocol import Setting
from hsgon_local.world.scenes import load_scenes


@pytest.fixture(scope="module")
def encoder():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    return MiniLMTextEncoder()


@pytest.fixture(scope="module")
def demo():
    return load_scenes(None)


def oracle() -> Perception:
    return Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter())


class Blind:
    """Perception that sees nothing (and never touches the ground truth)."""

    name = "blind"

    def detect(self, observation: Observation) -> list[Detection]:
        return []

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        return {}

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]:
        return []


def blind() -> Perception:
    b = Blind()
    return Perception(b, b, b)


class ScriptedRanker:
    """Returns the given candidates (skipping visited ones), records what it was told."""

    name = "scripted"

    def __init__(self, candidates: list[Candidate]) -> None:
        self.candidates, self.calls, self.seeds, self.poses = candidates, 0, [], []

    def rank(self, target, graph, visited) -> Ranking:
        self.calls += 1
        return Ranking([c for c in self.candidates if c.node_id not in visited], self.name)

    def reset(self, seed: int) -> None:
        self.seeds.append(seed)


def square_grid(n: int = 5, size: float = 0.25) -> ReachableGrid:
    return ReachableGrid(np.array([(i * size, j * size) for i in range(n) for j in range(n)]), size)


def frame(pose: Pose) -> Observation:
    return Observation(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), pose, Intrinsics(8, 8, 90.0))


# ---------------------------------------------------------------- config and protocol


def test_agent_config_validation_and_scan_views():
    assert AgentConfig().scan_step_deg == 30.0 and AgentConfig().scan_views == 12
    assert AgentConfig(scan_step_deg=90.0).scan_views == 4
    for bad in (0.0, -30.0, 7.0, 25.0):
        with pytest.raises(ValueError):
            AgentConfig(scan_step_deg=bad)


def test_reset_rejects_an_empty_target_and_seeds_the_ranker():
    ranker = ScriptedRanker([])
    agent = HSGONAgent(blind(), ranker)
    with pytest.raises(ValueError):
        agent.reset("  ", square_grid())
    agent.reset("bread", square_grid(), seed=17)
    assert ranker.seeds == [17]


def test_scan_is_eleven_rotations_then_a_decision():
    agent = HSGONAgent(blind(), ScriptedRanker([]))
    agent.reset("bread", square_grid())
    pose = Pose(0.0, 0.9, 0.0, 0.0, 30.0)
    actions = []
    for k in range(12):
        actions.append(agent.act(frame(pose.with_yaw(30.0 * k))))
    assert actions[:11] == [Rotate(30.0)] * 11
    assert isinstance(actions[11], NavigateTo) and actions[11].kind == "explore"
    # after a movement the next act() starts a fresh scan
    assert agent.act(frame(Pose(1.0, 0.9, 1.0, 0.0, 30.0))) == Rotate(30.0)


def test_scan_step_90_gives_three_rotations():
    agent = HSGONAgent(blind(), ScriptedRanker([]), AgentConfig(scan_step_deg=90.0))
    agent.reset("bread", square_grid())
    actions = [agent.act(frame(Pose(0.0, 0.9, 0.0, 90.0 * k))) for k in range(4)]
    assert actions[:3] == [Rotate(90.0)] * 3 and isinstance(actions[3], NavigateTo)


def test_explore_goes_to_the_grid_point_farthest_from_every_scan_position():
    grid = square_grid(5)  # 0 .. 1 m square
    agent = HSGONAgent(blind(), ScriptedRanker([]), AgentConfig(scan_step_deg=180.0))
    agent.reset("bread", grid)
    agent.act(frame(Pose(0.0, 0.9, 0.0)))
    first = agent.act(frame(Pose(0.0, 0.9, 0.0, 180.0)))
    assert first.kind == "explore" and first.point == (1.0, 1.0) and first.node_id is None
    agent.act(frame(Pose(1.0, 0.9, 1.0)))
    second = agent.act(frame(Pose(1.0, 0.9, 1.0, 180.0)))
    # farthest from both (0, 0) and (1, 1): the corners (0, 1) and (1, 0); the first in grid order wins
    assert second.point in {(0.0, 1.0), (1.0, 0.0)}
    scans = np.array([(0.0, 0.0), (1.0, 1.0)])
    gaps = np.min(np.linalg.norm(grid.points[:, None] - scans[None], axis=2), axis=1)
    assert math.isclose(min(math.dist(second.point, s) for s in scans), gaps.max())


def test_decision_goes_to_the_best_candidates_approach_point_and_marks_arrival():
    grid = square_grid(5)
    candidates = [Candidate("ws_3", "countertop", 2.0, (0.95, 0.9, 0.55)), Candidate("ws_1", "sink", 1.0, (0.0, 0.9, 1.0))]
    ranker = ScriptedRanker(candidates)
    agent = HSGONAgent(blind(), ranker, AgentConfig(scan_step_deg=360.0))
    agent.reset("bread", grid)
    action = agent.act(frame(Pose(0.0, 0.9, 0.0)))
    assert action.kind == "workspace" and action.node_id == "ws_3"
    assert action.point == (1.0, 0.5)  # the reachable grid point nearest the workspace
    assert action.look_at == (0.95, 0.55)
    assert action.ranking.best.node_id == "ws_3"
    # arriving marks it visited; the next decision goes to the runner-up
    nxt = agent.act(frame(Pose(1.0, 0.9, 0.5)))
    assert "ws_3" in agent.visited and nxt.node_id == "ws_1"
    # not arriving (a cut step) does not mark the goal visited
    agent.act(frame(Pose(0.5, 0.9, 0.5)))
    assert "ws_1" not in agent.visited


def test_a_candidate_under_the_agent_is_visited_without_a_move():
    grid = square_grid(5)
    ranker = ScriptedRanker([Candidate("ws_0", "countertop", 2.0, (0.05, 0.9, 0.0)),
                             Candidate("ws_1", "sink", 1.0, (1.0, 0.9, 1.0))])
    agent = HSGONAgent(blind(), ranker, AgentConfig(scan_step_deg=360.0))
    agent.reset("bread", grid)
    action = agent.act(frame(Pose(0.0, 0.9, 0.0)))
    assert action.node_id == "ws_1" and agent.visited == {"ws_0"} and ranker.calls == 1  # one ranking, walked through once


def test_object_candidates_give_object_moves():
    ranker = ScriptedRanker([Candidate("obj_4", "toaster", 1.0, (1.0, 0.9, 1.0))])
    agent = HSGONAgent(blind(), ranker, AgentConfig(scan_step_deg=360.0))
    agent.reset("bread", square_grid())
    assert agent.act(frame(Pose(0.0, 0.9, 0.0))).kind == "object"


def test_nearest_ranker_is_told_the_agent_pose():
    ranker = NearestRanker()
    agent = HSGONAgent(blind(), ranker, AgentConfig(scan_step_deg=360.0))
    agent.reset("bread", square_grid())
    agent.graph.workspaces["ws_0"] = WorkspaceNode("ws_0", "countertop", (0, 0, 1, 1), np.array([[0.0, 0.9, 1.0]]))
    agent.graph.workspaces["ws_1"] = WorkspaceNode("ws_1", "sink", (0, 0, 1, 1), np.array([[1.0, 0.9, 1.0]]))
    assert agent.act(frame(Pose(1.0, 0.9, 0.0))).node_id == "ws_1"
    assert ranker._pose == Pose(1.0, 0.9, 0.0)


class IgnoresVisited:
    """A misbehaving ranker that always proposes the same workspace, visited or not (guarded against hanging)."""

    name = "stubborn"

    def __init__(self) -> None:
        self.calls = 0

    def rank(self, target, graph, visited) -> Ranking:
        self.calls += 1
        if self.calls > 50:
            raise RuntimeError("HSGONAgent.decide keeps asking: it would loop forever")
        return Ranking([Candidate("ws_0", "countertop", 1.0, (0.0, 0.9, 0.05))], self.name)


def test_decide_terminates_when_the_ranker_ignores_visited():
    agent = HSGONAgent(blind(), IgnoresVisited(), AgentConfig(scan_step_deg=360.0))
    agent.reset("bread", square_grid())
    action = agent.act(frame(Pose(0.0, 0.9, 0.0)))
    assert isinstance(action, NavigateTo) and action.node_id != "ws_0"


# ---------------------------------------------------------------- perception into the graph


def test_depth_range_limits_what_is_perceived(ithor_scenes):
    env = OfflineEnvironment(ithor_scenes)
    start = ithor_scenes["FloorPlan1"].agent_start
    counts = {1.2: 0, 10.0: 0}
    for yaw in (0.0, 90.0, 180.0, 270.0):
        obs = env.reset("FloorPlan1", Pose(start.x, start.y, start.z, yaw, 30.0))
        for depth_range in counts:
            agent = HSGONAgent(oracle(), RandomRanker(), AgentConfig())
            agent.reset("pot", env.grid, setting=Setting("test", None, depth_range))
            agent.integrate(obs)
            nodes = [*agent.graph.objects.values(), *agent.graph.workspaces.values()]
            counts[depth_range] += sum(len(node.points) for node in nodes)
            for node in nodes:
                _, forward = project_points(node.points, obs.pose, obs.intrinsics)
                assert forward.max() <= depth_range + 1e-6
    assert 0 < counts[1.2] < counts[10.0]


def test_integrate_records_timing_and_scan_positions(ithor_scenes):
    env = OfflineEnvironment(ithor_scenes)
    obs = env.reset("FloorPlan1")
    agent = HSGONAgent(oracle(), RandomRanker())
    agent.reset("pot", env.grid)
    agent.integrate(obs)
    agent.integrate(env.rotate(30.0))
    assert agent.scan_positions == [env.pose.xz]
    totals = agent.timer.totals()
    assert totals["detect"].counters["frames"] == 2 and totals["detect"].adapter == "oracle"
    assert {"detect", "lvlm", "segment", "graph"} <= set(totals)


# ---------------------------------------------------------------- the agent never reads ground truth


class ForbiddenTruth:
    """Stands in for the ground-truth channel: any use of it fails the test."""

    def __getattribute__(self, name):
        raise AssertionError(f"the agent read observation.ground_truth.{name}")

    def __bool__(self):
        raise AssertionError("the agent tested observation.ground_truth")

    def __iter__(self):
        raise AssertionError("the agent iterated observation.ground_truth")

    def __len__(self):
        raise AssertionError("the agent took len(observation.ground_truth)")


SENTINEL = ForbiddenTruth()


class NoTruthEnvironment:
    """The offline environment with the ground-truth channel replaced by a sentinel."""

    def __init__(self, inner: OfflineEnvironment) -> None:
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    @staticmethod
    def _strip(observation: Observation) -> Observation:
        return dataclasses.replace(observation, ground_truth=SENTINEL)

    def reset(self, scene, pose=None):
        return self._strip(self.inner.reset(scene, pose))

    def observe(self):
        return self._strip(self.inner.observe())

    def rotate(self, degrees):
        return self._strip(self.inner.rotate(degrees))

    def look_at(self, x, z):
        return self._strip(self.inner.look_at(x, z))


class SideChannel:
    """An oracle adapter that gets the truth from the environment directly, not from the observation."""

    def __init__(self, adapter, inner: OfflineEnvironment) -> None:
        self.adapter, self.inner, self.name, self.frames = adapter, inner, adapter.name, 0

    def _real(self, observation: Observation) -> Observation:
        assert observation.ground_truth is SENTINEL
        assert observation.pose == self.inner.pose
        self.frames += 1
        return dataclasses.replace(observation, ground_truth=self.inner.observe().ground_truth)

    def detect(self, observation):
        return self.adapter.detect(self._real(observation))

    def infer(self, observation, detections):
        return self.adapter.infer(self._real(observation), detections)

    def segment(self, observation, names):
        return self.adapter.segment(self._real(observation), names)


def _result_json(result) -> str:
    return json.dumps(result.to_json(with_timing=False), sort_keys=True)


@pytest.mark.parametrize("scene,target", [("FloorPlan1", "Pot"), ("FloorPlan301", "Laptop")])
def test_agent_runs_without_reading_ground_truth(ithor_scenes, encoder, scene, target):
    inner = OfflineEnvironment(ithor_scenes)
    env = NoTruthEnvironment(inner)
    detector = SideChannel(OracleDetector(), inner)
    perception = Perception(detector, SideChannel(OracleWorkspaceLVLM(), inner), SideChannel(OracleSegmenter(), inner))
    agent = HSGONAgent(perception, SemanticRanker(encoder))
    spec = EpisodeSpec(scene, target)
    shielded = run_episode(env, agent, spec, SETTINGS["unconstrained"])
    assert detector.frames == 12 * len(shielded.steps) > 0
    # and the outcome is exactly that of the plain run, where the agent could have read the truth
    plain = run_episode(OfflineEnvironment(ithor_scenes), HSGONAgent(oracle(), SemanticRanker(encoder)), spec,
                        SETTINGS["unconstrained"])
    assert _result_json(shielded) == _result_json(plain)


class DepthOnlyPerception:
    """A fake model that needs no ground truth: a 'cup' in the image centre on a 'countertop' below it."""

    name = "depth-only"

    def detect(self, observation):
        h, w = observation.depth.shape
        return [Detection("cup", (w // 2 - 5, h // 2 - 5, w // 2 + 5, h // 2 + 5))]

    def infer(self, observation, detections):
        return {i: "countertop" for i in range(len(detections))}

    def segment(self, observation, names):
        h, w = observation.depth.shape
        mask = np.zeros((h, w), dtype=bool)
        mask[h // 2 - 8 :, :] = True
        return [Segment("countertop", (0, h // 2 - 8, w, h), mask)]


def test_agent_runs_with_models_that_need_no_ground_truth(demo, encoder):
    env = NoTruthEnvironment(OfflineEnvironment(demo))
    fake = DepthOnlyPerception()
    agent = HSGONAgent(Perception(fake, fake, fake), SemanticRanker(encoder))
    result = run_episode(env, agent, EpisodeSpec("DemoKitchen", "Bread"), SETTINGS["constrained"])
    assert 1 <= len(result.steps) <= 5
    assert result.graph and all(key.startswith("countertop(ws_") for key in result.graph)


# ---------------------------------------------------------------- the perception cache


def test_perception_cache_changes_nothing_but_counts_hits(ithor_scenes, encoder):
    spec = EpisodeSpec("FloorPlan1", "Kettle", seed=3)
    cache = PerceptionCache(share_scans=False)  # frames only: whole scans are the next test's
    results = []
    for use_cache in (False, True, True):
        agent = HSGONAgent(oracle(), SemanticRanker(encoder), cache=cache if use_cache else None)
        results.append(run_episode(OfflineEnvironment(ithor_scenes), agent, spec, SETTINGS["constrained"]))
    assert cache.hits > 0 and len(cache.frames) > 0
    assert _result_json(results[0]) == _result_json(results[1]) == _result_json(results[2])
    assert results[2].timing["detect"]["cache_replays"] == results[2].queries["frames"]


def test_scan_sharing_changes_no_result_and_restores_scans(ithor_scenes):
    """Rankers that part ways after the first scan, two targets from one start, both settings: with one cache
    (scans shared), with scans not shared and without any cache, the same result JSON, and the later jobs restore
    the earlier jobs' scans instead of merging the frames again."""
    episodes = [(EpisodeSpec("FloorPlan1", target, seed=3), setting, ranker)
                for target in ("Kettle", "Lettuce") for setting in ("constrained", "unconstrained")
                for ranker in (NearestRanker, RandomRanker)]
    runs = {}
    for mode in ("shared", "frames only", "none"):
        cache = None if mode == "none" else PerceptionCache(share_scans=mode == "shared")
        env = OfflineEnvironment(ithor_scenes)
        results = []
        for spec, setting, ranker in episodes:
            agent = HSGONAgent(oracle(), ranker(), cache=cache)
            results.append(run_episode(env, agent, spec, SETTINGS[setting]))
        runs[mode] = ([_result_json(r) for r in results], cache, results)
    assert runs["shared"][0] == runs["frames only"][0] == runs["none"][0]
    shared, frames_only = runs["shared"][1], runs["frames only"][1]
    assert shared.scan_hits >= len(episodes) - 2 and frames_only.scan_hits == 0 and not frames_only.scans
    merges = [sum(r.timing["graph"]["calls"] for r in runs[mode][2]) for mode in ("shared", "frames only")]
    assert merges[0] < merges[1]  # frames that were not merged again
    for shared_result, plain in zip(runs["shared"][2], runs["none"][2], strict=True):
        assert shared_result.queries == plain.queries  # the frames put off still count as perceived


def test_the_graph_is_current_in_the_middle_of_a_shared_scan(ithor_scenes):
    """A frame run another agent integrated is put off, but reading the graph (or the observed floor) first
    integrates what was put off."""
    env = OfflineEnvironment(ithor_scenes)
    cache = PerceptionCache()
    graphs, observed = [], []
    for shared in (cache, cache, None):
        obs = env.reset("FloorPlan1")
        agent = HSGONAgent(oracle(), RandomRanker(), cache=shared)
        agent.reset("kettle", env.grid, SETTINGS["constrained"])
        for _ in range(5):
            agent.integrate(obs)
            obs = env.rotate(30.0)
        observed.append(agent.observed())
        graphs.append(agent.graph.dumps())
    assert graphs[0] == graphs[1] == graphs[2] and len(json.loads(graphs[0])["objects"]) > 0
    np.testing.assert_array_equal(observed[0], observed[1])
    np.testing.assert_array_equal(observed[1], observed[2])


def test_a_scan_state_copy_is_independent(ithor_scenes):
    """What a stored scan holds doesn't change when the agent that stored it (or one restoring it) merges on."""
    env = OfflineEnvironment(ithor_scenes)
    cache = PerceptionCache()
    spec = EpisodeSpec("FloorPlan1", "Kettle", seed=3)
    run_episode(env, HSGONAgent(oracle(), RandomRanker(), cache=cache), spec, SETTINGS["constrained"])
    before = {chain: state.fields["_graph"].dumps() for chain, state in cache.scans.items()}
    run_episode(env, HSGONAgent(oracle(), NearestRanker(), cache=cache), spec, SETTINGS["constrained"])
    assert cache.scan_hits > 0
    assert all(cache.scans[chain].fields["_graph"].dumps() == dumped for chain, dumped in before.items())


def test_perception_cache_shared_across_scenes(ithor_scenes):
    env = OfflineEnvironment(ithor_scenes)
    # a pose reachable in both kitchens
    kitchens = [set(map(tuple, ithor_scenes[name].reachable)) for name in ("FloorPlan1", "FloorPlan2")]
    common = sorted(kitchens[0] & kitchens[1])
    x, z = common[0]
    pose = Pose(x, 0.9, z, 0.0, 30.0)
    cache = PerceptionCache()
    graphs = {}
    for name, shared in (("FloorPlan1", cache), ("FloorPlan2", cache), ("FloorPlan2", None)):
        obs = env.reset(name, pose)
        agent = HSGONAgent(oracle(), RandomRanker(), cache=shared)
        agent.reset("pot", env.grid)
        for _ in range(4):
            agent.integrate(obs)
            obs = env.rotate(90.0)
        graphs[(name, shared is not None)] = agent.graph.to_paper_dict()
    assert graphs[("FloorPlan1", True)] != graphs[("FloorPlan2", False)]  # the two rooms do look different
    assert graphs[("FloorPlan2", True)] == graphs[("FloorPlan2", False)]


def test_graph_is_fresh_per_reset():
    agent = HSGONAgent(blind(), ScriptedRanker([]))
    agent.reset("bread", square_grid())
    first = agent.graph
    agent.visited.add("ws_0")
    agent.reset("bread", square_grid())
    assert agent.graph is not first and isinstance(agent.graph, HierarchicalSceneGraph) and agent.visited == set()
