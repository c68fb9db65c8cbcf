"""What a robot process embeds: the library API (``RobotAgent``) and the HTTP service (``hsgon_local.robot.serve``;
its FastAPI/uvicorn side, ``serve_http``, only with the ``serve`` extra and only when serving).

May import: types, mapping, graph, perception, ranking, agent, config, models.

Never bench, evaluation, world, envs or cli: ``from hsgon_local.robot import RobotAgent`` loads no benchmark,
evaluation, truth or CLI module, and building one loads only the adapter configs its run names.
"""

from hsgon_local.robot.agent import (
    RobotAction,
    RobotAgent,
    RobotInputError,
    decode_png,
    depth_to_mm,
    encode_png,
    robot_action,
)

__all__ = ["RobotAction", "RobotAgent", "RobotInputError", "decode_png", "depth_to_mm", "encode_png", "robot_action"]
