"""The paper's simulator, live: an ``Environment`` over a running AI2-THOR (``ai2thor==5.0.0``).

It drives ``ai2thor.controller.Controller``: real frames, metric depth and instance masks, the
simulator's own reachable grid and its own idea of where the agent stands after every action. The
ground-truth channel and the evaluator's ``SceneTruth`` come from the live object metadata, with the
same furniture-level parents as the offline world (the scene is built by ``scene_from_ai2thor_metadata``).

Two ways to reach Unity: let ai2thor start a build (downloaded, the user's ``--thor-build``, or
``CloudRendering``), or attach (``--thor-attach``): the controller listens on 127.0.0.1:PORT and
waits for a Unity editor or player the user started, as in ai2thor's editor workflow.

It refuses to guess: no silent fallback to the offline world when Unity can't start, no
``ChangeFOV`` after start (5.0 mis-renders depth after it), no moves the simulator refused counted as
walked. Failures that the user can fix (ai2thor missing, no display or Vulkan, no build offline,
nothing attached) raise ``Ai2ThorError`` with one line that names what to install or set.
"""

from __future__ import annotations

import math
import re
import socket
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.envs.walking import ResetScene, facing_yaw, walk_plan
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import GroundTruth, Intrinsics, Observation, Pose
from hsgon_local.types.errors import UserError, missing_extra
from hsgon_local.world.scenes import Scene, SceneError, largest_component, scene_from_ai2thor_metadata
from hsgon_local.world.truth import SceneTruth

PLATFORMS = ("CloudRendering", "Linux64", "OSXIntel64")
DEFAULT_ATTACH_PORT = 8200  # the port ai2thor's Unity editor workflow connects to
SHELL_TYPES = frozenset({"Floor"})  # drawn as the room shell (-1), as in the offline world
_COMMIT_ID = re.compile(r"^[0-9a-f]{40}$")


class Ai2ThorError(UserError):
    """AI2-THOR can't run as asked; the message names the option or package that fixes it."""


