"""What both environments do alike: refuse a use before ``reset``, count the metres walked, start a walk where
the agent stands, and face a point in whole degrees (so the offline world and AI2-THOR turn the same)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from hsgon_local.mapping.grid import cut_path
from hsgon_local.types import Pose
from hsgon_local.world.scenes import Scene


class ResetScene:
    """The scene of the last ``reset`` and the metres walked since (both environments' own state)."""

    _scene: Scene | None
    _walked: float

    @property
    def scene(self) -> Scene:
        if self._scene is None:
            raise RuntimeError("call reset(scene) first")
        return self._scene

    @property
    def distance_walked(self) -> float:
        return self._walked


def walk_plan(path: Sequence[tuple[float, float]], start: tuple[float, float],
              max_metres: float | None) -> Sequence[tuple[float, float]]:
    """A non-empty ``path`` cut after ``max_metres``; refused unless it starts at ``start`` (where the agent is)."""
    if math.dist(path[0], start) > 1e-6:
        raise ValueError(f"the path starts at {tuple(path[0])}, not at the agent's position {start}")
    return cut_path(path, max_metres) if max_metres is not None else path


def facing_yaw(pose: Pose, x: float, z: float) -> int | None:
    """The yaw that faces world point (x, z) from ``pose``, a whole degree in [0, 360); None standing on it."""
    if math.hypot(x - pose.x, z - pose.z) <= 1e-6:
        return None
    return round(math.degrees(math.atan2(x - pose.x, z - pose.z))) % 360
