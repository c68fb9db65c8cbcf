"""Scenes: the objects, the reachable grid and the start pose of one room, and their loaders.

One documented JSON format (``ithor_offline_scenes/v1``, see the README) serves the real
iTHOR file, our demo scenes and exports from a live AI2-THOR. Raw ai2thor ``event.metadata``
dumps plus a reachable-point list load too. Every validation error names the file, the scene
and the field.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.types import Pose
from hsgon_local.types.errors import UserError

SCENES_FORMAT = "ithor_offline_scenes/v1"
SCENES_ENV_VAR = "HSGON_ITHOR_SCENES"
SUSPECT_REACHABLE_BIT = 64
DEMO_SCENES = "demo_scenes.json"
ITHOR_SCENES = "ithor_kitchens_bedrooms_v1.json.gz"  # the real iTHOR rooms, shipped as benchmark data (NOTICE)
# the second room set (living rooms FloorPlan201-215, bathrooms FloorPlan401-415): packaged beside the first but not
# built in, so the room benchmark's default set (and its committed numbers) stays the kitchens and bedrooms
ITHOR_LIVINGROOMS_BATHROOMS = "ithor_livingrooms_bathrooms_v1.json.gz"
BUILTIN_SCENE_FILES = (ITHOR_SCENES, DEMO_SCENES)
PACKAGED_SCENE_FILES = (ITHOR_SCENES, ITHOR_LIVINGROOMS_BATHROOMS, DEMO_SCENES)


class SceneError(UserError, ValueError):
    """A scene file or scene that can't be used; the message names file, scene and field."""


@dataclass(frozen=True)
class SceneObject:
    id: str
    type: str
    position: tuple[float, float, float]
    rotation: tuple[float, float, float]
    aabb_center: tuple[float, float, float]
    aabb_size: tuple[float, float, float]
    oobb: tuple[tuple[float, float, float], ...] | None = None  # 8 corner points, where known
    parent_receptacles: tuple[str, ...] = ()
    receptacle: bool = False
    pickupable: bool = False
    moveable: bool = False
    openable: bool = False
    is_open: bool = False

    @property
    def aabb_min(self) -> np.ndarray:
        return np.asarray(self.aabb_center) - np.asarray(self.aabb_size) / 2.0

    @property
    def aabb_max(self) -> np.ndarray:
        return np.asarray(self.aabb_center) + np.asarray(self.aabb_size) / 2.0


@dataclass(frozen=True)
class HouseRoom:
    """One room of a composed house: where its own coordinates moved to (``offset``) and its bounds in the house."""

    name: str
    room_type: str
    offset: tuple[float, float, float]
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    start: Pose | None = None  # the room's own start pose, moved with the room

    def holds(self, x: float, z: float, margin: float = 0.0) -> bool:
        return (self.bounds_min[0] - margin <= x <= self.bounds_max[0] + margin
                and self.bounds_min[2] - margin <= z <= self.bounds_max[2] + margin)


@dataclass(frozen=True)
class Doorway:
    """An opening in the wall between two rooms: ``center`` (x, z) is the middle of the opening,
    ``normal`` the axis crossing the wall ("x" or "z"), ``wall`` the wall's extent along that axis."""

    rooms: tuple[str, str]
    center: tuple[float, float]
    normal: str
    width: float
    height: float
    wall: tuple[float, float]


@dataclass(frozen=True)
class HouseLayout:
    """The rooms and doorways of a house (a Scene composed of rooms, ``hsgon_local.world.houses``)."""

    rooms: tuple[HouseRoom, ...]
    doorways: tuple[Doorway, ...]

    def room_at(self, x: float, z: float) -> HouseRoom | None:
        """The room whose bounds hold the point (rooms never overlap); None in a wall or a doorway."""
        return next((room for room in self.rooms if room.holds(x, z)), None)