@dataclass(frozen=True)
class Ai2ThorOptions:
    """How to reach and set up AI2-THOR (the ``--thor-*`` options)."""

    platform: str | None = None  # None: ai2thor's default (X11 on Linux); "CloudRendering": headless Vulkan
    build: str | None = None  # a local Unity executable or a 40-hex ai2thor commit id; None: the package's own
    attach: bool = False  # wait for a Unity editor/player to connect instead of starting one
    port: int | None = None  # attach: where to listen (default 8200); else None lets the OS pick
    host: str = "127.0.0.1"
    width: int = 224
    height: int = 224
    fov: float = 90.0  # vertical, degrees; set at initialisation
    grid_size: float = 0.25
    snap_to_grid: bool = False  # True makes AI2-THOR refuse our 30° scan turns and diagonal moves
    start_timeout: float = 300.0  # seconds to wait for Unity to start or attach
    action_timeout: float = 100.0  # seconds to wait for one action's answer

    def __post_init__(self) -> None:
        if self.platform is not None and self.platform not in PLATFORMS:
            raise Ai2ThorError(f"--thor-platform {self.platform!r} is not an ai2thor platform; "
                               f"use one of {', '.join(PLATFORMS)}")
        if self.build is not None and not (_COMMIT_ID.match(self.build) or Path(self.build).is_file()):
            raise Ai2ThorError(f"--thor-build {self.build!r} is neither an existing Unity executable nor a 40-hex "
                               "ai2thor commit id")
        if self.attach and (self.build is not None or self.platform is not None):
            raise Ai2ThorError("--thor-attach connects to a Unity you started: drop --thor-build/--thor-platform")
        if self.port is not None and not (isinstance(self.port, int) and 1 <= self.port <= 65535):
            raise Ai2ThorError(f"--thor-port must be a TCP port in 1..65535, got {self.port!r}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise Ai2ThorError(f"--width/--height must be in 16..4096 pixels, got {self.width}x{self.height}")
        if not 1.0 <= self.fov < 179.0:
            raise Ai2ThorError(f"--fov must be in [1, 179) degrees, got {self.fov}")
        if not 0.05 <= self.grid_size <= 1.0:
            raise Ai2ThorError(f"the AI2-THOR grid size must be in 0.05..1.0 m, got {self.grid_size}")
        if not (self.start_timeout > 0 and self.action_timeout > 0):  # also refuses NaN
            raise Ai2ThorError(f"--thor-timeout must be positive seconds, got {self.start_timeout} "
                               f"(action timeout {self.action_timeout})")

    @property
    def listen_port(self) -> int:
        return self.port if self.port is not None else (DEFAULT_ATTACH_PORT if self.attach else 0)

    def controller_arguments(self) -> dict[str, Any]:
        """``Controller(...)`` keyword arguments, except the classes that need ai2thor imported."""
        arguments: dict[str, Any] = {
            "width": self.width,
            "height": self.height,
            "host": self.host,
            "port": self.listen_port,
            "server_timeout": self.action_timeout,
            "server_start_timeout": self.start_timeout,
            # Initialize parameters: the depth and masks the agent and the evaluator read, the FOV at
            # initialisation (a later ChangeFOV mis-renders depth in 5.0), the grid the planner uses.
            "renderDepthImage": True,
            "renderInstanceSegmentation": True,
            "fieldOfView": self.fov,
            "gridSize": self.grid_size,
            "snapToGrid": self.snap_to_grid,
        }
        if self.attach:
            arguments["start_unity"] = False
        elif self.build is not None and _COMMIT_ID.match(self.build):
            arguments["commit_id"] = self.build
        elif self.build is not None:
            arguments["local_executable_path"] = str(Path(self.build).resolve())
        return arguments


@dataclass(frozen=True)
class ActionFailure:
    """An action AI2-THOR refused (``lastActionSuccess`` false), and where the agent really is after it."""

    action: str
    arguments: dict[str, Any]
    message: str
    pose: Pose


def start_controller(options: Ai2ThorOptions, scene: str | dict[str, Any]) -> Any:
    """A started ``ai2thor.controller.Controller`` showing ``scene``; user-fixable failures as one line."""
    try:
        import ai2thor.controller
        import ai2thor.platform
        import ai2thor.wsgi_server
    except ImportError as exc:
        raise missing_extra("ai2thor", "ai2thor", "the AI2-THOR environment (--env ai2thor)") from exc
    arguments = options.controller_arguments()
    if options.attach:
        arguments["server_class"] = ai2thor.wsgi_server.WsgiServer  # Unity connects to us over HTTP
    if options.platform is not None:
        arguments["platform"] = ai2thor.platform.STR_PLATFORM_MAP[options.platform]
    if options.listen_port:
        _check_port_free(options)
    try:
        return ai2thor.controller.Controller(scene=scene, **arguments)
    except SystemExit as exc:  # werkzeug's make_server exits the process when the port is taken (a race)
        raise _os_error(options, OSError(98, "address in use")) from exc
    except TimeoutError as exc:
        raise _start_timeout(options) from exc
    except OSError as exc:  # the port is taken, or the build can't be executed
        raise _os_error(options, exc) from exc
    except Exception as exc:  # ai2thor raises bare Exception/ValueError for build and platform problems
        raise _translate_start_error(options, exc) from exc


def _check_port_free(options: Ai2ThorOptions) -> None:
    """Fail with the option's name before ai2thor starts (werkzeug would print and exit instead)."""
    with socket.socket() as probe:
        try:
            probe.bind((options.host, options.listen_port))
        except OSError as exc:
            raise _os_error(options, exc) from None


def _start_timeout(options: Ai2ThorOptions) -> Ai2ThorError:
    if options.attach:
        where = f"{options.host}:{options.listen_port}"
        return Ai2ThorError(f"no Unity connected to {where} within {options.start_timeout:.0f} s (--thor-attach): "
                            "start the AI2-THOR editor or player pointed at that port (--thor-port)")
    return Ai2ThorError(f"AI2-THOR did not start within {options.start_timeout:.0f} s: check the display/Vulkan driver "
                        "(--thor-platform CloudRendering needs libvulkan1) or use --thor-attach")


def _os_error(options: Ai2ThorOptions, exc: OSError) -> Ai2ThorError:
    if exc.errno in (98, 48, 10048):  # address in use (Linux, macOS, Windows)
        return Ai2ThorError(f"--thor-port {options.listen_port}: {options.host}:{options.listen_port} is already in use; "
                            "pick a free port")
    return Ai2ThorError(f"AI2-THOR could not start ({exc}); check --thor-build")


def _translate_start_error(options: Ai2ThorOptions, exc: Exception) -> Exception:
    text = str(exc)
    first_line = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    if "Invalid commit_id" in text or "No build exists" in text:
        return Ai2ThorError(f"no AI2-THOR Unity build is available here and none can be downloaded ({first_line}): "
                            "pass --thor-build PATH to a build you have, --thor-attach to use a running editor/player, "
                            "or run once with network access to fetch it")
    if "failed validation" in text or "X display" in text or "Vulkan" in text:
        return Ai2ThorError(f"AI2-THOR can't render here ({_validation_reason(text)}): run under an X server "
                            "(set DISPLAY), or install libvulkan1 and pass --thor-platform CloudRendering")
    if "not contained in build" in text:
        return Ai2ThorError(f"{first_line} (`hsgon scenes list` names the iTHOR rooms; a ProcTHOR house needs --house)")
    return exc  # anything else is a bug or an unknown ai2thor failure: keep its traceback


def _validation_reason(text: str) -> str:
    reasons = [part.strip() for part in re.findall(r"errors: ([^\n]+)", text)]
    return "; ".join(reasons) or text.strip().splitlines()[-1]


class Ai2ThorEnvironment(ResetScene):
    """``Environment`` and ``GroundTruthSource`` over a live AI2-THOR controller.

    The controller starts at the first ``reset`` (or ``start_pose``/``load``), showing that scene, so
    building the object costs nothing and a bad setup fails where the user asked for a scene.
    ``houses`` names ProcTHOR house dicts that ``reset(name)`` loads with ``CreateHouse``.
    ``controller_factory`` replaces ``start_controller`` (tests; a pool of controllers).
    """

    name = "ai2thor"

    def __init__(
        self,
        options: Ai2ThorOptions | None = None,
        houses: Mapping[str, dict[str, Any]] | None = None,
        controller_factory: Any = None,
    ) -> None:
        self.options = options or Ai2ThorOptions()
        self.houses = dict(houses or {})
        self._factory = controller_factory or start_controller
        self._controller: Any = None
        self._scene: Scene | None = None
        self._grid: ReachableGrid | None = None
        self._reachable_raw: list[Any] = []
        self._fresh = False  # the controller shows the scene just as reset left it: no need to reset again
        self._starts: dict[str, Pose] = {}
        self._truth_lists: tuple[list[str], list[str], list[str | None]] = ([], [], [])
        self._walked = 0.0
        self.failures: list[ActionFailure] = []
        self.trajectory: list[tuple[float, float]] = []
        self.intrinsics = Intrinsics(self.options.width, self.options.height, self.options.fov)

    # -------------------------------------------------------------- lifecycle

    @property
    def controller(self) -> Any:
        if self._controller is None:
            raise RuntimeError("call reset(scene) first: the controller starts with the first scene")
        return self._controller

    def close(self) -> None:
        """Stop the controller and free its port (ai2thor 5.0's WsgiServer.stop leaves the socket open)."""
        controller, self._controller = self._controller, None
        if controller is None:
            return
        server = getattr(controller, "server", None)
        try:
            controller.stop()
        finally:
            _close_wsgi_socket(server)

    def __enter__(self) -> Ai2ThorEnvironment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------- the scene

    def load(self, scene: str) -> Scene:
        """Show ``scene`` in the simulator at its default state and read it: objects, grid, start."""
        target = self.houses.get(scene, scene)
        if self._controller is None:
            self._controller = self._factory(self.options, target)
        else:
            try:
                self._controller.reset(target)
            except ValueError as exc:  # ai2thor: "Scene 'X' not contained in build ..."
                raise _translate_start_error(self.options, exc) from exc
        reachable = self._step("GetReachablePositions")
        if not reachable.metadata["lastActionSuccess"]:
            raise Ai2ThorError(f"GetReachablePositions failed in {scene}: {reachable.metadata.get('errorMessage')}")
        self._reachable_raw = list(reachable.metadata["actionReturn"] or [])
        self._scene = self._scene_from(self.controller.last_event.metadata, scene)
        self._grid = ReachableGrid(self._scene.reachable, self._scene.grid_size)
        self._truth_lists = _truth_lists(self._scene)
        self._starts[scene] = self._scene.agent_start
        self._fresh = True
        return self._scene

    def _scene_from(self, metadata: Mapping[str, Any], name: str) -> Scene:
        try:
            scene = scene_from_ai2thor_metadata(metadata, self._reachable_raw, scene_name=name,
                                                source=f"<live AI2-THOR {name}>")
        except SceneError as exc:
            raise Ai2ThorError(f"AI2-THOR's metadata for {name} can't be used: {exc}") from exc
        grid = self.options.grid_size
        if abs(grid - scene.grid_size) > 1e-9:  # the metadata parser assumes 0.25 m: redo the grid at ours
            points = np.array([(p["x"], p["z"]) for p in self._reachable_raw], dtype=float)
            scene = replace(scene, reachable=largest_component(np.unique(np.round(points / grid) * grid, axis=0), grid),
                            grid_size=grid)
        return scene

    def reset(self, scene: str, pose: Pose | None = None) -> Observation:
        if not (self._fresh and self._scene is not None and self._scene.name == scene):
            self.load(scene)
        self._fresh = False
        self.failures = []
        self._walked = 0.0
        if pose is not None:
            self._teleport_to(pose)
        self.trajectory = [self.pose.xz]
        return self.observe()

    def _teleport_to(self, pose: Pose) -> None:
        x, z = self.grid.nearest(pose.x, pose.z)  # the same snap as the offline world
        y = pose.y if math.isfinite(pose.y) else self.pose.y
        event = self._step("TeleportFull", **_teleport_arguments(x, y, z, pose.yaw % 360.0, pose.horizon))
        if not event.metadata["lastActionSuccess"]:
            raise Ai2ThorError(f"AI2-THOR refused the start pose x={x:.2f} z={z:.2f} in {self.scene.name}: "
                               f"{event.metadata.get('errorMessage') or 'no reason given'}; pick another --pose")

    def start_pose(self, scene: str) -> Pose:
        if scene not in self._starts:
            self.load(scene)
        return self._starts[scene]

    def truth(self) -> SceneTruth:
        """The evaluator's view, from the object metadata the simulator reports now."""
        return SceneTruth.from_scene(self._scene_from(self.controller.last_event.metadata, self.scene.name))

    @property
    def scenes(self) -> Mapping[str, Scene]:
        """Scenes by name, read live (loading one shows it in the simulator): for runners that still look
        a scene up by name before ``reset``."""
        return _LiveScenes(self)

    @property
    def grid(self) -> ReachableGrid:
        if self._grid is None:
            raise RuntimeError("call reset(scene) first")
        return self._grid

    @property
    def pose(self) -> Pose:
        return _pose_of(self.controller.last_event.metadata)

    @property
    def reported_reachable(self) -> list[dict[str, float]]:
        """What GetReachablePositions returned for the loaded scene, every point (not just the largest part)."""
        return [dict(p) for p in self._reachable_raw]

    @property
    def last_failure(self) -> ActionFailure | None:
        return self.failures[-1] if self.failures else None

    # -------------------------------------------------------------- sensing

    def observe(self) -> Observation:
        event = self.controller.last_event
        if event.frame is None or event.depth_frame is None:
            raise Ai2ThorError("AI2-THOR sent no RGB or depth frame: it must run with renderDepthImage "
                               "(a Unity build older than 5.0, or one started elsewhere without it?)")
        rgb = np.ascontiguousarray(event.frame[:, :, :3], dtype=np.uint8)
        depth = np.array(event.depth_frame, dtype=np.float32)  # metres (the server's default depth format)
        height, width = depth.shape
        intrinsics = Intrinsics(width, height, self.options.fov)
        return Observation(rgb, depth, _pose_of(event.metadata), intrinsics, self._ground_truth(event, (height, width)))

    def _ground_truth(self, event: Any, shape: tuple[int, int]) -> GroundTruth:
        """The instance mask as indices into the scene's objects (from ``event.instance_masks``), -1 for
        the room shell and for anything the metadata doesn't list."""
        ids, types, parents = self._truth_lists
        index = {object_id: i for i, object_id in enumerate(ids) if types[i] not in SHELL_TYPES}
        instance = np.full(shape, -1, dtype=np.int32)
        for object_id, mask in (event.instance_masks or {}).items():
            i = index.get(object_id)
            if i is not None:
                instance[mask] = i
        return GroundTruth(instance, list(ids), list(types), list(parents))

    # -------------------------------------------------------------- moving

    def rotate(self, degrees: float) -> Observation:
        if abs(degrees) > 1e-9:
            action = "RotateRight" if degrees > 0 else "RotateLeft"  # yaw grows clockwise seen from above
            self._act(action, degrees=abs(float(degrees)))
        return self.observe()

    def look_at(self, x: float, z: float) -> Observation:
        """Turn in place (one RotateRight/RotateLeft) to face a world point, yaw rounded to a degree as offline."""
        pose = self.pose
        yaw = facing_yaw(pose, x, z)
        if yaw is not None:
            return self.rotate((yaw - pose.yaw + 180.0) % 360.0 - 180.0)
        return self.observe()

    def follow_path(self, path: Sequence[tuple[float, float]], max_metres: float | None = None) -> float:
        """Walk a grid path, one ``TeleportFull`` per grid point, keeping yaw and horizon; the metres walked now.

        Why teleports and not MoveAhead/Rotate: the planner's path is 8-connected (diagonal steps of
        0.354 m) and the offline world keeps the heading while walking. MoveAhead would have to turn to
        every segment first (extra turns and frames the offline world doesn't have, and diagonal moves
        that snapToGrid forbids), so the two worlds would decide from different views. Every point of
        the path is one AI2-THOR itself reported reachable, and TeleportFull still collision-checks each
        one. The distance is summed from the positions the simulator reports after each step; a refused
        step (``lastActionSuccess`` false) ends the walk where the simulator says the agent is, and is
        recorded in ``failures``.
        """
        if not path:
            return 0.0
        path = walk_plan(path, self.pose.xz, max_metres)
        walked = 0.0
        for x, z in path[1:]:
            before = self.pose
            event = self._act("TeleportFull", **_teleport_arguments(x, before.y, z, before.yaw, before.horizon))
            after = self.pose
            walked += math.hypot(after.x - before.x, after.z - before.z)
            if after.xz != self.trajectory[-1]:
                self.trajectory.append(after.xz)
            if not event.metadata["lastActionSuccess"]:
                break
        self._walked += walked
        return walked

    def _act(self, action: str, **arguments: Any) -> Any:
        """One agent action; a refusal is recorded (the simulator's pose stays the truth)."""
        event = self._step(action, **arguments)
        if not event.metadata["lastActionSuccess"]:
            message = event.metadata.get("errorMessage") or "no reason given"
            self.failures.append(ActionFailure(action, arguments, str(message), _pose_of(event.metadata)))
        return event

    def _step(self, action: str, **arguments: Any) -> Any:
        self._fresh = False
        try:
            return self.controller.step(action=action, **arguments)
        except TimeoutError as exc:
            raise Ai2ThorError(f"AI2-THOR did not answer {action} within {self.options.action_timeout:.0f} s "
                               "(Unity crashed or the attached editor was paused)") from exc


class _LiveScenes(Mapping[str, Scene]):
    def __init__(self, env: Ai2ThorEnvironment) -> None:
        self._env = env

    def __getitem__(self, name: str) -> Scene:
        if self._env._scene is not None and self._env._scene.name == name:
            return self._env._scene
        return self._env.load(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._env._starts)

    def __len__(self) -> int:
        return len(self._env._starts)


def _truth_lists(scene: Scene) -> tuple[list[str], list[str], list[str | None]]:
    """Object ids, types and furniture-level parent types, in scene order (as the offline world)."""
    parents = [scene.furniture_parent(obj) for obj in scene.objects]
    return ([o.id for o in scene.objects], [o.type for o in scene.objects],
            [p.type if p is not None else None for p in parents])


def _teleport_arguments(x: float, y: float, z: float, yaw: float, horizon: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "rotation": {"x": 0.0, "y": yaw, "z": 0.0},
            "horizon": horizon, "standing": True}


def _pose_of(metadata: Mapping[str, Any]) -> Pose:
    """The agent pose AI2-THOR reports; float noise (89.99998°) rounded off so poses compare and cache."""
    agent = metadata["agent"]
    position = agent["position"]
    yaw = round(float(agent["rotation"]["y"]), 3) % 360.0
    return Pose(round(float(position["x"]), 4), round(float(position["y"]), 4), round(float(position["z"]), 4),
                yaw, round(float(agent["cameraHorizon"]), 3))


def _close_wsgi_socket(server: Any) -> None:
    wsgi = getattr(server, "wsgi_server", None)
    if wsgi is None:
        return
    stopper = threading.Thread(target=wsgi.shutdown, daemon=True)  # returns once serve_forever has left
    stopper.start()
    stopper.join(timeout=2.0)
    wsgi.server_close()

