"""A fake Unity player for the real ``ai2thor`` package: it connects to a ``Controller(start_unity=False,
server_class=WsgiServer, port=P)`` the way the AI2-THOR editor does and answers every action.

What it speaks is ai2thor 5.0's wire protocol, learnt from the package source (``wsgi_server.py``,
``server.py``): each answer is one multipart POST to ``/train`` with a ``metadata`` part (the agents'
metadata and the ``sequenceId`` of the action answered), a ``token`` part and raw frame parts
(``image`` RGB24, ``image_depth`` float32 metres, ``image_ids`` RGBA32 instance colours), rows bottom
first as Unity reads them back; the HTTP response carries the next action as JSON. An action with no
``action`` key is the controller's stop.

Its world is the real iTHOR metadata of ``../shared/ithor`` (objects as ``event.metadata`` lists
them, the reachable points our loader trusts, the default start). Its frames come from a ray caster
written here, independent of ``hsgon_local.world.render`` and ``hsgon_local.types.geometry``, from Unity's
conventions as the iTHOR README states them: metres, y up, left-handed, yaw 0 looks to +z and 90 to
+x, a positive horizon looks down, the camera 0.675 m above the agent, vertical field of view. Boxes
are the objects' axis-aligned boxes; an object inside a closed openable receptacle is hidden (its
door is in the way); the room shell is the scene bounds with the floor at the Floor object's top.
"""

from __future__ import annotations

import gzip
import http.client
import json
import math
import secrets
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CAMERA_ABOVE_AGENT = 0.675
NEAR, FAR = 0.1, 20.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@dataclass
class Room:
    """One scene as the peer serves it: real metadata objects, trusted reachable points, the start."""

    name: str
    objects: list[dict[str, Any]]  # ai2thor metadata objects
    reachable: list[tuple[float, float]]
    start: dict[str, Any]  # {position, rotation_y, horizon}
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]


def load_rooms(path: Path, trusted: Any, names: list[str]) -> dict[str, Room]:
    """Rooms from the raw iTHOR file (objects) and our loaded SceneSet ``trusted`` (reachable points)."""
    with gzip.open(path, "rt", encoding="utf-8") as handle:
        raw = {s["scene"]: s for s in json.load(handle)["scenes"]}
    rooms = {}
    for name in names:
        scene = raw[name]
        rooms[name] = Room(
            name=name,
            objects=[_metadata_object(o) for o in scene["objects"]],
            reachable=[(float(x), float(z)) for x, z in trusted[name].reachable],
            start=scene["agent_start"],
            bounds_min=tuple(scene["scene_bounds"]["min"]),
            bounds_max=tuple(scene["scene_bounds"]["max"]),
        )
    return rooms


def _metadata_object(o: dict[str, Any]) -> dict[str, Any]:
    """A file object back in ``event.metadata["objects"]`` form (null where the metadata had null)."""
    center, size = o["aabb"]["center"], o["aabb"]["size"]
    lo = [center[a] - size[a] / 2 for a in "xyz"]
    hi = [center[a] + size[a] / 2 for a in "xyz"]
    corners = [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (1, 0) for j in (1, 0) for k in (1, 0)]
    return {
        "objectId": o["id"], "name": o["name"], "objectType": o["type"],
        "position": dict(o["position"]), "rotation": dict(o["rotation"]),
        "axisAlignedBoundingBox": {"center": dict(center), "size": dict(size), "cornerPoints": corners},
        "objectOrientedBoundingBox": {"cornerPoints": o["oobb"]} if o["oobb"] else None,
        "parentReceptacles": list(o["parent_receptacles"]) or None,
        "receptacleObjectIds": list(o["receptacle_object_ids"]) or None,
        "receptacle": o["receptacle"], "pickupable": o["pickupable"], "moveable": o["moveable"],
        "openable": o["openable"], "isOpen": o["is_open"], "toggleable": o["toggleable"], "isToggled": o["is_toggled"],
        "visible": False,
    }


