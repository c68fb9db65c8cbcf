"""The library API a robot process calls: frames and poses in, rotate / navigate-to out.

    from hsgon_local.robot import RobotAgent

    robot = RobotAgent.from_config_file("run.toml")        # or RobotAgent(RunConfig), RobotAgent.from_profile()
    robot.reset("mug", free_space=[[0.0, 0.0], [0.25, 0.0], ...], setting="constrained", seed=0)
    while True:
        action = robot.act(rgb, depth, pose, intrinsics)   # HxWx3 uint8, HxW uint16 mm (or float32 m), ...
        if action.kind == "rotate":   turn(action.degrees)
        else:                         drive_to(action.point); face(action.look_at)
        robot.graph(); robot.timings()                     # readable at any time

The free-space map is optional: ``robot.reset("mug")`` builds the agent's own from the depth frames (an occupancy
grid on ``grid_size`` cells, the floor ``camera_height`` below the camera) and each navigate-to then carries the
``path`` it planned. ``robot.update_free_space(points)`` hands it a grown, shrunk or new map at any time (what it
observed stays observed where the cells stay); ``robot.report_blocked()`` says the last navigate-to could not be
finished: the next ``act`` marks the cell not entered occupied and chooses again, never the same goal.

One ``RobotAgent`` is one agent (one episode at a time); two episodes at once need two of them. The
agent never sees simulator truth here: the observation has no ground-truth channel, so the oracle
perception of the default profile can't serve real frames (its error says so) and a robot needs model
perception (``--perception`` / the config file's detector, lvlm and segmenter). What this module refuses,
with a ``RobotInputError`` naming the field: images whose size disagrees with the intrinsics or with each
other, a colour image that is not HxWx3 uint8, a depth image that is not HxW uint16 (millimetres) or float
(metres), depth beyond 20 m (20000 mm; 0 = no reading), non-finite poses or depths in metres, an empty or
non-finite free-space grid, an unknown setting.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import RunConfig, ground_truth_roles
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.mapping.occupancy import DEFAULT_CAMERA_HEIGHT
from hsgon_local.types import Action, Intrinsics, NavigateTo, Observation, Pose, Rotate
from hsgon_local.types.errors import UserError
from hsgon_local.types.geometry import depth_mm_problem, depth_problem
from hsgon_local.types.protocol import SETTINGS, setting_for

MAX_SIDE = 4096  # pixels; the largest frame side the run configuration accepts
MAX_FREE_SPACE_POINTS = 200_000  # grid points; a 110 m x 110 m floor at 0.25 m
MAX_TARGET_CHARS = 200
MAX_COORDINATE_M = 1e4  # metres from the map origin (10 km): anything farther is a unit or frame mistake
GRID_SIZE_RANGE_M = (0.01, 5.0)
DEPTH_MM_TO_M = 0.001


class RobotInputError(UserError, ValueError):
    """A frame, pose, grid or target a robot sent that can't be used; names the field."""


@dataclass(frozen=True)
class RobotAction:
    """What the robot should do next: ``kind`` is ``rotate`` (``degrees``, positive = yaw increasing) or
    ``navigate_to`` (``point`` on the free-space grid, then face ``look_at``; ``goal`` says why)."""

    kind: str
    degrees: float | None = None
    point: tuple[float, float] | None = None
    look_at: tuple[float, float] | None = None
    goal: str | None = None  # "workspace", "object" or "explore"
    node_id: str | None = None
    node_name: str | None = None
    path: tuple[tuple[float, float], ...] | None = None  # an agent without a given map: the way it planned there

    def to_json(self) -> dict[str, Any]:
        if self.kind == "rotate":
            return {"action": "rotate", "degrees": self.degrees}
        answer = {"action": "navigate_to", "point": list(self.point or ()), "look_at": list(self.look_at or ()),
                  "goal": self.goal, "node_id": self.node_id, "node_name": self.node_name}
        if self.path is not None:  # only without a given map: answers on a given map stay as they were
            answer["path"] = [list(p) for p in self.path]
        return answer


