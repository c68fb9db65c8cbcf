"""The robot library API: the same actions as the episode runner's agent, recorded sequences replay
identically, and every bad frame, pose, grid or target is refused naming its field."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))

import flat_colour_perception as fcp  # noqa: E402
import record_sequence  # noqa: E402
import robot_loop  # noqa: E402

from hsgon_local.agent.assembly import (
    make_agent,  # noqa: E402
    make_backend,  # noqa: E402
)
from hsgon_local.evaluation.runs import make_environment
from hsgon_local.robot import RobotAgent, RobotInputError, depth_to_mm  # noqa: E402
from hsgon_local.types import Observation  # noqa: E402
from hsgon_local.types.protocol import SETTINGS  # noqa: E402

SCENE = "FloorPlan1"


@pytest.fixture(scope="module")
def config():
    return fcp.flat_colour_config(SCENE)


@pytest.fixture()
def env(config):
    environment = make_environment(config.environment)
    environment.reset(SCENE)
    return environment


def test_actions_equal_the_agent_behind_it(config, env) -> None:
    """RobotAgent.act on (rgb, depth mm, pose, intrinsics) answers what HSGONAgent.act answers on the same frames."""
    robot = RobotAgent(config)
    robot.reset("bread", env.grid.points.tolist(), "constrained", 3, env.grid.grid_size)
    log = record_sequence.drive(env, robot.act, max_moves=2, max_step_metres=1.2)
    agent = make_agent(make_backend(config))
    agent.reset("bread", env.grid, SETTINGS["constrained"], 3)
    for entry in log:
        depth = entry["depth_mm"].astype(np.float32) * np.float32(0.001)
        expected = agent.act(Observation(entry["rgb"], depth, entry["pose"], entry["intrinsics"]))
        from hsgon_local.robot import robot_action

        assert robot_action(expected).to_json() == entry["action"]
    kinds = [e["action"].get("goal") for e in log if e["action"]["action"] == "navigate_to"]
    assert kinds and "workspace" in kinds  # perception found workspaces: more than scan-and-explore
    graph = robot.graph()
    assert graph["workspaces"] and graph["objects"]
    timings = robot.timings()
    assert timings["frames"] == len(log) and timings["stages"]["detect"]["calls"] == len(log)


def test_recorded_sequence_replays_to_the_same_actions(tmp_path: Path, config) -> None:
    sequence = record_sequence.record(tmp_path / "seq", SCENE, "Bread", moves=1)
    total = sum(p.stat().st_size for p in (tmp_path / "seq").iterdir())
    assert sequence["frames"] == 12 and total < 1_000_000
    answers = robot_loop.replay(tmp_path / "seq", RobotAgent(config))
    assert [a["action"] for a in answers] == [a["recorded"] for a in answers]
    assert answers[-1]["action"]["action"] == "navigate_to"


def test_reset_twice_starts_afresh(config, env) -> None:
    robot = RobotAgent(config)
    runs = []
    for _ in range(2):
        env.reset(SCENE)
        robot.reset("bread", env.grid.points.tolist(), "constrained", 0, env.grid.grid_size)
        runs.append([e["action"] for e in record_sequence.drive(env, robot.act, 1, 1.2)])
        assert robot.timings()["frames"] == len(runs[-1])
    assert runs[0] == runs[1]


@pytest.mark.parametrize(("call", "field"), [
    (lambda r, o: r.act(o.rgb[:, :100], o.depth, o.pose, o.intrinsics), "rgb"),
    (lambda r, o: r.act(o.rgb.astype(np.float32), o.depth, o.pose, o.intrinsics), "rgb"),
    (lambda r, o: r.act(o.rgb, o.depth[:10], o.pose, o.intrinsics), "depth"),
    (lambda r, o: r.act(o.rgb, o.depth.astype(np.int32), o.pose, o.intrinsics), "depth"),
    (lambda r, o: r.act(o.rgb, np.full_like(o.depth, np.nan), o.pose, o.intrinsics), "depth"),
    (lambda r, o: r.act(o.rgb, o.depth, {"x": 0.0, "z": 0.0}, o.intrinsics), "pose.y"),
    (lambda r, o: r.act(o.rgb, o.depth, {"x": float("nan"), "y": 0, "z": 0}, o.intrinsics), "pose.x"),
    (lambda r, o: r.act(o.rgb, o.depth, {"x": 0, "y": 0, "z": 0, "pitch": 1}, o.intrinsics), "pose.pitch"),
    (lambda r, o: r.act(o.rgb, o.depth, o.pose, {"width": 224, "height": 224}), "intrinsics.vfov_deg"),
    (lambda r, o: r.act(o.rgb, o.depth, o.pose, {"width": 224, "height": 224, "fy": -3.0}), "intrinsics.fy"),
    (lambda r, o: r.act(o.rgb, o.depth, o.pose, {"width": 10**6, "height": 224, "vfov_deg": 90}), "intrinsics.width"),
])
def test_bad_frames_are_refused_naming_the_field(config, env, call, field: str) -> None:
    robot = RobotAgent(config)
    robot.reset("bread", env.grid.points.tolist(), "constrained", 0, env.grid.grid_size)
    with pytest.raises(RobotInputError, match=field.replace(".", r"\.")):
        call(robot, env.observe())
    assert robot.timings()["frames"] == 0  # nothing was integrated


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"target": ""}, "target"),
    ({"target": "x" * 100_000}, "target"),
    ({"free_space": []}, "free_space"),
    ({"free_space": [[0.0, float("inf")]]}, "free_space"),
    ({"free_space": [[0.0, 1.0, 2.0]]}, "free_space"),
    ({"free_space": "nope"}, "free_space"),
    ({"setting": "fast"}, "setting"),
    ({"seed": -1}, "seed"),
    ({"grid_size": 0.0}, "grid_size"),
])
def test_bad_episode_starts_are_refused(config, kwargs: dict, field: str) -> None:
    robot = RobotAgent(config)
    args = {"target": "bread", "free_space": [[0.0, 0.0], [0.25, 0.0]], "setting": "constrained", "seed": 0,
            "grid_size": 0.25, **kwargs}
    with pytest.raises(RobotInputError, match=field) as error:
        robot.reset(**args)
    assert len(str(error.value)) < 300


def test_act_before_reset_is_refused(config, env) -> None:
    observation = env.observe()
    with pytest.raises(RobotInputError, match="reset"):
        RobotAgent(config).act(observation.rgb, observation.depth, observation.pose, observation.intrinsics)


def test_depth_in_millimetres_and_metres_agree(config, env) -> None:
    observation = env.observe()
    mm = depth_to_mm(observation.depth)
    runs = []
    for depth in (mm, mm.astype(np.float32) * np.float32(0.001)):
        robot = RobotAgent(config)
        robot.reset("bread", env.grid.points.tolist(), "constrained", 0, env.grid.grid_size)
        robot.act(observation.rgb, depth, observation.pose.to_dict(),
                  {"width": 224, "height": 224, "fy": observation.intrinsics.fy})
        runs.append(robot.graph())
    assert runs[0] == runs[1]


def test_a_map_that_grows_shrinks_and_is_replaced_between_frames_keeps_working(config, env) -> None:
    """Issue 21's crash: reset with half of FloorPlan1's free space, one frame, the whole free space, the next frame
    raised a broadcast error (the agent's per-grid-point state was left on the old grid). Every change goes through
    the agent's map now: growth, shrinking, another grid size and a full replacement, each followed by frames."""
    points = env.grid.points
    robot = RobotAgent(config)
    robot.reset("bread", points[: len(points) // 2].tolist(), "constrained", 0, env.grid.grid_size)
    robot.act_on(env.observe())
    robot.update_free_space(points.tolist())  # growth
    robot.act_on(env.rotate(30))
    observed = {cell for cell, seen in zip(robot.agent.grid.cells, robot.agent.observed(), strict=True) if seen}
    assert len(robot.agent.grid.points) == len(points) and observed
    robot.update_free_space(points[::-1].tolist())  # the same map in another order: the same cells observed
    assert observed <= {c for c, seen in zip(robot.agent.grid.cells, robot.agent.observed(), strict=True) if seen}
    robot.update_free_space(points[len(points) // 3:].tolist())  # shrink
    robot.act_on(env.rotate(30))
    robot.update_free_space((points + 5.0).tolist(), grid_size=0.5)  # another map altogether, another grid size
    assert robot.agent.grid.grid_size == 0.5
    actions = [robot.act_on(env.rotate(30)) for _ in range(9)]
    assert actions[-1].kind == "navigate_to"  # the scan ended in a decision on the replaced map
    assert tuple(actions[-1].point) in {tuple(p) for p in robot.agent.grid.points.tolist()}
    with pytest.raises(RobotInputError, match="free_space"):
        robot.update_free_space([])
    with pytest.raises(AttributeError):
        robot.agent.grid = env.grid  # nothing assigns the grid from outside: it is the map's


def test_without_a_map_the_robot_maps_from_depth_and_answers_with_its_path(config, env) -> None:
    """reset(target) with no free_space: the agent's map is its own occupancy grid from the depth frames; a
    navigate_to carries the path it planned, every point of it on the floor it saw; the path drives in the world."""
    robot = RobotAgent(config)
    robot.reset("bread", None, "constrained", 0, env.grid.grid_size)
    log = record_sequence.drive(env, robot.act, max_moves=2, max_step_metres=1.2)
    moves = [e["action"] for e in log if e["action"]["action"] == "navigate_to"]
    assert moves and all(m["path"] and m["path"][-1] == m["point"] for m in moves)
    assert robot.agent.map_mode == "observed"
    with pytest.raises(RobotInputError, match="camera_height"):
        robot.reset("bread", None, "constrained", 0, 0.25, camera_height=-1.0)


def test_report_blocked_marks_the_cell_and_chooses_again_never_the_same_goal(config, env) -> None:
    robot = RobotAgent(config)
    robot.reset("bread", env.grid.points.tolist(), "constrained", 0, env.grid.grid_size)
    with pytest.raises(RobotInputError, match="blocked"):
        robot.report_blocked()  # nothing to report before a navigate_to
    observation = env.observe()
    actions = [robot.act_on(observation)]
    while actions[-1].kind == "rotate":
        observation = env.rotate(actions[-1].degrees)
        actions.append(robot.act_on(observation))
    first = actions[-1]
    cells_before = len(robot.agent.grid.points)
    robot.report_blocked()  # the robot could not leave: the next frame from the same place
    again = robot.act_on(observation)
    assert again.kind == "navigate_to" and again.point != first.point  # chosen again at once, not the same goal
    assert len(robot.agent.grid.points) == cells_before - 1  # the cell it could not enter is off its map
    robot.update_free_space(env.grid.points.tolist())  # the robot's next map has the cell: it stays blocked
    assert len(robot.agent.grid.points) == cells_before - 1
    robot.report_blocked()
    with pytest.raises(RobotInputError, match="blocked"):
        robot.report_blocked()  # once per move


def test_a_growing_map_replay_answers_as_recorded(tmp_path: Path, config) -> None:
    """examples/robot_loop.py --growing-map: every frame carries only the free space observed so far (several
    growths), the replay feeds it through update_free_space and answers exactly as the recorded run did."""
    sequence = record_sequence.record(tmp_path / "seq", SCENE, "Bread", moves=2, growing_map=True)
    grids = [len(m) for m in (robot_loop.frame_free_space(tmp_path / "seq", i) for i in range(sequence["frames"]))]
    assert len(set(grids)) >= 2 and grids == sorted(grids)  # the map grew along the way, never shrank
    answers = robot_loop.replay(tmp_path / "seq", RobotAgent(config))
    assert [a["action"] for a in answers] == [a["recorded"] for a in answers]