@dataclass
class Scene:
    name: str
    room_type: str
    objects: tuple[SceneObject, ...]
    reachable: np.ndarray  # (N, 2) x, z of reachable grid points, largest connected component
    grid_size: float
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    agent_start: Pose
    notes: list[str] = field(default_factory=list)  # what the loader changed, in words
    house: HouseLayout | None = None  # the rooms and doorways, for a composed house only
    _by_id: dict[str, SceneObject] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._by_id = {obj.id: obj for obj in self.objects}

    def object(self, object_id: str) -> SceneObject:
        return self._by_id[object_id]

    def has_object(self, object_id: str) -> bool:
        return object_id in self._by_id

    def objects_of_type(self, object_type: str) -> list[SceneObject]:
        return [obj for obj in self.objects if obj.type == object_type]

    @property
    def types(self) -> list[str]:
        return sorted({obj.type for obj in self.objects})

    def furniture_parent(self, obj: SceneObject) -> SceneObject | None:
        """The furniture-level receptacle holding ``obj``: the largest stationary (non-pickupable)
        receptacle among its parents and theirs; the floor only when nothing else holds it.

        The data has parent loops (a CounterTop "inside" the Plate on it) and a Floor with parents,
        so the walk never returns the object itself and never climbs above the floor. A moveable
        appliance standing on furniture (a mug on a coffee machine on a counter) yields to the
        furniture under it: the counter is where a person would say the mug is.
        """
        seen: set[str] = {obj.id}
        frontier = list(obj.parent_receptacles)
        stationary: list[SceneObject] = []
        while frontier:
            parent_id = frontier.pop()
            if parent_id in seen or parent_id not in self._by_id:
                continue
            seen.add(parent_id)
            parent = self._by_id[parent_id]
            if not parent.pickupable:
                stationary.append(parent)
            if parent.type != "Floor":
                frontier.extend(parent.parent_receptacles)
        if not stationary:
            return None
        off_floor = [p for p in stationary if p.type != "Floor"] or stationary
        fixed = [p for p in off_floor if not p.moveable]
        off_floor = [p for p in off_floor if not (p.moveable and any(_over(p, f) for f in fixed))]
        return max(off_floor, key=lambda p: (float(np.prod(p.aabb_size)), p.id))


def _over(upper: SceneObject, lower: SceneObject) -> bool:
    """Whether ``upper``'s x-z centre lies within ``lower``'s footprint."""
    lo, hi = lower.aabb_min, lower.aabb_max
    x, _, z = upper.aabb_center
    return bool(lo[0] <= x <= hi[0] and lo[2] <= z <= hi[2])


class SceneSet(Mapping[str, Scene]):
    """Scenes by name, in file order, remembering where they came from."""

    def __init__(self, scenes: list[Scene], source: str) -> None:
        self._scenes = {scene.name: scene for scene in scenes}
        self.source = source

    def __getitem__(self, name: str) -> Scene:
        if name not in self._scenes:
            close = [n for n in self._scenes if n.lower() == name.lower()]
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise SceneError(
                f"unknown scene {name!r} in {self.source}.{hint} "
                f"Known scenes: {', '.join(list(self._scenes)[:8])}{' ...' if len(self._scenes) > 8 else ''} "
                "(`hsgon scenes list` shows them all)"
            )
        return self._scenes[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._scenes)

    def __len__(self) -> int:
        return len(self._scenes)

    @property
    def source_names(self) -> str:
        """The base names of the files the scenes came from, comma-separated (no local paths, for result files)."""
        return ",".join(Path(part).name for part in self.source.split(","))


# ---------------------------------------------------------------- loading


def default_scenes_path() -> str | None:
    """The scene file from ``HSGON_ITHOR_SCENES``, or None for the built-in scenes (iTHOR + demo)."""
    return os.environ.get(SCENES_ENV_VAR) or None


def builtin_scene_files() -> list[Path]:
    """The built-in scene files: the 60 real iTHOR kitchens and bedrooms, then the demo scenes."""
    folder = Path(str(resources.files("hsgon_local.data")))
    return [folder / name for name in BUILTIN_SCENE_FILES]


def scene_file_paths(spec: str | os.PathLike[str]) -> list[Path]:
    """The files of a ``--scenes`` value: one path, or several separated by commas. A bare name of a packaged scene
    file (e.g. ``ithor_livingrooms_bathrooms_v1.json.gz``) that is no file here means the packaged one."""
    from hsgon_local.types.files import UserFileError, check_regular

    folder = Path(str(resources.files("hsgon_local.data")))
    parts = [part.strip() for part in str(spec).split(",")] if not isinstance(spec, Path) else [str(spec)]
    if not all(parts):
        raise SceneError(f"--scenes {str(spec)!r}: an empty file name (separate several files with commas)")
    paths = []
    for part in parts:
        path = Path(part).expanduser()
        if not path.exists() and part in PACKAGED_SCENE_FILES:
            path = folder / part
        if not path.exists():  # every reader of the value (provenance's checksums, the loader) meets this first
            raise SceneError(f"{path}: no such scene file (set --scenes or {SCENES_ENV_VAR} to a scene file)")
        try:
            check_regular(path.stat(), path, "scene file")
        except UserFileError as exc:
            raise SceneError(str(exc)) from None
        paths.append(path)
    if len(set(paths)) < len(paths):
        raise SceneError(f"--scenes {str(spec)!r}: names a file twice")
    return paths