def robot_action(action: Action) -> RobotAction:
    if isinstance(action, Rotate):
        return RobotAction("rotate", degrees=float(action.degrees))
    assert isinstance(action, NavigateTo)
    best = action.ranking.best if action.ranking is not None else None
    name = best.name if best is not None and best.node_id == action.node_id else None
    return RobotAction("navigate_to", point=(float(action.point[0]), float(action.point[1])),
                       look_at=(float(action.look_at[0]), float(action.look_at[1])), goal=action.kind,
                       node_id=action.node_id, node_name=name,
                       path=None if action.path is None else tuple((float(x), float(z)) for x, z in action.path))


# ---------------------------------------------------------------- input checks


def _finite(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise RobotInputError(f"{field} must be a number, got {str(value)[:40]!r}")
    if not math.isfinite(float(value)):
        raise RobotInputError(f"{field} must be a finite number, got {value!r}")
    return float(value)


def as_whole(value: Any, field: str, low: int, high: int, unit: str = "") -> int:
    """A whole number in [low, high]: a Python or numpy integer (``np.int64(3)``), never a bool or a float."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise RobotInputError(f"{field} must be a whole number{unit} in {low}..{high}, got {str(value)[:40]!r}")
    return int(value)


VFOV_AGREEMENT_DEG = 0.5  # vfov_deg and fy given together must describe the same camera to this much


def as_pose(pose: Pose | Mapping[str, Any], field: str = "pose") -> Pose:
    """A ``Pose`` or a mapping with x, y, z (metres) and optional yaw, horizon (degrees)."""
    if isinstance(pose, Pose):
        values = pose.to_dict()
    elif isinstance(pose, Mapping):
        values = dict(pose)
    else:
        raise RobotInputError(f"{field} must be an object with x, y, z[, yaw, horizon], got {type(pose).__name__}")
    missing = [k for k in ("x", "y", "z") if k not in values]
    if missing:
        raise RobotInputError(f"{', '.join(f'{field}.{k}' for k in missing)} missing: {field} needs x, y, z in metres")
    unknown = sorted(set(values) - {"x", "y", "z", "yaw", "horizon"})
    if unknown:
        raise RobotInputError(f"{field}.{unknown[0][:40]} is not a pose field; a pose takes x, y, z, yaw, horizon")
    x, y, z = (_finite(values[k], f"{field}.{k}") for k in ("x", "y", "z"))
    yaw = _finite(values.get("yaw", 0.0), f"{field}.yaw")
    horizon = _finite(values.get("horizon", 0.0), f"{field}.horizon")
    if max(abs(x), abs(y), abs(z)) > MAX_COORDINATE_M:
        raise RobotInputError(f"{field} lies more than 10 km from the origin; give metres in the map frame")
    if not -90.0 <= horizon <= 90.0:
        raise RobotInputError(f"{field}.horizon must be in [-90, 90] degrees, got {horizon}")
    return Pose(x, y, z, yaw % 360.0, horizon)


def as_intrinsics(intrinsics: Intrinsics | Mapping[str, Any], field: str = "intrinsics") -> Intrinsics:
    """An ``Intrinsics`` or a mapping with width, height and vfov_deg (or fy, the focal length in pixels)."""
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if not isinstance(intrinsics, Mapping):
        raise RobotInputError(f"{field} must be an object with width, height and vfov_deg (or fy)")
    width, height = (as_whole(intrinsics.get(key), f"{field}.{key}", 16, MAX_SIDE, " of pixels")
                     for key in ("width", "height"))
    vfov = _finite(intrinsics["vfov_deg"], f"{field}.vfov_deg") if "vfov_deg" in intrinsics else None
    if "fy" in intrinsics:
        fy = _finite(intrinsics["fy"], f"{field}.fy")
        if fy <= 0:
            raise RobotInputError(f"{field}.fy must be positive pixels, got {fy}")
        from_fy = math.degrees(2.0 * math.atan(height / 2.0 / fy))
        if vfov is not None and abs(vfov - from_fy) > VFOV_AGREEMENT_DEG:
            raise RobotInputError(f"{field}.vfov_deg {vfov:g} and {field}.fy {fy:g} disagree: fy {fy:g} px over a height of "
                                  f"{height} px is a {from_fy:.1f} degree field of view; give one of them")
        vfov = from_fy if vfov is None else vfov
    if vfov is None:
        raise RobotInputError(f"{field}.vfov_deg missing: {field} needs vfov_deg (or fy, the focal length in pixels)")
    if not 1.0 <= vfov < 179.0:
        raise RobotInputError(f"{field}.vfov_deg must be in [1, 179) degrees, got {vfov}")
    return Intrinsics(width, height, vfov)


def as_rgb(rgb: Any, intrinsics: Intrinsics, field: str = "rgb") -> np.ndarray:
    array = np.asarray(rgb)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise RobotInputError(f"{field} must be an HxWx3 uint8 image, got {array.dtype} of shape {array.shape}")
    _check_size(array.shape[:2], intrinsics, field)
    return np.ascontiguousarray(array)


def as_depth(depth: Any, intrinsics: Intrinsics, field: str = "depth") -> np.ndarray:
    """Metres as float32: uint16 is millimetres (0 = no reading), a float image is metres already."""
    array = np.asarray(depth)
    if array.ndim != 2:
        raise RobotInputError(f"{field} must be an HxW image, got shape {array.shape}")
    _check_size(array.shape, intrinsics, field)
    if array.dtype == np.uint16:
        problem = depth_mm_problem(array)
        if problem is not None:
            raise RobotInputError(f"{field} {problem}")
        return (array.astype(np.float32) * np.float32(DEPTH_MM_TO_M)).astype(np.float32)
    if array.dtype.kind != "f":
        raise RobotInputError(f"{field} must be uint16 millimetres or float metres, got {array.dtype}")
    metres = array.astype(np.float32)
    problem = depth_problem(metres)
    if problem is not None:
        raise RobotInputError(f"{field} {problem}")
    return metres


def _check_size(shape: Sequence[int], intrinsics: Intrinsics, field: str) -> None:
    if tuple(shape) != (intrinsics.height, intrinsics.width):
        raise RobotInputError(f"{field} is {shape[1]}x{shape[0]} pixels but the intrinsics say "
                              f"{intrinsics.width}x{intrinsics.height}")


def as_grid(free_space: Any, grid_size: float = 0.25, field: str = "free_space") -> ReachableGrid:
    """The free-space map: (N, 2) x, z points of reachable cells, ``grid_size`` metres apart."""
    size = _finite(grid_size, "grid_size")
    if not GRID_SIZE_RANGE_M[0] <= size <= GRID_SIZE_RANGE_M[1]:
        raise RobotInputError(f"grid_size must be {GRID_SIZE_RANGE_M[0]:g}..{GRID_SIZE_RANGE_M[1]:g} metres, got {size}")
    try:  # no dtype: numbers stay numbers, and strings ("1.5") or mixed lists show as a non-numeric dtype
        points = np.asarray(free_space)
    except (TypeError, ValueError):
        raise RobotInputError(f"{field} must be a list of [x, z] points in metres") from None
    if points.size and points.dtype.kind not in "iuf":
        raise RobotInputError(f"{field} must hold numbers (metres), not {_kind_words(points)}; e.g. [[0.0, 0.25], ...]")
    points = points.astype(float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise RobotInputError(f"{field} must be a non-empty list of [x, z] points, got shape {points.shape}")
    if len(points) > MAX_FREE_SPACE_POINTS:
        raise RobotInputError(f"{field} has {len(points)} points, more than {MAX_FREE_SPACE_POINTS}; "
                              "send a coarser grid")
    if not np.isfinite(points).all() or np.abs(points).max() > MAX_COORDINATE_M:
        raise RobotInputError(f"{field} holds non-finite or far-off (> 10 km) points")
    return ReachableGrid(points, size)


def _kind_words(points: np.ndarray) -> str:
    return {"U": "strings", "S": "bytes", "b": "booleans", "O": "mixed or nested values"}.get(points.dtype.kind,
                                                                                              str(points.dtype))


def as_seed(seed: Any, field: str = "seed") -> int:
    return as_whole(seed, field, 0, 2**32 - 1)


def as_target(target: Any, field: str = "target") -> str:
    if not isinstance(target, str) or not target.strip():
        raise RobotInputError(f"{field} must be a non-empty object name such as \"mug\"")
    if len(target) > MAX_TARGET_CHARS:
        raise RobotInputError(f"{field} is {len(target)} characters long; at most {MAX_TARGET_CHARS}")
    return target.strip()


def as_setting(setting: Any, field: str = "setting") -> str:
    if setting not in SETTINGS:
        raise RobotInputError(f"{field} must be one of {', '.join(SETTINGS)}, got {str(setting)[:40]!r}")
    return str(setting)


# ---------------------------------------------------------------- the agent


class RobotAgent:
    """One HSG-ON agent behind a robot's inputs. Thread-safe: calls are serialised by a lock."""

    def __init__(self, config: RunConfig, backend: Any = None, text_encoder: Any = None) -> None:
        from hsgon_local.agent.assembly import make_agent, make_backend

        self.config = config.validated()
        self.backend = backend or make_backend(self.config, text_encoder=text_encoder)
        self.agent: HSGONAgent = make_agent(self.backend)
        self.setting = self.config.protocol.setting
        self.steps = 0
        self._lock = threading.RLock()
        self._started = False
        self._last_navigate = False

    @classmethod
    def from_config_file(cls, path: str | Path) -> RobotAgent:
        from hsgon_local.config.toml_io import load_config_file

        return cls(load_config_file(path))

    @classmethod
    def from_profile(cls, backend: str = "local", ranker: str = "semantic", perception: str = "oracle",
                     **options: Any) -> RobotAgent:
        from hsgon_local.config.run_config import make_run_config

        return cls(make_run_config(backend, ranker, perception, **options))

    def reset(self, target: str, free_space: Any = None, setting: str | None = None, seed: int = 0,
              grid_size: float = 0.25, camera_height: float | None = None) -> None:
        """A new episode: the target's name, the free-space map, the setting and a seed.

        Without ``free_space`` the agent builds its own map from the depth frames (an occupancy grid on
        ``grid_size`` cells, the floor ``camera_height`` metres below the camera: default AI2-THOR's 1.576 m) and
        each ``navigate_to`` answer carries the ``path`` it planned on it."""
        target = as_target(target)
        grid = as_grid(free_space, grid_size) if free_space is not None else None
        size = _finite(grid_size, "grid_size")
        if not 0.01 <= size <= 5.0:
            raise RobotInputError(f"grid_size must be 0.01..5 metres, got {size}")
        height = DEFAULT_CAMERA_HEIGHT if camera_height is None else _finite(camera_height, "camera_height")
        if not 0.05 <= height <= 5.0:
            raise RobotInputError(f"camera_height must be 0.05..5 metres above the floor, got {height}")
        name = as_setting(setting or self.config.protocol.setting)
        seed = as_seed(seed)
        with self._lock:
            movement = setting_for(name, self.config.protocol.constrained_rule)
            self.agent.reset(target, grid, setting=movement, seed=seed, grid_size=size, camera_height=height)
            self.setting, self.steps, self._started = name, 0, True
            self._last_navigate = False

    def report_blocked(self) -> None:
        """The robot could not finish the last ``navigate_to``: the agent marks the first cell of the way it did not
        enter as occupied and, at the next frame, chooses again at once, never the same goal point."""
        with self._lock:
            self._require_started()
            self.check_blocked()
            self.agent.report_blocked()
            self._last_navigate = False

    def check_blocked(self) -> None:
        """Refuse a ``blocked`` report that has no move to block (``report_blocked``'s check, nothing changed)."""
        if not (self._started and self._last_navigate):
            raise RobotInputError("blocked: the last answer was not a navigate_to, so no move can be blocked")

    def update_free_space(self, free_space: Any, grid_size: float | None = None) -> None:
        """A new free-space map (the robot's occupancy map grew, shrank or was replaced): later decisions plan on
        it, and what the agent observed of the old map stays observed where the new one has the same cell."""
        with self._lock:
            self._require_started()
            grid = as_grid(free_space, self.agent.grid.grid_size if grid_size is None else grid_size)
            self.agent.update_free_space(grid.points, grid.grid_size)

    def act(self, rgb: Any, depth: Any, pose: Pose | Mapping[str, Any],
            intrinsics: Intrinsics | Mapping[str, Any]) -> RobotAction:
        """One frame in (colour, depth, the agent's pose, the camera), the next action out."""
        return self.act_on(self.frame(rgb, depth, pose, intrinsics))

    def frame(self, rgb: Any, depth: Any, pose: Pose | Mapping[str, Any],
              intrinsics: Intrinsics | Mapping[str, Any]) -> Observation:
        """The checked observation of one frame, nothing changed: a caller applying other inputs with a frame
        (``hsgon serve``'s map and ``blocked``) checks the frame first, so a bad frame changes nothing."""
        oracle = ground_truth_roles(self.config)
        if oracle:  # checked before the frame: a robot's frames have no ground-truth channel
            raise RobotInputError(
                f"this RobotAgent's {', '.join(oracle)} read{'s' if len(oracle) == 1 else ''} the simulator's ground truth "
                "(oracle perception), which a robot's frames don't carry: build it with model perception, "
                "RobotAgent.from_profile(perception=\"models\") or a config file from `hsgon config show --perception "
                "models --toml` (act_on takes simulated observations that carry ground truth)")
        camera = as_intrinsics(intrinsics)
        return Observation(as_rgb(rgb, camera), as_depth(depth, camera), as_pose(pose), camera)

    def act_on(self, observation: Observation) -> RobotAction:
        """``act`` for an already-built observation (its ground-truth channel, if any, is the caller's)."""
        if not isinstance(observation, Observation):
            raise RobotInputError(f"act_on takes an Observation (hsgon_local.types), got {type(observation).__name__}; "
                                  "for arrays, a pose and intrinsics use act(rgb, depth, pose, intrinsics)")
        with self._lock:
            self._require_started()
            action = robot_action(self.agent.act(observation))
            self.steps += 1
            self._last_navigate = action.kind == "navigate_to"
            return action

    def graph(self) -> dict[str, Any]:
        """The global hierarchical scene graph so far: workspaces, objects, positions, views."""
        with self._lock:
            return self.agent.graph.to_json() if self._started else {"room": "room", "workspaces": [], "objects": []}

    def timings(self) -> dict[str, Any]:
        """Per stage (detect, lvlm, segment, graph, rank): calls, seconds and counters since ``reset``."""
        with self._lock:
            totals = {stage: t.to_dict() for stage, t in self.agent.timer.totals().items()}
            return {"frames": self.steps, "stages": totals}

    def _require_started(self) -> None:
        if not self._started:
            raise RobotInputError("no episode: call reset(target, free_space, ...) first")


# ---------------------------------------------------------------- frames as PNG (recorded sequences, HTTP)


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres to 16-bit millimetres (0 = no reading; beyond 65.535 m saturates)."""
    metres = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(metres * 1000.0), 0, 65535).astype(np.uint16)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an HxWx3 uint8 colour image or an HxW uint16 depth image (millimetres)."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG")
    return buffer.getvalue()


def decode_png(data: bytes, field: str, depth: bool) -> np.ndarray:
    """An image from PNG bytes, its size checked from the header before any pixel is decoded."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        image = Image.open(io.BytesIO(data))
        width, height = image.size
        if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
            raise RobotInputError(f"{field} is {width}x{height} pixels; at most {MAX_SIDE}x{MAX_SIDE}")
        if image.format != "PNG":
            raise RobotInputError(f"{field} must be a PNG image, got {image.format}")
        image.load()
    except RobotInputError:
        raise
    except Image.DecompressionBombError:  # declared far beyond MAX_SIDE: refused from the header, nothing decoded
        raise RobotInputError(f"{field} declares an image far larger than {MAX_SIDE}x{MAX_SIDE} pixels") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise RobotInputError(f"{field} is not a readable PNG image ({str(exc)[:80]})") from None
    if depth:
        if image.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise RobotInputError(f"{field} must be a 16-bit greyscale PNG in millimetres, got mode {image.mode}")
        array = np.asarray(image)
        if array.min(initial=0) < 0:
            raise RobotInputError(f"{field} holds negative values; uint16 depth is millimetres, 0 for no reading")
        problem = depth_mm_problem(array)
        if problem is not None:
            raise RobotInputError(f"{field} {problem}")
        return array.astype(np.uint16)
    if image.mode != "RGB":
        raise RobotInputError(f"{field} must be an 8-bit RGB PNG, got mode {image.mode}")
    return np.asarray(image, dtype=np.uint8)
