"""Plain data types shared by the core, the adapters and the environments (this module), and the rest of the
core: geometry, errors, the interfaces (the roles' and capabilities' Protocols, the ``Agent``), the protocol's
settings, timing, vocabulary and file writing.

Conventions follow AI2-THOR / Unity: metres, y up, left-handed; yaw 0 looks to +z,
yaw 90 to +x; a positive horizon looks down. Boxes in image space are
``(x1, y1, x2, y2)`` pixel coordinates, x2/y2 exclusive.

May import: nothing of hsgon_local (numpy, Pillow and the standard library only).

Type annotations may also name: graph, mapping, world (the Protocols take the scene graph, the reachable grid and
the evaluator's truth: ``TYPE_CHECKING`` imports, never run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CAMERA_HEIGHT = 0.675  # AI2-THOR: the camera sits this far above the agent's y

Box2D = tuple[int, int, int, int]


@dataclass(frozen=True)
class Pose:
    """An agent pose: position of the agent (not the camera), yaw and camera horizon in degrees."""

    x: float
    y: float
    z: float
    yaw: float = 0.0
    horizon: float = 0.0

    @property
    def camera_position(self) -> tuple[float, float, float]:
        return (self.x, self.y + CAMERA_HEIGHT, self.z)

    @property
    def xz(self) -> tuple[float, float]:
        return (self.x, self.z)

    def with_yaw(self, yaw: float) -> Pose:
        return Pose(self.x, self.y, self.z, yaw % 360.0, self.horizon)

    def moved_to(self, x: float, z: float) -> Pose:
        return Pose(x, self.y, z, self.yaw, self.horizon)

    def to_dict(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "z": self.z, "yaw": self.yaw, "horizon": self.horizon}


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera given by its image size and vertical field of view (square pixels)."""

    width: int = 224
    height: int = 224
    vfov_deg: float = 90.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not 1.0 <= self.vfov_deg < 179.0:
            raise ValueError(f"vertical field of view must be in [1, 179) degrees, got {self.vfov_deg}")

    @property
    def fy(self) -> float:
        return (self.height / 2.0) / math.tan(math.radians(self.vfov_deg) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsics matrix K (pixel v grows downwards)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class GroundTruth:
    """Simulator truth, for oracle adapters and the evaluator only: the agent never reads it.

    ``instance_mask`` holds an index into ``object_types``/``object_ids`` per pixel, -1 for
    the room shell (floor, walls, ceiling) or nothing.
    """

    instance_mask: np.ndarray
    object_ids: list[str]
    object_types: list[str]
    parent_types: list[str | None]


@dataclass
class Observation:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the camera's forward axis; 0 = no reading
    pose: Pose
    intrinsics: Intrinsics
    ground_truth: GroundTruth | None = None


@dataclass
class Detection:
    label: str
    box: Box2D
    score: float = 1.0
    mask: np.ndarray | None = None  # (H, W) bool, optional


@dataclass
class Segment:
    name: str
    box: Box2D
    mask: np.ndarray  # (H, W) bool
    score: float = 1.0


@dataclass(frozen=True, eq=False)
class FittedSurface:
    """A horizontal surface fitted under detected objects (``interfaces.SurfaceSource``), as a workspace segment
    needs it."""

    name: str
    height: float  # world y of the plane, metres
    mask: np.ndarray  # (H, W) bool: the frame's pixels on the plane
    detections: tuple[int, ...]  # indices of the detections it supports
    score: float  # the highest score among those detections


@dataclass
class Candidate:
    """One place a ranker proposes to go: a workspace (or, for the non-hierarchical baseline, an object)."""

    node_id: str
    name: str
    score: float
    position: tuple[float, float, float]


@dataclass
class Ranking:
    """A ranker's answer: candidates best first, plus what happened while ranking."""

    candidates: list[Candidate]
    ranker: str
    fallback: str | None = None  # why the ranker fell back to another one, if it did
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None


# ---------------------------------------------------------------- what an agent answers (the runner's side of ``Agent``)


@dataclass(frozen=True)
class Rotate:
    degrees: float


@dataclass(frozen=True)
class NavigateTo:
    point: tuple[float, float]  # the approach point on the agent's free-space map
    look_at: tuple[float, float]  # what to face on arrival
    kind: str  # "workspace", "object" (non-hierarchical baseline), "frontier" (VLFM-style baseline) or "explore"
    node_id: str | None = None
    ranking: Ranking | None = None
    path: tuple[tuple[float, float], ...] | None = None  # planned on the agent's observed map; None: the runner plans


Action = Rotate | NavigateTo


@dataclass
class AgentSummary:
    """What an agent reports about the episode since its last ``reset`` (habitat-lab's ``get_metrics`` shape): the
    runner records these beside its own measurements.

    ``timing`` is per stage (``detect``, ``lvlm``, ``segment``, ``graph``, ``rooms``, ``rank``...): the adapter, calls,
    seconds and the counters adapters reported; ``queries`` the deterministic model-use counts drawn from those
    counters (``timing.query_counts``); ``graph`` the paper's dictionary of the agent's scene graph."""

    ranker: str
    graph: dict[str, list[str]]
    queries: dict[str, float] = field(default_factory=dict)
    timing: dict[str, dict[str, Any]] = field(default_factory=dict)
