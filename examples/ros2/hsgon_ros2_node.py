"""A ROS 2 node running HSG-ON: subscribes to RGB, depth, camera info, odometry and the map; publishes goals.

    ros2 run ... or: python examples/ros2/hsgon_ros2_node.py --ros-args -p target:=mug -p config:=run.toml

Topics (remap as usual): ``camera/color/image_raw`` (sensor_msgs/Image, rgb8/bgr8), ``camera/depth/image_raw``
(sensor_msgs/Image, 16UC1 mm or 32FC1 m, registered to the colour camera), ``camera/color/camera_info``,
``odom`` (nav_msgs/Odometry in the map frame), ``map`` (nav_msgs/OccupancyGrid) in; ``goal_pose``
(geometry_msgs/PoseStamped, what Nav2's bt_navigator listens to) and ``hsgon/action`` (std_msgs/String, the
action as JSON) out. A rotation is published as a goal at the robot's position with the new heading.

``rclpy`` and the message packages come with a ROS 2 installation, not from PyPI; everything else is in
``hsgon_ros2_glue.py`` (tested without ROS: tests/test_ros2_glue.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hsgon_ros2_glue import GlueOptions, Ros2Glue  # noqa: E402

from hsgon_local.robot import RobotAgent  # noqa: E402
from hsgon_local.robot.serve import check_servable  # noqa: E402


def main() -> int:
    try:
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid, Odometry
        from rclpy.node import Node
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String
    except ImportError:
        print("rclpy and the ROS 2 message packages are needed: source your ROS 2 installation "
              "(e.g. `source /opt/ros/jazzy/setup.bash`) and run again", file=sys.stderr)
        return 2

    class HsgonNode(Node):
        def __init__(self) -> None:
            super().__init__("hsgon")
            params = {name: self.declare_parameter(name, default).value for name, default in (
                ("target", "mug"), ("config", ""), ("setting", "unconstrained"), ("seed", 0),
                ("camera_height", 1.2), ("horizon", 30.0), ("rate_hz", 10.0))}
            robot = RobotAgent.from_config_file(params["config"]) if params["config"] else RobotAgent.from_profile()
            check_servable(robot.config)  # oracle perception reads simulator truth, which a robot's frames lack
            options = GlueOptions(camera_height=float(params["camera_height"]), horizon=float(params["horizon"]))
            self.glue = Ros2Glue(robot, options)
            self.glue.start(str(params["target"]), str(params["setting"]), int(params["seed"]))
            self.create_subscription(Image, "camera/color/image_raw", self.glue.on_rgb, 2)
            self.create_subscription(Image, "camera/depth/image_raw", self.glue.on_depth, 2)
            self.create_subscription(CameraInfo, "camera/color/camera_info", self.glue.on_camera_info, 2)
            self.create_subscription(Odometry, "odom", self.glue.on_odometry, 10)
            self.create_subscription(OccupancyGrid, "map", self.glue.on_map, 1)
            self.goals = self.create_publisher(PoseStamped, "goal_pose", 1)
            self.actions = self.create_publisher(String, "hsgon/action", 10)
            self.create_timer(1.0 / float(params["rate_hz"]), self.tick)

        def tick(self) -> None:
            now = self.get_clock().now().nanoseconds * 1e-9
            goal = self.glue.step(now)
            if goal is None:
                return
            message = PoseStamped()
            message.header.frame_id = goal.frame_id
            message.header.stamp = self.get_clock().now().to_msg()
            message.pose.position.x, message.pose.position.y = goal.x, goal.y
            q = goal.quaternion()
            message.pose.orientation.x, message.pose.orientation.y = q[0], q[1]
            message.pose.orientation.z, message.pose.orientation.w = q[2], q[3]
            self.goals.publish(message)
            self.actions.publish(String(data=json.dumps({"kind": goal.kind, "x": goal.x, "y": goal.y, "yaw": goal.yaw})))

    rclpy.init()
    node = HsgonNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
