"""Ai2ThorEnvironment through the real ai2thor 5.0 package: a real ``Controller`` in attach mode
(``start_unity=False``, ``WsgiServer`` on loopback) driven by our fake Unity peer (``fake_unity.py``),
which serves the real iTHOR metadata and ray-casts its own frames. No Unity anywhere."""

from __future__ import annotations

import json
import math
import socket
import sys

import numpy as np
import pytest
from fake_unity import AgentState, FakeUnity, Refusal, free_port, load_rooms, ray_cast

from hsgon_local.envs.ai2thor import Ai2ThorEnvironment, Ai2ThorError, Ai2ThorOptions, _translate_start_error
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.mapping.grid import ReachableGrid, path_length
from hsgon_local.types import GroundTruth, Intrinsics, Observation, Pose
from hsgon_local.types.errors import MissingDependencyError
from hsgon_local.types.geometry import backproject
from hsgon_local.types.interfaces import Environment, GroundTruthSource
from hsgon_local.world.truth import SceneTruth

ROOMS = ("FloorPlan1", "FloorPlan301")
SIZE = 64


@pytest.fixture(scope="module")
def rooms(ithor_path, ithor_scenes):
    return load_rooms(ithor_path, ithor_scenes, list(ROOMS))


def attach(rooms, size: int = SIZE, **peer_options) -> tuple[Ai2ThorEnvironment, FakeUnity]:
    port = free_port()
    peer = FakeUnity(rooms, port, size, size, **peer_options).start()
    options = Ai2ThorOptions(attach=True, port=port, width=size, height=size, start_timeout=30, action_timeout=30)
    return Ai2ThorEnvironment(options), peer


@pytest.fixture
def live(thor, rooms):
    env, peer = attach(rooms)
    yield env, peer
    env.close()
    peer.join(10)
    assert peer.stopped.is_set() and not peer.errors, peer.errors


def names(peer: FakeUnity) -> list[str]:
    return [a["action"] for a in peer.actions]


# ---------------------------------------------------------------- options and errors (no Unity needed)


@pytest.mark.parametrize("options,named", [
    ({"platform": "Windows95"}, "--thor-platform"),
    ({"build": "not-a-build"}, "--thor-build"),
    ({"build": "/no/such/thor.x86_64"}, "--thor-build"),
    ({"attach": True, "platform": "CloudRendering"}, "--thor-attach"),
    ({"port": 0}, "--thor-port"),
    ({"port": 70000}, "--thor-port"),
    ({"width": 0}, "--width"),
    ({"fov": 180.0}, "--fov"),
    ({"grid_size": 0.0}, "grid size"),
])
def test_bad_options_name_the_option(options, named):
    with pytest.raises(Ai2ThorError, match=named):
        Ai2ThorOptions(**options)


def test_controller_arguments_set_everything_at_initialisation():
    arguments = Ai2ThorOptions(attach=True, width=96, height=80, fov=75.0).controller_arguments()
    assert arguments["start_unity"] is False and arguments["port"] == 8200 and arguments["host"] == "127.0.0.1"
    assert (arguments["renderDepthImage"], arguments["renderInstanceSegmentation"]) == (True, True)
    assert (arguments["fieldOfView"], arguments["gridSize"], arguments["snapToGrid"]) == (75.0, 0.25, False)
    assert (arguments["width"], arguments["height"]) == (96, 80)
    commit = Ai2ThorOptions(build="f0825767cd50d69f666c7f282e54abfe58f1e917").controller_arguments()
    assert commit["commit_id"] == "f0825767cd50d69f666c7f282e54abfe58f1e917" and "start_unity" not in commit


def test_missing_ai2thor_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ai2thor.controller", None)  # import fails as if not installed
    with pytest.raises(MissingDependencyError, match=r"hsgon-local\[ai2thor\]"):
        Ai2ThorEnvironment(Ai2ThorOptions()).reset("FloorPlan1")