@dataclass
class AgentState:
    x: float = 0.0
    y: float = 0.9
    z: float = 0.0
    yaw: float = 0.0
    horizon: float = 0.0
    standing: bool = True


@dataclass
class Refusal:
    """A TeleportFull the peer refuses; the agent ends at ``lands_at`` (None: where it was)."""

    error: str = "Collided with an object on the way"
    lands_at: tuple[float, float] | None = None


@dataclass
class FakeUnity:
    rooms: dict[str, Room]
    port: int
    width: int = 64
    height: int = 64
    connect_timeout: float = 20.0
    refuse: dict[tuple[float, float], Refusal] = field(default_factory=dict)
    actions: list[dict[str, Any]] = field(default_factory=list)  # every action received, as sent
    errors: list[BaseException] = field(default_factory=list)
    frames_rendered: int = 0

    def __post_init__(self) -> None:
        self.room: Room | None = None
        self.agent = AgentState()
        self.init: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._run, name="fake-unity", daemon=True)
        self._boundary = "thor" + secrets.token_hex(16)
        self.stopped = threading.Event()

    # ---------------------------------------------------------------- the connection

    def start(self) -> FakeUnity:
        self._thread.start()
        return self

    def join(self, timeout: float = 10.0) -> None:
        self._thread.join(timeout)

    def _run(self) -> None:
        try:
            connection = self._connect()
            try:
                reply = self._post(connection, self._answer("", True, None))  # Unity's first frame on connecting
                while "action" in reply:
                    self.actions.append(reply)
                    reply = self._post(connection, self._handle(reply))
            finally:
                connection.close()
        except BaseException as exc:  # noqa: B902 - the test thread reads errors
            self.errors.append(exc)
        finally:
            self.stopped.set()

    def _connect(self) -> http.client.HTTPConnection:
        deadline = time.monotonic() + self.connect_timeout
        while True:
            connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
            try:
                connection.connect()
                return connection
            except ConnectionRefusedError:
                connection.close()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def _post(self, connection: http.client.HTTPConnection, parts: tuple[dict[str, Any], dict[str, bytes]]) -> Any:
        metadata, files = parts
        body = self._multipart(metadata, files)
        connection.request("POST", "/train", body=body,
                           headers={"Content-Type": f"multipart/form-data; boundary={self._boundary}"})
        response = connection.getresponse()
        payload = response.read()
        if response.status != 200:
            raise RuntimeError(f"controller answered {response.status}: {payload[:200]!r}")
        return json.loads(payload)

    def _multipart(self, metadata: dict[str, Any], files: dict[str, bytes]) -> bytes:
        chunks = []
        fields = {"metadata": json.dumps(metadata).encode(), "token": b"fake-unity"}
        for name, value in fields.items():
            chunks.append(f'--{self._boundary}\r\nContent-Type: text/plain; charset=utf-8\r\n'
                          f'Content-disposition: form-data; name="{name}"\r\n\r\n'.encode() + value + b"\r\n")
        for name, value in files.items():
            chunks.append(f'--{self._boundary}\r\nContent-Type: application/octet-stream\r\n'
                          f'Content-disposition: form-data; name="{name}"; filename="{name}"\r\n\r\n'.encode()
                          + value + b"\r\n")
        chunks.append(f"--{self._boundary}--\r\n".encode())
        return b"".join(chunks)

    # ---------------------------------------------------------------- actions

    def _handle(self, action: dict[str, Any]) -> tuple[dict[str, Any], dict[str, bytes]]:
        name = action["action"]
        sequence = action.get("sequenceId", 0)
        handler = getattr(self, f"_do_{name}", None)
        if handler is None:
            return self._answer(name, False, None, sequence, f"Invalid action: {name}", "InvalidAction")
        ok, value, error = handler(action)
        return self._answer(name, ok, value, sequence, error or "")

    def _do_GetScenesInBuild(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        return True, sorted(f"{name}_physics" for name in self.rooms), None

    def _do_Reset(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        name = action["sceneName"].removesuffix("_physics")
        self.room = None if name == "Procedural" else self.rooms[name]
        self._place_at_start()
        return True, None, None

    def _do_Initialize(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.init = {k: v for k, v in action.items() if k not in ("action", "sequenceId")}
        self._place_at_start()
        return True, {"cameraNearPlane": NEAR, "cameraFarPlane": FAR}, None

    def _do_CreateHouse(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.room = self.rooms[action["house"]["_fake_scene"]]  # a test house says which room stands in for it
        self._place_at_start()
        return True, None, None

    def _do_GetReachablePositions(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        return True, [{"x": x, "y": self.agent.y, "z": z} for x, z in self._room().reachable], None

    def _do_TeleportFull(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        x, z = float(action["position"]["x"]), float(action["position"]["z"])
        refusal = self.refuse.get((round(x, 2), round(z, 2)))
        if refusal is not None:
            if refusal.lands_at is not None:
                self.agent.x, self.agent.z = refusal.lands_at
            return False, None, refusal.error
        if not any(abs(x - px) < 1e-3 and abs(z - pz) < 1e-3 for px, pz in self._room().reachable):
            return False, None, f"Teleport: ({x}, {z}) is not a reachable position"
        self.agent = AgentState(x, float(action["position"]["y"]), z, float(action["rotation"]["y"]) % 360.0,
                                float(action["horizon"]), bool(action.get("standing", True)))
        return True, None, None

    def _do_RotateRight(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.agent.yaw = (self.agent.yaw + float(action.get("degrees", 90.0))) % 360.0
        return True, None, None

    def _do_RotateLeft(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.agent.yaw = (self.agent.yaw - float(action.get("degrees", 90.0))) % 360.0
        return True, None, None

    def _do_LookDown(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.agent.horizon += float(action.get("degrees", 30.0))
        return True, None, None

    def _do_LookUp(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        self.agent.horizon -= float(action.get("degrees", 30.0))
        return True, None, None

    def _do_MoveAhead(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        step = float(action.get("moveMagnitude", self.init.get("gridSize", 0.25)))
        x = self.agent.x + step * math.sin(math.radians(self.agent.yaw))
        z = self.agent.z + step * math.cos(math.radians(self.agent.yaw))
        if not any(abs(x - px) < 1e-3 and abs(z - pz) < 1e-3 for px, pz in self._room().reachable):
            return False, None, "MoveAhead: blocked"
        self.agent.x, self.agent.z = x, z
        return True, None, None

    def _do_Pass(self, action: dict[str, Any]) -> tuple[bool, Any, str | None]:
        return True, None, None

    def _room(self) -> Room:
        if self.room is None:
            raise RuntimeError("no scene loaded")
        return self.room

    def _place_at_start(self) -> None:
        if self.room is not None:
            start = self.room.start
            p = start["position"]
            self.agent = AgentState(p["x"], p["y"], p["z"], float(start["rotation_y"]), float(start["horizon"]))

    # ---------------------------------------------------------------- metadata and frames

    def _answer(self, action: str, ok: bool, value: Any, sequence: int = 0, error: str = "",
                code: str = "") -> tuple[dict[str, Any], dict[str, bytes]]:
        a = self.agent
        room = self.room
        objects = [dict(o) for o in room.objects] if room else []
        agent = {
            "screenWidth": self.width, "screenHeight": self.height, "thirdPartyCameras": [],
            "lastAction": action, "lastActionSuccess": ok, "errorMessage": error, "errorCode": code,
            "actionReturn": value, "sceneName": f"{room.name}_physics" if room else "",
            "agent": {"position": {"x": a.x, "y": a.y, "z": a.z}, "rotation": {"x": 0.0, "y": a.yaw, "z": 0.0},
                      "cameraHorizon": a.horizon, "isStanding": a.standing},
            "cameraPosition": {"x": a.x, "y": a.y + CAMERA_ABOVE_AGENT, "z": a.z},
            "fov": self.init.get("fieldOfView", 90.0), "depthFormat": "Meters",
            "objects": objects,
            "colors": [{"name": o["objectId"], "color": list(_id_colour(i))} for i, o in enumerate(objects)],
            "sceneBounds": _bounds(room) if room else None,
        }
        files: dict[str, bytes] = {}
        if room is not None and self.init:
            rgb, depth, ids = self.render()
            files["image"] = np.ascontiguousarray(rgb[::-1]).tobytes()
            if self.init.get("renderDepthImage"):
                files["image_depth"] = np.ascontiguousarray(depth[::-1], dtype=np.float32).tobytes()
            if self.init.get("renderInstanceSegmentation"):
                files["image_ids"] = np.ascontiguousarray(ids[::-1]).tobytes()
        return {"agents": [agent], "sequenceId": sequence, "activeAgentId": 0}, files

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This peer's view now (see ``ray_cast``)."""
        self.frames_rendered += 1
        fov = float(self.init.get("fieldOfView", 90.0))
        rgb, depth, owner = ray_cast(self._room(), self.agent, self.width, self.height, fov)
        ids = np.zeros((self.height, self.width, 4), dtype=np.uint8)
        ids[..., 3] = 255  # Unity reads the id texture as RGBA32 with opaque alpha
        seen = owner >= 0
        colours = np.array([_id_colour(i) for i in range(max(len(self._room().objects), 1))], dtype=np.uint8)
        ids[seen, :3] = colours[owner[seen]]
        return rgb, depth, ids


Frames = tuple[np.ndarray, np.ndarray, np.ndarray]


def ray_cast(room: Room, agent: AgentState, width: int, height: int, fov: float) -> Frames:
    """RGB (H, W, 3), forward depth in metres (H, W) and the owner (H, W) of each pixel, rows top first.

    The owner is an index into ``room.objects`` (the floor is the Floor object), -2 for walls and
    ceiling. Pure: the same room and pose give the same frame.
    """
    origin, directions = _rays(agent, width, height, fov)
    boxes, owners = _boxes(room)
    depth = np.full(len(directions), np.inf)
    owner = np.full(len(directions), -1)
    if len(boxes):
        t = _slab_hits(origin, directions, boxes)
        best = np.argmin(t, axis=1)
        depth = t[np.arange(len(directions)), best]
        owner = np.where(np.isfinite(depth), owners[best], -1)
    lo, hi = _shell(room)
    shell = _shell_hits(origin, directions, lo, hi)
    behind = shell < depth
    depth = np.where(behind, shell, depth)
    floor_index = next((i for i, o in enumerate(room.objects) if o["objectType"] == "Floor"), -2)
    on_floor = np.abs(origin[1] + shell * directions[:, 1] - lo[1]) < 1e-6
    owner = np.where(behind, np.where(on_floor, floor_index, -2), owner).reshape(height, width)
    shade = (40 + 60 * np.clip(1 - depth / 10.0, 0, 1)).reshape(height, width)
    rgb = np.stack([shade, shade, shade], axis=-1)
    seen = owner >= 0
    palette = np.array([_type_colour(o["objectType"]) for o in room.objects] or [(0, 0, 0)], dtype=float)
    rgb[seen] = palette[owner[seen]]
    return rgb.astype(np.uint8), depth.reshape(height, width).astype(np.float32), owner


def _rays(agent: AgentState, width: int, height: int, fov: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera position and, per pixel centre, a world direction scaled to a unit forward component."""
    focal = (height / 2.0) / math.tan(math.radians(fov) / 2.0)
    cols = (np.arange(width) + 0.5 - width / 2.0) / focal
    rows = (height / 2.0 - (np.arange(height) + 0.5)) / focal  # row 0 is the top: +y
    local = np.stack(np.broadcast_arrays(cols[None, :], rows[:, None], np.ones((height, 1))), axis=-1)
    pitch, yaw = math.radians(agent.horizon), math.radians(agent.yaw)
    # Unity's Quaternion.Euler(horizon, yaw, 0): pitch about x (positive looks down), then yaw about y
    pitch_x = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
    yaw_y = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    world = local.reshape(-1, 3) @ (yaw_y @ pitch_x).T
    return np.array([agent.x, agent.y + CAMERA_ABOVE_AGENT, agent.z]), world


def _boxes(room: Room) -> tuple[np.ndarray, np.ndarray]:
    by_id = {o["objectId"]: o for o in room.objects}
    boxes, owners = [], []
    for i, o in enumerate(room.objects):
        if o["objectType"] == "Floor" or _behind_closed_door(o, by_id):
            continue
        c, s = o["axisAlignedBoundingBox"]["center"], o["axisAlignedBoundingBox"]["size"]
        boxes.append(([c[k] - s[k] / 2 for k in "xyz"], [c[k] + s[k] / 2 for k in "xyz"]))
        owners.append(i)
    return np.array(boxes, dtype=float).reshape(-1, 2, 3), np.array(owners, dtype=int)


def _shell(room: Room) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.array(room.bounds_min, dtype=float), np.array(room.bounds_max, dtype=float)
    floor = next((o for o in room.objects if o["objectType"] == "Floor"), None)
    if floor is not None:
        box = floor["axisAlignedBoundingBox"]
        lo[1] = box["center"]["y"] + box["size"]["y"] / 2
    return lo, hi


def _type_colour(object_type: str) -> tuple[int, int, int]:
    code = sum((k + 1) * ord(ch) for k, ch in enumerate(object_type))
    return (60 + code % 180, 60 + (code // 7) % 180, 60 + (code // 49) % 180)


def _behind_closed_door(o: dict[str, Any], by_id: dict[str, dict[str, Any]]) -> bool:
    """Inside a closed openable receptacle: among its parents and with its centre inside that parent's box."""
    centre = o["axisAlignedBoundingBox"]["center"]
    for parent_id in o["parentReceptacles"] or []:
        parent = by_id.get(parent_id)
        if parent is None or not parent["openable"] or parent["isOpen"]:
            continue
        c, s = parent["axisAlignedBoundingBox"]["center"], parent["axisAlignedBoundingBox"]["size"]
        if all(abs(centre[k] - c[k]) <= s[k] / 2 for k in "xyz"):
            return True
    return False


def _slab_hits(origin: np.ndarray, directions: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(rays, boxes) entry distance of each ray into each box, inf for a miss or a box around the camera."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / directions[:, None, :]
        t1 = (boxes[None, :, 0, :] - origin) * inverse
        t2 = (boxes[None, :, 1, :] - origin) * inverse
    t1 = np.nan_to_num(t1, nan=-np.inf)
    t2 = np.nan_to_num(t2, nan=np.inf)
    near = np.minimum(t1, t2).max(axis=2)
    far = np.maximum(t1, t2).min(axis=2)
    hit = (near <= far) & (near > NEAR)
    return np.where(hit, near, np.inf)


def _shell_hits(origin: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from inside the room box to its walls, floor or ceiling along each ray."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - origin) / directions
        t_hi = (hi - origin) / directions
    exits = np.where(directions > 0, t_hi, np.where(directions < 0, t_lo, np.inf))
    return np.min(exits, axis=1)


def _id_colour(i: int) -> tuple[int, int, int]:
    return ((i * 53 + 17) % 256, (i * 101 + 29) % 256, 128 + (i // 256) % 128)


def _bounds(room: Room) -> dict[str, Any]:
    lo, hi = room.bounds_min, room.bounds_max
    corners = [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (1, 0) for j in (1, 0) for k in (1, 0)]
    center = {k: (lo[n] + hi[n]) / 2 for n, k in enumerate("xyz")}
    size = {k: hi[n] - lo[n] for n, k in enumerate("xyz")}
    return {"cornerPoints": corners, "center": center, "size": size}
