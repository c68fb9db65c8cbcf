"""The ROS-free half of the HSG-ON ROS 2 node: message conversion and the act-wait-act loop.

``hsgon_ros2_node.py`` subscribes to the topics and hands every message to ``Ros2Glue``; the glue turns
them into the robot API's inputs (``hsgon_local.robot.agent``), decides when a new frame may be acted on, and
returns a ``Goal`` the node publishes as a ``geometry_msgs/PoseStamped``. Nothing here imports ``rclpy``
or a message package: messages are read by their field names only (``msg.height``, ``msg.pose.pose``), so
the tests feed plain objects with those fields.

Frames: ROS (REP 103) map coordinates are x forward, y left, z up; the agent's are AI2-THOR's (x right,
y up, z forward, yaw 0 along +z and 90 along +x). So agent x = -map y, agent z = map x, agent yaw = -map yaw.
The agent's y is the camera height minus ``hsgon_local.types.CAMERA_HEIGHT`` (its camera sits that far
above its pose). Images: ``rgb8``/``bgr8`` colour, ``16UC1`` depth in millimetres or ``32FC1`` in metres
(NaN/inf = no reading). The pinhole model has a centred principal point and square pixels: ``fy`` of the
camera info sets the field of view. What it refuses (``RobotInputError``, naming the message field): other
encodings, a ``step`` shorter than a row, data of the wrong length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hsgon_local.robot import RobotAction, RobotAgent, RobotInputError
from hsgon_local.types import CAMERA_HEIGHT

COLOUR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")


# ---------------------------------------------------------------- messages in


def image_array(msg: Any, field: str) -> np.ndarray:
    """A sensor_msgs/Image as an array: HxWx3 uint8 (rgb8, bgr8), HxW uint16 (16UC1) or float32 (32FC1)."""
    height, width, step, encoding = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding)
    channels, dtype = {"rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "16UC1": (1, np.uint16),
                       "mono16": (1, np.uint16), "32FC1": (1, np.float32)}.get(encoding, (0, None))
    if dtype is None:
        raise RobotInputError(f"{field}.encoding {encoding!r} is not supported; use one of "
                              f"{', '.join(COLOUR_ENCODINGS + DEPTH_ENCODINGS)}")
    row = width * channels * np.dtype(dtype).itemsize
    data = bytes(msg.data)
    if step < row or len(data) != step * height:
        raise RobotInputError(f"{field}.data holds {len(data)} bytes; {height} rows of step {step} (>= {row}) expected")
    rows = np.frombuffer(data, dtype=np.uint8).reshape(height, step)[:, :row]
    big = bool(getattr(msg, "is_bigendian", False))
    array = rows.copy().view(np.dtype(dtype).newbyteorder(">" if big else "<")).astype(dtype)
    array = array.reshape(height, width, channels) if channels == 3 else array.reshape(height, width)
    return array[..., ::-1].copy() if encoding == "bgr8" else array


def depth_array(msg: Any) -> np.ndarray:
    depth = image_array(msg, "depth")
    if depth.ndim != 2:
        raise RobotInputError(f"depth.encoding must be one of {', '.join(DEPTH_ENCODINGS)}, got {msg.encoding!r}")
    if depth.dtype == np.float32:
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)  # ROS: NaN = no reading
    return depth


def colour_array(msg: Any) -> np.ndarray:
    rgb = image_array(msg, "rgb")
    if rgb.ndim != 3:
        raise RobotInputError(f"rgb.encoding must be one of {', '.join(COLOUR_ENCODINGS)}, got {msg.encoding!r}")
    return rgb


def camera_intrinsics(msg: Any) -> dict[str, Any]:
    """sensor_msgs/CameraInfo -> the robot API's intrinsics (width, height, fy from K)."""
    k = list(msg.k)
    if len(k) != 9 or not all(math.isfinite(float(v)) for v in k) or float(k[4]) <= 0:
        raise RobotInputError("camera_info.k must be 9 finite numbers with fy = k[4] > 0")
    return {"width": int(msg.width), "height": int(msg.height), "fy": float(k[4])}


def yaw_of_quaternion(q: Any) -> float:
    """The rotation about z (radians) of a ROS quaternion."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def agent_pose(odometry: Any, camera_height: float, horizon: float) -> dict[str, float]:
    """nav_msgs/Odometry (map frame) -> the agent's pose."""
    pose = odometry.pose.pose
    yaw = yaw_of_quaternion(pose.orientation)
    return {"x": -float(pose.position.y), "y": float(pose.position.z) + camera_height - CAMERA_HEIGHT,
            "z": float(pose.position.x), "yaw": (-math.degrees(yaw)) % 360.0, "horizon": horizon}


def free_space(grid: Any, spacing: float) -> tuple[list[list[float]], float]:
    """nav_msgs/OccupancyGrid -> free points (agent x, z) on a ``spacing`` lattice: a lattice point is free when
    its map cell is known free (0). The map's origin must not be rotated."""
    info = grid.info
    resolution, width, height = float(info.resolution), int(info.width), int(info.height)
    if resolution <= 0 or width <= 0 or height <= 0 or len(grid.data) != width * height:
        raise RobotInputError("map.info must give a positive resolution and width x height cells matching map.data")
    if abs(yaw_of_quaternion(info.origin.orientation)) > 1e-6:
        raise RobotInputError("map.info.origin is rotated; publish the map axis-aligned with the map frame")
    cells = np.asarray(grid.data, dtype=np.int16).reshape(height, width)
    ox, oy = float(info.origin.position.x), float(info.origin.position.y)
    xs = np.arange(math.ceil(ox / spacing), math.floor((ox + width * resolution) / spacing) + 1) * spacing
    ys = np.arange(math.ceil(oy / spacing), math.floor((oy + height * resolution) / spacing) + 1) * spacing
    points = []
    for map_y in ys:
        for map_x in xs:
            col, row = int((map_x - ox) / resolution), int((map_y - oy) / resolution)
            if 0 <= col < width and 0 <= row < height and cells[row, col] == 0:
                points.append([round(-float(map_y), 4), round(float(map_x), 4)])
    return points, spacing