def test_no_build_offline_is_one_line_naming_the_way_out(thor):
    """The real ai2thor lookup of a build that does not exist (a bogus commit: safe with or without network)."""
    env = Ai2ThorEnvironment(Ai2ThorOptions(build="0" * 40, platform="CloudRendering", width=64, height=64))
    with pytest.raises(Ai2ThorError) as caught:
        env.reset("FloorPlan1")
    message = str(caught.value)
    assert "Invalid commit_id" in message and "--thor-build" in message and "--thor-attach" in message
    assert "\n" not in message


def test_no_display_or_vulkan_is_one_line():
    # the message ai2thor 5.0 composes in Controller.find_build when every build fails platform validation
    text = ("The following builds were found, but had missing dependencies. Only one valid platform is required "
            "to run AI2-THOR.\nPlatform CloudRendering failed validation with the following errors: Vulkan API driver "
            "missing.\n  CloudRendering requires libvulkan1. Please install by running: sudo apt-get -y install libvulkan1")
    error = _translate_start_error(Ai2ThorOptions(), Exception(text))
    assert isinstance(error, Ai2ThorError) and "\n" not in str(error)
    assert "Vulkan API driver missing" in str(error) and "libvulkan1" in str(error) and "DISPLAY" in str(error)
    other = RuntimeError("something else")
    assert _translate_start_error(Ai2ThorOptions(), other) is other  # unknown failures keep their traceback


def test_attach_with_nobody_connecting_times_out_naming_the_port(thor):
    port = free_port()
    env = Ai2ThorEnvironment(Ai2ThorOptions(attach=True, port=port, start_timeout=1.0))
    with pytest.raises(Ai2ThorError, match=rf"no Unity connected to 127.0.0.1:{port} .*--thor-attach"):
        env.reset("FloorPlan1")


def test_attach_to_a_busy_port_names_the_option(thor):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        env = Ai2ThorEnvironment(Ai2ThorOptions(attach=True, port=port, start_timeout=1.0))
        with pytest.raises(Ai2ThorError, match=rf"--thor-port {port}: .*in use"):
            env.reset("FloorPlan1")


# ---------------------------------------------------------------- the protocol against the peer


def test_start_sends_the_expected_actions(live, ithor_scenes):
    env, peer = live
    scene = ithor_scenes["FloorPlan1"]
    env.reset("FloorPlan1", Pose(-0.9, scene.agent_start.y, 0.1, 90.0, 30.0))
    assert isinstance(env, Environment) and isinstance(env, GroundTruthSource)
    assert names(peer) == ["GetScenesInBuild", "Reset", "Initialize", "GetReachablePositions", "TeleportFull"]
    reset, initialize, teleport = peer.actions[1], peer.actions[2], peer.actions[4]
    assert reset["sceneName"] == "FloorPlan1_physics"
    assert initialize["renderDepthImage"] is True and initialize["renderInstanceSegmentation"] is True
    assert (initialize["fieldOfView"], initialize["gridSize"], initialize["snapToGrid"]) == (90.0, 0.25, False)
    # the start snaps to the nearest grid point, as in the offline world
    x, z = env.grid.nearest(-0.9, 0.1)
    assert teleport["position"] == {"x": x, "y": scene.agent_start.y, "z": z}
    assert teleport["rotation"] == {"x": 0.0, "y": 90.0, "z": 0.0}
    assert (teleport["horizon"], teleport["standing"]) == (30.0, True)
    assert env.pose == Pose(x, scene.agent_start.y, z, 90.0, 30.0)


def test_reset_reads_the_grid_start_and_truth_from_the_simulator(live, ithor_scenes):
    env, peer = live
    for name in ROOMS:
        source = ithor_scenes[name]
        assert env.start_pose(name) == source.agent_start
        observation = env.reset(name)
        assert observation.pose == source.agent_start  # no pose: the scene's own start, no teleport
        np.testing.assert_array_equal(env.grid.points, ReachableGrid(source.reachable, source.grid_size).points)
        assert env.truth() == SceneTruth.from_scene(source)
    assert names(peer).count("Reset") == 2  # start_pose's reset is reused by the reset that follows