_BUILTIN: SceneSet | None = None


def load_scenes(path: str | os.PathLike[str] | None = None) -> SceneSet:
    """Load a scene file (``.json`` or ``.json.gz``), or several separated by commas (their scenes in that order;
    a scene name twice across them is refused); None loads the built-in scenes (iTHOR + demo)."""
    global _BUILTIN
    if path is None:
        if _BUILTIN is None:  # parsed once per process: 60 rooms take ~0.3 s
            scenes: list[Scene] = []
            for file in builtin_scene_files():
                scenes.extend(parse_scene_file(_read_json(file), source=f"<built-in {file.name}>").values())
            _BUILTIN = SceneSet(scenes, source="<built-in scenes>")
        return _BUILTIN
    files = scene_file_paths(path)
    if len(files) == 1:
        return parse_scene_file(_read_json(files[0]), source=str(path))
    merged: dict[str, Scene] = {}
    for file in files:
        for scene in parse_scene_file(_read_json(file), source=str(file)).values():
            if scene.name in merged:
                raise SceneError(f"{file}: scene {scene.name!r} is also in an earlier --scenes file")
            merged[scene.name] = scene
    return SceneSet(list(merged.values()), source=",".join(str(file) for file in files))


SCENE_FILE_LIMIT_BYTES = 512 * 1024 * 1024  # unpacked; the shipped iTHOR rooms are 4 MB, 100 houses about 10 MB


def _read_json(path: Path) -> Any:
    from hsgon_local.types.files import UserFileError, read_user_json

    if not path.exists():
        raise SceneError(f"{path}: no such scene file (set --scenes or {SCENES_ENV_VAR} to a scene file)")
    try:
        return read_user_json(path, SCENE_FILE_LIMIT_BYTES, "scene file")
    except UserFileError as exc:
        raise SceneError(str(exc)) from None


def parse_scene_file(data: Any, source: str) -> SceneSet:
    if not isinstance(data, dict):
        raise SceneError(f"{source}: expected a JSON object with 'format' and 'scenes'")
    if data.get("format") != SCENES_FORMAT:
        raise SceneError(f"{source}: field 'format' is {data.get('format')!r}, expected {SCENES_FORMAT!r}")
    raw_scenes = data.get("scenes")
    if not isinstance(raw_scenes, list) or not raw_scenes:
        raise SceneError(f"{source}: field 'scenes' must be a non-empty list")
    scenes: list[Scene] = []
    seen: set[str] = set()
    for index, raw in enumerate(raw_scenes):
        scene = parse_scene(raw, source=source, index=index)
        if scene.name in seen:
            raise SceneError(f"{source}: scene {scene.name!r}: duplicate scene name")
        seen.add(scene.name)
        scenes.append(scene)
    return SceneSet(scenes, source)


