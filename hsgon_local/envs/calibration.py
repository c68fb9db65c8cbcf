"""Calibration views for quantising a detector: frames of the offline world, the same on every machine.

Three yaws from the start of every sixth packaged iTHOR scene, 224 x 224, rendered by the offline box world.
They live beside the environment because ``models/tools`` may not reach into the world (tests/test_layering.py);
``hsgon models quantize NAME --type int8`` passes them to ``quantize_onnx.quantize_detector``.
"""

from __future__ import annotations

import numpy as np

from hsgon_local.envs.offline import OfflineEnvironment

CALIBRATION_SCENE_STEP = 6  # every sixth packaged scene
CALIBRATION_YAWS = (0.0, 120.0, 240.0)
CALIBRATION_SIZE = 224


def calibration_frames() -> list[np.ndarray]:
    """The offline world's views the quantiser calibrates on (see the module docstring): RGB uint8 frames."""
    from hsgon_local.types import Intrinsics, Pose
    from hsgon_local.world.scenes import load_scenes

    scenes = load_scenes()
    env = OfflineEnvironment(scenes, Intrinsics(CALIBRATION_SIZE, CALIBRATION_SIZE, 90.0))
    frames = []
    for name in sorted(scenes)[::CALIBRATION_SCENE_STEP]:
        start = scenes[name].agent_start
        for yaw in CALIBRATION_YAWS:
            frames.append(env.reset(name, Pose(start.x, start.y, start.z, (start.yaw + yaw) % 360, 30.0)).rgb)
    return frames
