"""The ROS 2 glue without ROS: messages are plain objects with the fields of sensor_msgs/Image, CameraInfo,
nav_msgs/Odometry and OccupancyGrid. Conversions are checked against the offline world's frames and poses,
and a whole episode through the glue's act-wait-act loop gives the library's actions."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from types import SimpleNamespace as Msg

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))
sys.path.insert(0, str(ROOT / "examples" / "ros2"))

import flat_colour_perception as fcp  # noqa: E402
import hsgon_ros2_glue as glue  # noqa: E402
import record_sequence  # noqa: E402

from hsgon_local.evaluation.runs import make_environment  # noqa: E402
from hsgon_local.robot import RobotAgent, RobotInputError, depth_to_mm  # noqa: E402
from hsgon_local.types import CAMERA_HEIGHT, Pose  # noqa: E402

SCENE = "FloorPlan1"


def _header(stamp: float, frame: str = "map") -> Msg:
    return Msg(stamp=Msg(sec=int(stamp), nanosec=int(round((stamp - int(stamp)) * 1e9))), frame_id=frame)


def image_msg(array: np.ndarray, encoding: str, stamp: float = 0.0, pad: int = 0, big: bool = False) -> Msg:
    data = array.astype(array.dtype.newbyteorder(">" if big else "<")).tobytes()
    row = array.shape[1] * (array.shape[2] if array.ndim == 3 else 1) * array.dtype.itemsize
    rows = [data[i * row:(i + 1) * row] + b"\0" * pad for i in range(array.shape[0])]
    return Msg(header=_header(stamp), height=array.shape[0], width=array.shape[1], encoding=encoding,
               is_bigendian=int(big), step=row + pad, data=b"".join(rows))


def camera_msg(intrinsics) -> Msg:
    fy, cx, cy = intrinsics.fy, intrinsics.cx, intrinsics.cy
    return Msg(header=_header(0.0), width=intrinsics.width, height=intrinsics.height,
               k=[fy, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])


def odometry_msg(pose: Pose, camera_height: float, stamp: float = 0.0) -> Msg:
    """The agent's pose as map-frame odometry (the inverse of glue.agent_pose)."""
    yaw = -math.radians(pose.yaw)
    position = Msg(x=pose.z, y=-pose.x, z=pose.y + CAMERA_HEIGHT - camera_height)
    orientation = Msg(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    return Msg(header=_header(stamp), pose=Msg(pose=Msg(position=position, orientation=orientation)))


def map_msg(points: np.ndarray, resolution: float = 0.05) -> Msg:
    """An occupancy grid whose free cells are the 0.25 m cells around the agent's free points."""
    map_xy = np.stack([points[:, 1], -points[:, 0]], axis=1)  # agent (x, z) -> map (x, y)
    lo = map_xy.min(axis=0) - 0.25
    size = np.ceil((map_xy.max(axis=0) + 0.25 - lo) / resolution).astype(int)
    cells = np.full((size[1], size[0]), 100, dtype=np.int16)
    for mx, my in map_xy:
        c0, r0 = int(round((mx - 0.125 - lo[0]) / resolution)), int(round((my - 0.125 - lo[1]) / resolution))
        cells[r0:r0 + int(0.25 / resolution), c0:c0 + int(0.25 / resolution)] = 0
    origin = Msg(position=Msg(x=float(lo[0]), y=float(lo[1]), z=0.0), orientation=Msg(x=0.0, y=0.0, z=0.0, w=1.0))
    return Msg(header=_header(0.0), info=Msg(resolution=resolution, width=int(size[0]), height=int(size[1]),
                                              origin=origin), data=cells.ravel().tolist())


@pytest.fixture(scope="module")
def config():
    return fcp.flat_colour_config(SCENE, setting="unconstrained")


@pytest.fixture()
def env(config):
    environment = make_environment(config.environment)
    environment.reset(SCENE)
    return environment


def test_images_convert_exactly(env) -> None:
    observation = env.observe()
    mm = depth_to_mm(observation.depth)
    assert np.array_equal(glue.colour_array(image_msg(observation.rgb, "rgb8", pad=7)), observation.rgb)
    assert np.array_equal(glue.colour_array(image_msg(observation.rgb[..., ::-1].copy(), "bgr8")), observation.rgb)
    assert np.array_equal(glue.depth_array(image_msg(mm, "16UC1")), mm)
    assert np.array_equal(glue.depth_array(image_msg(mm, "16UC1", big=True)), mm)
    metres = observation.depth.astype(np.float32).copy()
    metres[0, :5] = np.nan
    converted = glue.depth_array(image_msg(metres, "32FC1", pad=4))
    assert np.all(converted[0, :5] == 0) and np.array_equal(converted[1:], metres[1:])


@pytest.mark.parametrize(("msg", "field"), [
    (lambda o: image_msg(o.rgb, "yuv422"), "rgb.encoding"),
    (lambda o: image_msg(depth_to_mm(o.depth), "16UC1"), "rgb.encoding"),  # depth on the colour topic
    (lambda o: Msg(**{**vars(image_msg(o.rgb, "rgb8")), "data": b"\0" * 10}), "rgb.data"),
    (lambda o: Msg(**{**vars(image_msg(o.rgb, "rgb8")), "step": 5}), "rgb.data"),
])
def test_bad_images_are_refused_naming_the_field(env, msg, field: str) -> None:
    with pytest.raises(RobotInputError, match=field.replace(".", r"\.")):
        glue.colour_array(msg(env.observe()))


def test_poses_and_intrinsics_convert(env) -> None:
    for yaw in (0.0, 30.0, 90.0, 181.0, 330.0):
        pose = Pose(1.25, 0.9, -0.5, yaw, 30.0)
        back = glue.agent_pose(odometry_msg(pose, 1.4), 1.4, 30.0)
        assert back == pytest.approx({"x": 1.25, "y": 0.9, "z": -0.5, "yaw": yaw, "horizon": 30.0})
    observation = env.observe()
    assert glue.camera_intrinsics(camera_msg(observation.intrinsics)) == {"width": 224, "height": 224,
                                                                           "fy": pytest.approx(112.0)}
    with pytest.raises(RobotInputError, match="camera_info.k"):
        glue.camera_intrinsics(Msg(width=224, height=224, k=[0.0] * 9))


def test_occupancy_grid_gives_the_free_space(env) -> None:
    points, spacing = glue.free_space(map_msg(env.grid.points), 0.25)
    assert spacing == 0.25
    assert sorted(map(tuple, np.round(points, 3))) == sorted(map(tuple, np.round(env.grid.points, 3)))


def test_a_whole_episode_through_the_glue_gives_the_librarys_actions(config, env) -> None:
    camera_height = CAMERA_HEIGHT + env.pose.y
    robot = RobotAgent(config)
    robot.reset("bread", env.grid.points.tolist(), "unconstrained", 3, env.grid.grid_size)
    expected = [e["action"] for e in record_sequence.drive(env, robot.act, max_moves=2, max_step_metres=None)]

    env.reset(SCENE)
    ros = glue.Ros2Glue(RobotAgent(config), glue.GlueOptions(camera_height=camera_height, horizon=env.pose.horizon))
    ros.start("bread", "unconstrained", 3)
    ros.on_map(map_msg(env.grid.points))
    ros.on_camera_info(camera_msg(env.intrinsics))
    got, now, moves = [], 0.0, 0
    for _ in range(200):  # a bounded loop: two scans and two moves take about 26 goals
        observation = env.observe()
        ros.on_odometry(odometry_msg(observation.pose, camera_height, now))
        ros.on_rgb(image_msg(observation.rgb, "rgb8", now))
        ros.on_depth(image_msg(depth_to_mm(observation.depth), "16UC1", now + 0.01))
        goal = ros.step(now)
        now += 0.5
        if goal is None:
            continue
        got.append(goal)
        _carry_out(env, goal)
        ros.on_odometry(odometry_msg(env.pose, camera_height, now))
        assert ros.step(now) is None  # arrived, but the frame in hand was taken before: wait for a new one
        now += 0.5
        moves += goal.kind == "navigate_to"
        if moves == 2:
            break
    assert [g.kind for g in got] == [a["action"] for a in expected]
    for goal, action in zip(got, expected, strict=True):
        if action["action"] == "navigate_to":
            assert (-goal.y, goal.x) == pytest.approx(tuple(action["point"]))


def _carry_out(env, goal: glue.Goal) -> None:
    """A fake robot base: drive to the goal on the free-space grid, then turn to its heading."""
    point = (-goal.y, goal.x)
    if math.dist(point, env.pose.xz) > 1e-6:
        env.follow_path(env.grid.path(env.pose.xz, env.grid.nearest(*point)))
    heading = round((-math.degrees(goal.yaw)) % 360.0, 6)
    if goal.kind == "navigate_to":
        heading = round(heading) % 360  # the offline world's look_at faces whole degrees
    env.rotate(round(((heading - env.pose.yaw + 180.0) % 360.0) - 180.0, 6))


def test_frames_taken_while_moving_or_out_of_sync_are_not_used(config, env) -> None:
    ros = glue.Ros2Glue(RobotAgent(config), glue.GlueOptions(camera_height=CAMERA_HEIGHT + env.pose.y))
    ros.start("bread")
    observation = env.observe()
    ros.on_camera_info(camera_msg(env.intrinsics))
    ros.on_odometry(odometry_msg(observation.pose, CAMERA_HEIGHT + env.pose.y))
    ros.on_rgb(image_msg(observation.rgb, "rgb8", 1.0))
    ros.on_depth(image_msg(depth_to_mm(observation.depth), "16UC1", 1.5))
    assert ros.step(2.0) is None  # no map yet
    ros.on_map(map_msg(env.grid.points))
    assert ros.step(2.0) is None  # colour and depth 0.5 s apart
    ros.on_depth(image_msg(depth_to_mm(observation.depth), "16UC1", 1.02))
    goal = ros.step(2.0)
    assert goal is not None and goal.kind == "rotate"
    assert ros.step(2.5) is None  # the robot has not turned yet
    assert ros.step(2.5 + 61.0) is None  # the goal timed out; the frame in hand is older than that