class _Where:
    """Builds error messages that name the file, the scene and the field."""

    def __init__(self, source: str, scene: str) -> None:
        self.source, self.scene = source, scene

    def error(self, field_path: str, problem: str) -> SceneError:
        return SceneError(f"{self.source}: scene {self.scene!r}: field {field_path!r}: {problem}")

    def number(self, value: Any, field_path: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise self.error(field_path, f"expected a finite number, got {value!r}")
        return float(value)

    def vec3(self, value: Any, field_path: str) -> tuple[float, float, float]:
        if isinstance(value, Mapping):
            missing = [k for k in "xyz" if k not in value]
            if missing:
                raise self.error(field_path, f"missing {', '.join(missing)}")
            return tuple(self.number(value[k], f"{field_path}.{k}") for k in "xyz")  # type: ignore[return-value]
        if isinstance(value, (list, tuple)) and len(value) == 3:
            return tuple(self.number(v, f"{field_path}[{i}]") for i, v in enumerate(value))  # type: ignore[return-value]
        raise self.error(field_path, f"expected {{x, y, z}} or [x, y, z], got {value!r}")

    def require(self, raw: Mapping[str, Any], key: str, field_path: str) -> Any:
        if key not in raw or raw[key] is None:
            raise self.error(field_path, "missing")
        return raw[key]


def parse_scene(raw: Any, source: str, index: int) -> Scene:
    if not isinstance(raw, dict):
        raise SceneError(f"{source}: scenes[{index}]: expected an object, got {type(raw).__name__}")
    name = raw.get("scene")
    if not isinstance(name, str) or not name:
        raise SceneError(f"{source}: scenes[{index}]: field 'scene' (the scene name) is missing")
    where = _Where(source, name)
    objects = _parse_objects(where.require(raw, "objects", "objects"), where)
    reachable, notes = _parse_reachable(raw, where)
    bounds = where.require(raw, "scene_bounds", "scene_bounds")
    bounds_min = where.vec3(where.require(bounds, "min", "scene_bounds.min"), "scene_bounds.min")
    bounds_max = where.vec3(where.require(bounds, "max", "scene_bounds.max"), "scene_bounds.max")
    for axis, lo, hi in zip("xyz", bounds_min, bounds_max, strict=True):
        if lo >= hi:
            raise where.error(f"scene_bounds.min.{axis}", f"{lo} is not below scene_bounds.max.{axis} = {hi}")
        if max(abs(lo), abs(hi)) > 1000.0:
            raise where.error(f"scene_bounds.max.{axis}", "beyond 1 km: a unit or sign mistake")
    start = _parse_start(where.require(raw, "agent_start", "agent_start"), where)
    return Scene(
        name=name,
        room_type=str(raw.get("room_type", "Unknown")),
        objects=objects,
        reachable=reachable,
        grid_size=where.number(raw.get("grid_size", 0.25), "grid_size"),
        bounds_min=bounds_min,
        bounds_max=bounds_max,
        agent_start=start,
        notes=notes,
        house=_parse_house(raw["house"], where) if raw.get("house") is not None else None,
    )


HOUSE_FIELD = "house"
MAX_HOUSE_ROOMS = 64


def _parse_house(raw: Any, where: _Where) -> HouseLayout:
    """The optional ``house`` field: {rooms: [{name, room_type, offset, bounds{min,max}}], doorways: [{rooms,
    center, normal, width, height, wall}]}."""
    if not isinstance(raw, dict):
        raise where.error("house", "expected an object with 'rooms' and 'doorways'")
    raw_rooms = raw.get("rooms")
    if not isinstance(raw_rooms, list) or not 1 <= len(raw_rooms) <= MAX_HOUSE_ROOMS:
        raise where.error("house.rooms", f"expected a list of 1..{MAX_HOUSE_ROOMS} rooms")
    rooms = []
    for k, room in enumerate(raw_rooms):
        at = f"house.rooms[{k}]"
        if not isinstance(room, dict) or not isinstance(room.get("name"), str) or not room["name"]:
            raise where.error(f"{at}.name", "missing")
        bounds = where.require(room, "bounds", f"{at}.bounds")
        lo = where.vec3(where.require(bounds, "min", f"{at}.bounds.min"), f"{at}.bounds.min")
        hi = where.vec3(where.require(bounds, "max", f"{at}.bounds.max"), f"{at}.bounds.max")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise where.error(f"{at}.bounds", f"min {lo} is not below max {hi}")
        start = _parse_start(room["start"], where) if room.get("start") is not None else None
        rooms.append(HouseRoom(room["name"], str(room.get("room_type", "Unknown")),
                               where.vec3(where.require(room, "offset", f"{at}.offset"), f"{at}.offset"), lo, hi, start))
    names = [room.name for room in rooms]
    if len(set(names)) != len(names):
        raise where.error("house.rooms", "two rooms share a name")
    raw_doors = raw.get("doorways", [])
    if not isinstance(raw_doors, list):
        raise where.error("house.doorways", "expected a list")
    return HouseLayout(tuple(rooms), tuple(_parse_doorway(door, where, k, names) for k, door in enumerate(raw_doors)))


def _parse_doorway(raw: Any, where: _Where, k: int, names: list[str]) -> Doorway:
    at = f"house.doorways[{k}]"
    if not isinstance(raw, dict):
        raise where.error(at, "expected an object")
    pair = raw.get("rooms")
    if not isinstance(pair, list) or len(pair) != 2 or not all(p in names for p in pair) or pair[0] == pair[1]:
        raise where.error(f"{at}.rooms", f"expected two different room names from house.rooms, got {pair!r}")
    center = raw.get("center")
    if not isinstance(center, list) or len(center) != 2:
        raise where.error(f"{at}.center", f"expected [x, z], got {center!r}")
    normal = raw.get("normal")
    if normal not in ("x", "z"):
        raise where.error(f"{at}.normal", f"expected 'x' or 'z', got {normal!r}")
    wall = raw.get("wall")
    if not isinstance(wall, list) or len(wall) != 2:
        raise where.error(f"{at}.wall", f"expected [from, to] along the normal, got {wall!r}")
    lo, hi = (where.number(v, f"{at}.wall[{i}]") for i, v in enumerate(wall))
    if not lo < hi:
        raise where.error(f"{at}.wall", f"{lo} is not below {hi}")
    size = {key: where.number(raw.get(key), f"{at}.{key}") for key in ("width", "height")}
    if not all(0.0 < v <= 10.0 for v in size.values()):
        raise where.error(f"{at}.width", f"width and height must be 0..10 m, got {size}")
    middle = (where.number(center[0], f"{at}.center[0]"), where.number(center[1], f"{at}.center[1]"))
    return Doorway((pair[0], pair[1]), middle, normal, size["width"], size["height"], (lo, hi))


def house_to_json(layout: HouseLayout) -> dict[str, Any]:
    """The ``house`` field of a scene (the inverse of ``_parse_house``)."""
    return {
        "rooms": [{"name": r.name, "room_type": r.room_type, "offset": list(r.offset),
                   "bounds": {"min": list(r.bounds_min), "max": list(r.bounds_max)},
                   **({"start": _start_to_json(r.start)} if r.start is not None else {})} for r in layout.rooms],
        "doorways": [{"rooms": list(d.rooms), "center": list(d.center), "normal": d.normal, "width": d.width,
                      "height": d.height, "wall": list(d.wall)} for d in layout.doorways],
    }


def _start_to_json(pose: Pose) -> dict[str, Any]:
    return {"position": {"x": pose.x, "y": pose.y, "z": pose.z}, "rotation_y": pose.yaw, "horizon": pose.horizon}


def _parse_start(raw: Any, where: _Where) -> Pose:
    if not isinstance(raw, dict):
        raise where.error("agent_start", "expected an object")
    x, y, z = where.vec3(where.require(raw, "position", "agent_start.position"), "agent_start.position")
    yaw = where.number(raw.get("rotation_y", 0.0), "agent_start.rotation_y")
    horizon = where.number(raw.get("horizon", 0.0), "agent_start.horizon")
    return Pose(x, y, z, yaw % 360.0, horizon)


def _parse_objects(raw_objects: Any, where: _Where) -> tuple[SceneObject, ...]:
    if not isinstance(raw_objects, list):
        raise where.error("objects", "expected a list")
    objects: list[SceneObject] = []
    seen: set[str] = set()
    for i, raw in enumerate(raw_objects):
        obj = _parse_object(raw, where, i)
        if obj.id in seen:
            raise where.error(f"objects[{i}].id", f"duplicate object id {obj.id!r}")
        seen.add(obj.id)
        objects.append(obj)
    return tuple(objects)


def _parse_object(raw: Any, where: _Where, i: int) -> SceneObject:
    at = f"objects[{i}]"
    if not isinstance(raw, dict):
        raise where.error(at, "expected an object")
    object_id = raw.get("id")
    if not isinstance(object_id, str) or not object_id:
        raise where.error(f"{at}.id", "missing")
    at = f"objects[{i}] ({object_id})"
    object_type = raw.get("type")
    if not isinstance(object_type, str) or not object_type:
        raise where.error(f"{at}.type", "missing")
    aabb = raw.get("aabb")
    if not isinstance(aabb, dict):
        raise where.error(f"{at}.aabb", "missing axis-aligned box")
    center = where.vec3(where.require(aabb, "center", f"{at}.aabb.center"), f"{at}.aabb.center")
    size = where.vec3(where.require(aabb, "size", f"{at}.aabb.size"), f"{at}.aabb.size")
    if min(size) < 0:
        raise where.error(f"{at}.aabb.size", f"negative size {size}")
    oobb = raw.get("oobb")
    corners = None
    if oobb is not None:
        if not isinstance(oobb, list) or len(oobb) != 8:
            raise where.error(f"{at}.oobb", "expected 8 corner points or null")
        corners = tuple(where.vec3(c, f"{at}.oobb[{k}]") for k, c in enumerate(oobb))
    parents = raw.get("parent_receptacles") or []
    if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
        raise where.error(f"{at}.parent_receptacles", "expected a list of object ids")
    return SceneObject(
        id=object_id,
        type=object_type,
        position=where.vec3(where.require(raw, "position", f"{at}.position"), f"{at}.position"),
        rotation=where.vec3(raw.get("rotation", {"x": 0, "y": 0, "z": 0}), f"{at}.rotation"),
        aabb_center=center,
        aabb_size=size,
        oobb=corners,
        parent_receptacles=tuple(parents),
        **{flag: bool(raw.get(flag, False)) for flag in _FLAGS},
    )


_FLAGS = ("receptacle", "pickupable", "moveable", "openable", "is_open")


def _parse_reachable(raw: Mapping[str, Any], where: _Where) -> tuple[np.ndarray, list[str]]:
    points = raw.get("reachable_positions")
    if not isinstance(points, list) or not points:
        raise where.error("reachable_positions", "empty or missing: the agent needs somewhere to stand")
    array = []
    for k, point in enumerate(points):
        if not isinstance(point, (list, tuple)) or len(point) != 2:
            raise where.error(f"reachable_positions[{k}]", f"expected [x, z], got {point!r}")
        array.append((where.number(point[0], f"reachable_positions[{k}][0]"),
                      where.number(point[1], f"reachable_positions[{k}][1]")))
    notes: list[str] = []
    reachable = np.asarray(array, dtype=float)
    flags = raw.get("reachable_src")
    if isinstance(flags, list) and len(flags) == len(reachable):
        for k, flag in enumerate(flags):
            if isinstance(flag, bool) or not isinstance(flag, int):
                raise where.error(f"reachable_src[{k}]", f"expected an integer bitmask, got {flag!r}")
        suspect = np.array([f & SUSPECT_REACHABLE_BIT != 0 for f in flags])
        if suspect.any():
            notes.append(f"dropped {int(suspect.sum())} reachable point(s) marked suspect")
            reachable = reachable[~suspect]
    grid = where.number(raw.get("grid_size", 0.25), "grid_size")
    if not 0.01 <= grid <= 5.0:
        raise where.error("grid_size", f"must be 0.01..5 m (AI2-THOR uses 0.25), got {grid}")
    if len(reachable) > 1_000_000 or np.abs(reachable).max() > 1000.0:
        raise where.error("reachable_positions", "more than a million points, or points beyond 1 km: not a room")
    reachable = np.unique(np.round(reachable / grid) * grid, axis=0)
    component = largest_component(reachable, grid)
    if len(component) < len(reachable):
        notes.append(
            f"kept the largest connected component of the reachable grid: {len(component)} of "
            f"{len(reachable)} points ({len(reachable) - len(component)} unconnected point(s) dropped)"
        )
    if len(component) == 0:
        raise where.error("reachable_positions", "no usable points left after dropping suspect ones")
    return component, notes


def largest_component(points: np.ndarray, grid: float) -> np.ndarray:
    """The largest 4-connected component of grid points, sorted by (x, z)."""
    keys = [(round(x / grid), round(z / grid)) for x, z in points]
    remaining = set(keys)
    best: list[tuple[int, int]] = []
    while remaining:
        seed = min(remaining)
        stack, component = [seed], [seed]
        remaining.discard(seed)
        while stack:
            i, j = stack.pop()
            for neighbour in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if neighbour in remaining:
                    remaining.discard(neighbour)
                    stack.append(neighbour)
                    component.append(neighbour)
        if len(component) > len(best):
            best = component
    return np.array(sorted(best), dtype=float).reshape(-1, 2) * grid


# ---------------------------------------------------------------- ai2thor metadata dumps


def scene_from_ai2thor_metadata(
    metadata: Mapping[str, Any],
    reachable_positions: list[Any],
    scene_name: str | None = None,
    source: str = "<ai2thor metadata>",
) -> Scene:
    """Build a Scene from a raw ``event.metadata`` dict and a GetReachablePositions result."""
    name = scene_name or str(metadata.get("sceneName") or "scene")
    where = _Where(source, name)
    raw_objects = metadata.get("objects")
    if not isinstance(raw_objects, list):
        raise where.error("objects", "missing from the metadata")
    agent = metadata.get("agent") or {}
    bounds = metadata.get("sceneBounds") or {}
    corners = np.asarray(bounds.get("cornerPoints") or [], dtype=float)
    if corners.shape != (8, 3):
        raise where.error("sceneBounds.cornerPoints", "missing or not 8 points")
    return parse_scene(
        {
            "scene": name,
            "room_type": _room_type(name),
            "objects": [_object_from_metadata(obj, where, i) for i, obj in enumerate(raw_objects)],
            "reachable_positions": [_reachable_xz(p, where, k) for k, p in enumerate(reachable_positions)],
            "scene_bounds": {"min": corners.min(axis=0).tolist(), "max": corners.max(axis=0).tolist()},
            "agent_start": {
                "position": agent.get("position"),
                "rotation_y": (agent.get("rotation") or {}).get("y", 0.0),
                "horizon": agent.get("cameraHorizon", 0.0),
            },
            "grid_size": 0.25,
        },
        source=source,
        index=0,
    )


def _reachable_xz(point: Any, where: _Where, k: int) -> list[Any]:
    if isinstance(point, Mapping):
        return [point.get("x"), point.get("z")]
    if isinstance(point, (list, tuple)) and len(point) in (2, 3):
        return [point[0], point[-1]]
    raise where.error(f"reachable_positions[{k}]", f"expected {{x, y, z}} or [x, z], got {point!r}")


def _object_from_metadata(obj: Any, where: _Where, i: int) -> dict[str, Any]:
    if not isinstance(obj, Mapping):
        raise where.error(f"objects[{i}]", "expected an object")
    aabb = obj.get("axisAlignedBoundingBox") or {}
    oobb = obj.get("objectOrientedBoundingBox") or {}
    return {
        "id": obj.get("objectId"),
        "type": obj.get("objectType"),
        "position": obj.get("position"),
        "rotation": obj.get("rotation") or {"x": 0, "y": 0, "z": 0},
        "aabb": {"center": aabb.get("center"), "size": aabb.get("size")} if aabb else None,
        "oobb": oobb.get("cornerPoints") if oobb else None,
        "parent_receptacles": obj.get("parentReceptacles") or [],
        "receptacle": obj.get("receptacle", False),
        "pickupable": obj.get("pickupable", False),
        "moveable": obj.get("moveable", False),
        "openable": obj.get("openable", False),
        "is_open": obj.get("isOpen", False),
    }


def _room_type(name: str) -> str:
    digits = "".join(ch for ch in name if ch.isdigit())
    number = int(digits) if digits else 0
    return {0: "Kitchen", 2: "LivingRoom", 3: "Bedroom", 4: "Bathroom"}.get(number // 100, "Unknown")


def scene_to_json(scene: Scene) -> dict[str, Any]:
    """A Scene in the documented file format (the inverse of ``parse_scene``)."""

    def xyz(v: tuple[float, float, float]) -> dict[str, float]:
        return {"x": v[0], "y": v[1], "z": v[2]}

    return {
        "scene": scene.name,
        "room_type": scene.room_type,
        "scene_bounds": {"min": list(scene.bounds_min), "max": list(scene.bounds_max)},
        "agent_start": _start_to_json(scene.agent_start),
        "grid_size": scene.grid_size,
        "reachable_positions": scene.reachable.tolist(),
        "objects": [
            {
                "id": o.id,
                "type": o.type,
                "position": xyz(o.position),
                "rotation": xyz(o.rotation),
                "aabb": {"center": xyz(o.aabb_center), "size": xyz(o.aabb_size)},
                "oobb": [list(c) for c in o.oobb] if o.oobb else None,
                "parent_receptacles": list(o.parent_receptacles),
                **{flag: getattr(o, flag) for flag in _FLAGS},
            }
            for o in scene.objects
        ],
        **({HOUSE_FIELD: house_to_json(scene.house)} if scene.house is not None else {}),
    }