def test_observation_carries_the_peer_frames_and_offline_ground_truth_conventions(live, ithor_scenes):
    env, peer = live
    scene = ithor_scenes["FloorPlan1"]
    observation = env.reset("FloorPlan1", Pose(0.25, scene.agent_start.y, -0.5, 45.0, 30.0))
    assert observation.rgb.shape == (SIZE, SIZE, 3) and observation.rgb.dtype == np.uint8
    assert observation.depth.dtype == np.float32 and observation.intrinsics == Intrinsics(SIZE, SIZE, 90.0)
    rgb, depth, owner = ray_cast(peer.room, peer.agent, SIZE, SIZE, 90.0)
    np.testing.assert_array_equal(observation.rgb, rgb)  # rows, not flipped, channels in order
    np.testing.assert_array_equal(observation.depth, depth)  # metres, no rescaling
    truth = observation.ground_truth
    assert isinstance(truth, GroundTruth)
    floor = {i for i, t in enumerate(truth.object_types) if t == "Floor"}
    expected = np.where((owner >= 0) & ~np.isin(owner, list(floor)), owner, -1)
    np.testing.assert_array_equal(truth.instance_mask, expected)  # the floor is shell (-1), as offline
    offline = OfflineEnvironment(ithor_scenes).reset("FloorPlan1").ground_truth
    assert (truth.object_ids, truth.object_types, truth.parent_types) == \
        (offline.object_ids, offline.object_types, offline.parent_types)


@pytest.mark.parametrize("x,z,yaw,horizon", [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 215.0, 30.0), (0.5, -0.5, 300.0, -20.0),
                                             (-1.0, 1.0, 215.0, 30.0)])
def test_backprojected_depth_lands_on_the_object_the_mask_names(live, ithor_scenes, x, z, yaw, horizon):
    """Pose and intrinsics conventions against an independent ray caster: every masked pixel's point lies
    on (within 1 cm of) the box of the object the instance mask names."""
    env, _ = live
    scene = ithor_scenes["FloorPlan1"]
    observation = env.reset("FloorPlan1", Pose(x, scene.agent_start.y, z, yaw, horizon))
    truth = observation.ground_truth
    seen = [i for i in np.unique(truth.instance_mask) if i >= 0]
    assert len(seen) >= 3
    for i in seen:
        points = backproject(observation.depth, observation.pose, observation.intrinsics, truth.instance_mask == i)
        obj = scene.object(truth.object_ids[i])
        outside = np.maximum(obj.aabb_min - points, 0) + np.maximum(points - obj.aabb_max, 0)
        assert len(points) > 0 and float(np.abs(outside).max()) < 0.01, obj.id


def test_rotate_and_look_at_send_right_or_left_turns(live, ithor_scenes):
    env, peer = live
    scene = ithor_scenes["FloorPlan301"]
    env.reset("FloorPlan301", Pose(0.5, scene.agent_start.y, 0.5, 0.0, 30.0))
    offline = OfflineEnvironment(ithor_scenes)
    offline.reset("FloorPlan301", Pose(0.5, scene.agent_start.y, 0.5, 0.0, 30.0))
    before = len(peer.actions)
    assert env.rotate(30.0).pose.yaw == 30.0
    assert env.rotate(-90.0).pose.yaw == 300.0
    assert env.rotate(0.0).pose.yaw == 300.0  # no action for no turn
    offline.rotate(30.0), offline.rotate(-90.0)
    for x, z in [(2.0, 0.5), (0.5, -1.0), (-1.0, 1.7)]:
        assert env.look_at(x, z).pose == offline.look_at(x, z).pose
    sent = [(a["action"], a["degrees"]) for a in peer.actions[before:]]
    assert sent == [("RotateRight", 30.0), ("RotateLeft", 90.0), ("RotateRight", 150.0), ("RotateRight", 90.0),
                    ("RotateRight", 129.0)]


