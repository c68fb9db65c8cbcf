"""The offline environment: a scene, the box renderer and the reachable grid, no simulator.

It keeps the agent on the reachable grid, renders what the camera sees and adds a
ground-truth channel (instance mask, types, furniture-level parents) that only oracle
adapters and the evaluator read.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable, Sequence

from hsgon_local.envs.walking import ResetScene, facing_yaw, walk_plan
from hsgon_local.mapping.grid import ReachableGrid, path_length
from hsgon_local.types import GroundTruth, Intrinsics, Observation, Pose
from hsgon_local.world.render import Frame, Renderer
from hsgon_local.world.scenes import Scene, SceneSet
from hsgon_local.world.truth import SceneTruth

FRAME_CACHE_BYTES = 192 * 2**20  # ~350 frames at 224 x 224: a benchmark scene's shared frames, per worker


class FrameCache:
    """Rendered frames by scene and pose, bounded by the bytes of their arrays (the least recently used go first).

    Rendering is pure, so a pose seen again (the start scan of every episode in a scene, the scans of two rankers
    that chose alike) costs nothing the second time. Cached arrays are read-only: every holder sees one frame."""

    def __init__(self, max_bytes: int = FRAME_CACHE_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError(f"the frame cache's size must be >= 0 bytes, got {max_bytes}")
        self.max_bytes = max_bytes
        self.bytes = 0
        self._frames: OrderedDict[Hashable, Frame] = OrderedDict()

    def __len__(self) -> int:
        return len(self._frames)

    def get(self, key: Hashable) -> Frame | None:
        frame = self._frames.get(key)
        if frame is not None:
            self._frames.move_to_end(key)
        return frame

    def put(self, key: Hashable, frame: Frame) -> None:
        size = _frame_bytes(frame)
        if key in self._frames or size > self.max_bytes:
            return
        for array in (frame.rgb, frame.depth, frame.instance):
            array.flags.writeable = False
        self._frames[key] = frame
        self.bytes += size
        while self.bytes > self.max_bytes:
            self.bytes -= _frame_bytes(self._frames.popitem(last=False)[1])


def _frame_bytes(frame: Frame) -> int:
    return frame.rgb.nbytes + frame.depth.nbytes + frame.instance.nbytes


class OfflineEnvironment(ResetScene):
    """Environment over a SceneSet; rendered frames are kept in a ``FrameCache`` of ``cache_bytes``
    (0: none), across scenes."""

    name = "offline"

    def __init__(self, scenes: SceneSet, intrinsics: Intrinsics | None = None,
                 cache_bytes: int = FRAME_CACHE_BYTES) -> None:
        self.scenes = scenes
        self.intrinsics = intrinsics or Intrinsics()
        self.frames = FrameCache(cache_bytes)
        self._scene: Scene | None = None
        self._pose: Pose | None = None
        self._walked = 0.0
        self.frames_rendered = 0

    # -------------------------------------------------------------- the scene

    def reset(self, scene: str, pose: Pose | None = None) -> Observation:
        if self._scene is None or self._scene.name != scene:
            self._load(self.scenes[scene])
        start = pose or self.scene.agent_start
        self._pose = self._on_grid(start)
        self._walked = 0.0
        self.trajectory: list[tuple[float, float]] = [self._pose.xz]
        self.refusals: list[tuple[tuple[float, float], tuple[float, float]]] = []
        return self.observe()

    def start_pose(self, scene: str) -> Pose:
        return self.scenes[scene].agent_start

    def truth(self) -> SceneTruth:
        """The evaluator's view of the current scene (the agent never gets this)."""
        return SceneTruth.from_scene(self.scene)

    def _load(self, scene: Scene) -> None:
        self._scene = scene
        self.grid = ReachableGrid(scene.reachable, scene.grid_size)
        self.renderer = Renderer(scene, self.intrinsics)
        parents = [scene.furniture_parent(obj) for obj in scene.objects]
        self._truth_ids = [obj.id for obj in scene.objects]
        self._truth_types = [obj.type for obj in scene.objects]
        self._truth_parents = [p.type if p is not None else None for p in parents]

    def _on_grid(self, pose: Pose) -> Pose:
        x, z = self.grid.nearest(pose.x, pose.z)
        return Pose(x, pose.y, z, pose.yaw % 360.0, pose.horizon)

    @property
    def pose(self) -> Pose:
        if self._pose is None:
            raise RuntimeError("call reset(scene) first")
        return self._pose

    # -------------------------------------------------------------- sensing and moving

    def observe(self) -> Observation:
        frame = self._frame(self.pose)
        truth = GroundTruth(frame.instance, self._truth_ids, self._truth_types, self._truth_parents)
        return Observation(frame.rgb, frame.depth, self.pose, self.intrinsics, truth)

    def _frame(self, pose: Pose) -> Frame:
        key = (self.scene.name, round(pose.x, 3), round(pose.z, 3), round(pose.yaw, 3), round(pose.horizon, 3),
               round(pose.y, 3))
        frame = self.frames.get(key)
        if frame is None:
            frame = self.renderer.render(pose)
            self.frames_rendered += 1
            self.frames.put(key, frame)
        return frame

    def rotate(self, degrees: float) -> Observation:
        self._pose = self.pose.with_yaw(self.pose.yaw + degrees)
        return self.observe()

    def look_at(self, x: float, z: float) -> Observation:
        """Turn in place to face a world point (yaw rounded to a whole degree)."""
        yaw = facing_yaw(self.pose, x, z)
        if yaw is not None:
            self._pose = self.pose.with_yaw(float(yaw))
        return self.observe()

    def follow_path(self, path: Sequence[tuple[float, float]], max_metres: float | None = None) -> float:
        """Walk along a grid path (cut after ``max_metres``); returns the metres walked now.

        A step that is not an edge of the reachable grid (onto a point that isn't reachable, or cutting a corner)
        is refused and ends the walk where the agent stands, as AI2-THOR refuses a blocked teleport; the refusal
        is recorded in ``refusals`` (from and to)."""
        if not path:
            return 0.0
        path = walk_plan(path, self.pose.xz, max_metres)
        for k in range(1, len(path)):
            if not self.grid.can_step(path[k - 1], path[k]):
                self.refusals.append((tuple(path[k - 1]), tuple(path[k])))
                path = path[:k]
                break
        walked = path_length([self.pose.xz, *path[1:]]) if len(path) > 1 else 0.0
        end = path[-1]
        self._pose = self._on_grid(self.pose.moved_to(end[0], end[1]))
        self._walked += walked
        self.trajectory.extend(tuple(p) for p in path[1:])
        return walked