# ---------------------------------------------------------------- goals out


@dataclass(frozen=True)
class Goal:
    """A geometry_msgs/PoseStamped to publish: map x, y and yaw (radians)."""

    x: float
    y: float
    yaw: float
    frame_id: str = "map"
    kind: str = "navigate_to"

    def quaternion(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, math.sin(self.yaw / 2.0), math.cos(self.yaw / 2.0))


def goal_of(action: RobotAction, pose: dict[str, float], frame_id: str = "map") -> Goal:
    """A robot action as a map goal: a rotation stays in place; a navigate-to faces its look-at point."""
    if action.kind == "rotate":
        yaw = math.radians(-(pose["yaw"] + float(action.degrees or 0.0)))
        return Goal(pose["z"], -pose["x"], math.atan2(math.sin(yaw), math.cos(yaw)), frame_id, "rotate")
    (ax, az), (lx, lz) = action.point or (0.0, 0.0), action.look_at or (0.0, 0.0)
    if math.hypot(lx - ax, lz - az) > 1e-6:
        yaw = math.atan2(-(lx - ax), lz - az)  # map heading from the point to what it should face
    else:
        yaw = math.radians(-pose["yaw"])
    return Goal(az, -ax, yaw, frame_id, "navigate_to")


# ---------------------------------------------------------------- the loop


@dataclass
class GlueOptions:
    camera_height: float = 0.675 + 0.9  # metres above the map floor (AI2-THOR's agent: 0.9 + 0.675)
    horizon: float = 30.0  # degrees the camera looks down
    grid_spacing: float = 0.25
    position_tolerance: float = 0.15  # metres: closer than this to a goal counts as arrived
    yaw_tolerance: float = 5.0  # degrees
    goal_timeout: float = 60.0  # seconds: a goal not reached by then is given up (the next frame is acted on)
    max_stamp_gap: float = 0.1  # seconds between the colour and depth frames of one observation


def _stamp(msg: Any) -> float:
    stamp = msg.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


class Ros2Glue:
    """Holds the latest messages; ``step(now)`` acts on a fresh synchronised frame once the last goal is done."""

    def __init__(self, robot: RobotAgent, options: GlueOptions | None = None) -> None:
        self.robot, self.options = robot, options or GlueOptions()
        self.rgb = self.depth = self.camera = self.odometry = self.map = None
        self.goal: Goal | None = None
        self.goal_since = 0.0
        self.ready_after = -math.inf  # frames older than this were taken before the robot stopped
        self.started = False

    def start(self, target: str, setting: str = "constrained", seed: int = 0) -> None:
        self.target, self.setting, self.seed = target, setting, seed

    def on_rgb(self, msg: Any) -> None:
        self.rgb = msg

    def on_depth(self, msg: Any) -> None:
        self.depth = msg

    def on_camera_info(self, msg: Any) -> None:
        self.camera = msg

    def on_odometry(self, msg: Any) -> None:
        self.odometry = msg

    def on_map(self, msg: Any) -> None:
        self.map = msg
        if self.started:
            self.robot.update_free_space(*free_space(msg, self.options.grid_spacing))

    def step(self, now: float) -> Goal | None:
        """The next goal to publish, or None (waiting for a frame, the map or the last goal)."""
        if None in (self.rgb, self.depth, self.camera, self.odometry, self.map):
            return None
        pose = agent_pose(self.odometry, self.options.camera_height, self.options.horizon)
        if self.goal is not None:
            if not self._arrived(pose) and now - self.goal_since < self.options.goal_timeout:
                return None
            self.goal, self.ready_after = None, now
        if min(_stamp(self.rgb), _stamp(self.depth)) < self.ready_after:
            return None  # taken while moving: wait for a frame from where the robot stands now
        if abs(_stamp(self.rgb) - _stamp(self.depth)) > self.options.max_stamp_gap:
            return None
        if not self.started:
            points, spacing = free_space(self.map, self.options.grid_spacing)
            self.robot.reset(self.target, points, self.setting, self.seed, spacing)
            self.started = True
        action = self.robot.act(colour_array(self.rgb), depth_array(self.depth), pose, camera_intrinsics(self.camera))
        self.goal, self.goal_since = goal_of(action, pose, self.map.header.frame_id or "map"), now
        return self.goal

    def _arrived(self, pose: dict[str, float]) -> bool:
        goal = self.goal
        assert goal is not None
        distance = math.hypot(pose["z"] - goal.x, -pose["x"] - goal.y)
        yaw_error = abs((math.degrees(-goal.yaw) - pose["yaw"] + 180.0) % 360.0 - 180.0)
        return distance <= self.options.position_tolerance and yaw_error <= self.options.yaw_tolerance