def test_follow_path_teleports_point_by_point_and_counts_reported_positions(live, ithor_scenes):
    env, peer = live
    scene = ithor_scenes["FloorPlan1"]
    env.reset("FloorPlan1", Pose(-1.0, scene.agent_start.y, 1.0, 270.0, 30.0))
    path = env.grid.path(env.pose.xz, (1.0, -1.5))
    before = len(peer.actions)
    walked = env.follow_path(path, max_metres=1.2)
    sent = peer.actions[before:]
    kept = [p for p in path if path_length(path[: path.index(p) + 1]) <= 1.2 + 1e-9]
    assert [(a["position"]["x"], a["position"]["z"]) for a in sent] == [tuple(p) for p in kept[1:]]
    assert all(a["action"] == "TeleportFull" and a["rotation"]["y"] == 270.0 and a["horizon"] == 30.0 for a in sent)
    assert walked == pytest.approx(path_length(kept)) and walked <= 1.2 + 1e-9
    assert env.pose.xz == tuple(kept[-1]) and env.distance_walked == pytest.approx(walked)
    assert env.failures == [] and env.trajectory == [tuple(p) for p in kept]
    with pytest.raises(ValueError, match="not at the agent's position"):
        env.follow_path([(5.0, 5.0), (5.25, 5.0)])


@pytest.mark.parametrize("bounce", [False, True])
def test_a_refused_step_ends_the_move_where_the_peer_puts_the_agent(thor, rooms, ithor_scenes, bounce):
    """The peer refuses the third step of a path; the agent stays (or physics pushed it back a cell)."""
    scene = ithor_scenes["FloorPlan1"]
    start = (-1.0, 1.0)
    path = ReachableGrid(scene.reachable, scene.grid_size).path(start, (1.0, -1.5))
    blocked, end = path[3], (path[1] if bounce else path[2])
    refusal = Refusal("Collided with the Chair", path[1] if bounce else None)
    env, peer = attach(rooms, refuse={(round(blocked[0], 2), round(blocked[1], 2)): refusal})
    try:
        env.reset("FloorPlan1", Pose(start[0], scene.agent_start.y, start[1], 0.0, 30.0))
        walked = env.follow_path(path)
        assert env.pose.xz == tuple(end) == (peer.agent.x, peer.agent.z)
        assert walked == pytest.approx(path_length(path[:3]) + math.dist(path[2], end))
        assert env.distance_walked == pytest.approx(walked)
        failure = env.last_failure
        assert failure is not None and failure.action == "TeleportFull" and "Chair" in failure.message
        assert failure.arguments["position"]["x"] == blocked[0] and failure.pose.xz == tuple(end)
        teleports = [a for a in peer.actions if a["action"] == "TeleportFull"]
        assert len(teleports) == 1 + 3  # the start, two steps and the refused one: nothing after it
        env.reset("FloorPlan1")
        assert env.failures == []  # a new episode starts with a clean record
    finally:
        env.close()
        peer.join(10)


def test_unknown_scene_is_a_user_error(live):
    env, _ = live
    env.reset("FloorPlan1")
    with pytest.raises(Ai2ThorError, match="FloorPlan999_physics' not contained in build"):
        env.reset("FloorPlan999")


def test_close_frees_the_port_and_stops_the_peer(thor, rooms):
    env, peer = attach(rooms)
    env.reset("FloorPlan301")
    port = env.options.port
    env.close()
    peer.join(10)
    assert peer.stopped.is_set() and not peer.errors
    assert _can_bind(port)  # would fail if the controller still held it
    env.close()  # twice is harmless


def _can_bind(port: int, seconds: float = 5.0) -> bool:
    """Whether the port can be bound again; the server thread may take a moment to let it go."""
    import time

    deadline = time.monotonic() + seconds
    while True:
        with socket.socket() as again:
            again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                again.bind(("127.0.0.1", port))
                return True
            except OSError:
                if time.monotonic() > deadline:
                    return False
        time.sleep(0.1)


# ---------------------------------------------------------------- a whole episode


class RayCastOfflineEnvironment(OfflineEnvironment):
    """The offline world (grid, moves, truth) seeing through the peer's ray caster in-process: the
    reference for the ai2thor path, which differs from it only by the wire, ai2thor and our adapter."""

    name = "offline"

    def __init__(self, scenes, rooms, intrinsics: Intrinsics) -> None:
        super().__init__(scenes, intrinsics)
        self.rooms = rooms

    def observe(self) -> Observation:
        pose = self.pose
        rgb, depth, owner = ray_cast(self.rooms[self.scene.name], AgentState(pose.x, pose.y, pose.z, pose.yaw,
                                     pose.horizon), self.intrinsics.width, self.intrinsics.height, self.intrinsics.vfov_deg)
        objects = self.scene.objects
        instance = np.where((owner >= 0) & (np.array([o.type for o in objects])[np.maximum(owner, 0)] != "Floor"),
                            owner, -1).astype(np.int32)
        parents = [self.scene.furniture_parent(o) for o in objects]
        truth = GroundTruth(instance, [o.id for o in objects], [o.type for o in objects],
                            [p.type if p else None for p in parents])
        return Observation(rgb, depth, pose, self.intrinsics, truth)


@pytest.fixture(scope="module")
def encoder():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    return MiniLMTextEncoder()


def _agent(encoder):
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.perception.pipeline import Perception
    from hsgon_local.ranking.rankers import SemanticRanker

    return HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), SemanticRanker(encoder))


def _decisions(result) -> list[tuple]:
    return [(s["goal"]["name"], tuple(s["target_point"]), tuple(s["position"]), s["cut"]) for s in result.steps]


@pytest.mark.parametrize("setting,kinds", [("constrained", {"explore"}), ("unconstrained", {"explore", "workspace"})])
def test_episode_through_ai2thor_decides_as_the_offline_world(thor, rooms, ithor_scenes, encoder, setting, kinds):
    """--env ai2thor --perception oracle, end to end through the real Controller.

    Against the offline world seeing the same (peer-rendered) frames, everything is identical: every
    decision, step, position, the graph and the outcome. Against the plain offline world (its own box
    renderer) only what doesn't depend on the pixels can match, and does: the start, the shortest
    path and the evaluator's truth. The decisions differ there because the two renderers differ:
    ``hsgon_local.world.render`` carves walkable floor out of counters, draws shelves as slabs and applies
    its parent-link rules, the peer draws plain boxes, so oracle perception sees different masks.
    """
    from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode

    size = 96  # oracle detections need 30 pixels: 96 px frames see what the episode needs
    spec = EpisodeSpec("FloorPlan301", "Laptop")
    env, peer = attach(rooms, size)
    try:
        live = run_episode(env, _agent(encoder), spec, SETTINGS[setting])
    finally:
        env.close()
        peer.join(10)
    assert not peer.errors
    same_frames = run_episode(RayCastOfflineEnvironment(ithor_scenes, rooms, Intrinsics(size, size, 90.0)),
                              _agent(encoder), spec, SETTINGS[setting])
    assert live.success and {s["kind"] for s in live.steps} == kinds  # not a vacuous match: it moved and decided
    assert _decisions(live) == _decisions(same_frames)
    assert live.graph == same_frames.graph and live.success == same_frames.success
    assert live.path_length == pytest.approx(same_frames.path_length, abs=1e-3)  # reported positions, 0.1 mm
    assert live.spl == pytest.approx(same_frames.spl, abs=1e-3)
    live_json, reference_json = live.to_json(with_timing=False), same_frames.to_json(with_timing=False)
    for record in (live_json, reference_json):
        for key in ("path_length", "spl", "steps"):
            record.pop(key)
    assert json.dumps(live_json, sort_keys=True, default=str) == json.dumps(reference_json, sort_keys=True, default=str)
    # the actions of the episode: a TeleportFull per grid point walked, 11 RotateRight(30) per scan
    teleports = [a for a in peer.actions if a["action"] == "TeleportFull"]
    assert len(teleports) == 1 + len(env.trajectory) - 1 and env.failures == []
    turns = [(a["action"], a["degrees"]) for a in peer.actions if a["action"].startswith("Rotate")]
    assert turns.count(("RotateRight", 30.0)) >= 11 * len(live.steps)
    assert {name for name, _ in turns} <= {"RotateRight", "RotateLeft"} and all(0 < d <= 180 for _, d in turns)
    plain = run_episode(OfflineEnvironment(ithor_scenes, Intrinsics(size, size, 90.0)), _agent(encoder), spec,
                        SETTINGS[setting])
    assert plain.shortest_path == live.shortest_path and plain.spec == live.spec
