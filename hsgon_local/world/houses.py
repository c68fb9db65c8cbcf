"""Multi-room houses composed from real rooms: rooms side by side, joined by doorways cut through the shared walls.

A house is an ordinary :class:`~hsgon_local.world.scenes.Scene` (room type ``"House"``) whose ``house``
field lists its rooms (name, room type, offset, bounds, start) and its doorways, so the renderer,
the planner and the episode generator serve it as they serve a room. Composition never moves an
object within its room, never rotates a room and never invents furniture: it only translates whole
rooms and adds the reachable grid points that walk through each doorway.

Rules (every threshold is a constant below):

1. Rooms. Only rooms of a scene file take part (a scene that is itself a house is skipped); with the
   built-in scenes only the real iTHOR rooms (``FloorPlan*``), not the demo rooms. A house has 2 to 4
   rooms (``--rooms``), each room type at most once, drawn with a seeded generator; the same set of
   rooms in the same order is never drawn twice.
2. Placement. Two rooms stand side by side, across one of the first room's four walls. A house of 3-4 rooms is
   laid out as flats are: a hub that the other rooms open onto. The hub is the living room when one is drawn,
   else the room with the most reachable points; it is placed first, and each other room, in the order drawn,
   stands beside the hub. Where no side and shift of the hub's walls can take a room (the hub's walls are full, or
   the room would overlap one placed), the room falls back to the chain: it stands beside the room placed just
   before it (then any room placed earlier, latest first); a house where some room finds no place at all is not
   composed (another draw is tried). A room never overlaps a room already placed (bounds at least ``MIN_WALL``
   apart). Each room is translated by a whole number of grid steps (0.25 m) along x and z, so every reachable
   grid stays on one lattice, and vertically so that its floor (the top of its ``Floor`` object) is at y = 0. The
   new room's near wall stands the fewest grid steps that leave at least ``MIN_WALL`` (0.1 m) beyond its
   neighbour's wall; the wall between them fills that gap. Every room joins the house through exactly one doorway,
   so a house of n rooms has n - 1 doorways and every room is reachable.
3. Doorways. A doorway is ``DOOR_WIDTH`` (0.9 m) wide and ``DOOR_HEIGHT`` (2.1 m) high, centred on a
   grid row that crosses both walls. A row can hold a door on a room's wall when (a) the room's
   reachable point on that row nearest the wall is within ``DOOR_REACH`` (0.25 m, one grid step) of
   the room's reachable point nearest that wall on any row (the free floor reaches as far there as
   anywhere: the iTHOR scene bounds, where our walls stand, lie 0.3-1.5 m beyond the real walls) and
   within ``WALL_REACH`` (1.5 m) of the wall, (b) the door lies within the wall with ``JAMB`` (0.1 m) to spare at
   both ends, and (c) no object's box (other than the floor) enters the door's volume: the door
   width, from that reachable point to the wall, floor to door height. The side and the next room's
   offset along the wall are drawn among those that give at least one row valid on both walls (and
   no overlap), then the row among those.
4. Joining. The grid points of the door's row between the two rooms' reachable points nearest the
   wall become reachable (a one-point-wide passage: the planner walks through it, and it is the
   narrow passage that room segmentation looks for). A house whose grid is not one 4-connected
   component is a bug, not a house.
5. Objects keep their room-relative pose: position, boxes and oriented-box corners move with the
   room's offset; rotations stay. Ids become ``ROOM/id`` (parent links too), so ids stay unique.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import random
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hsgon_local.types import Pose
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import write_atomic
from hsgon_local.world.scenes import (
    SCENES_FORMAT,
    Doorway,
    HouseLayout,
    HouseRoom,
    Scene,
    SceneObject,
    SceneSet,
    largest_component,
    scene_to_json,
)

HOUSE_ROOM_TYPE = "House"
DOOR_WIDTH = 0.9  # metres
DOOR_HEIGHT = 2.1  # metres above the floor
DOOR_REACH = 0.25  # metres; the door row's reachable point comes this close to the room's farthest one towards the wall
WALL_REACH = 1.5  # metres; and at most this far from the wall (the scene bounds)
JAMB = 0.1  # metres of wall kept at each side of a door
MIN_WALL = 0.1  # metres; the thinnest wall between two rooms
MAX_ATTEMPTS_PER_HOUSE = 200  # draws tried for one house before giving up on the request
ITHOR_ROOM_NAME = re.compile(r"FloorPlan\d+$")
DEFAULT_ROOMS = (2, 4)
DEFAULT_COUNT = 10
DEFAULT_SEED = 2024
MAX_COUNT = 10_000


class ComposeError(UserError, ValueError):
    """Houses can't be composed as asked; the message names the option or the file."""


@dataclass(frozen=True)
class _Side:
    """A room's wall facing +u (sign 1) or -u (sign -1), in the room's own coordinates."""

    wall: float  # the wall's u coordinate
    rows: dict[int, float]  # grid row index along v -> u of the room's reachable point nearest the wall


def ithor_rooms(scenes: SceneSet) -> list[Scene]:
    """The real iTHOR rooms of a scene set (rule 1, the built-in default)."""
    return [scene for scene in scenes.values() if ITHOR_ROOM_NAME.match(scene.name) and scene.house is None]


def floor_top(scene: Scene) -> float:
    floors = [float(obj.aabb_max[1]) for obj in scene.objects if obj.type == "Floor"]
    return max(floors) if floors else 0.0


def door_rows(scene: Scene, axis: int, sign: int) -> _Side:
    """Rule 3 for one wall: the grid rows (along the other axis) that can hold a door, in room coordinates."""
    grid = scene.grid_size
    other = 2 - axis
    wall = scene.bounds_max[axis] if sign > 0 else scene.bounds_min[axis]
    span = (scene.bounds_min[other] + JAMB + DOOR_WIDTH / 2.0, scene.bounds_max[other] - JAMB - DOOR_WIDTH / 2.0)
    points = scene.reachable[:, [0, 1]]
    u, v = points[:, 0 if axis == 0 else 1], points[:, 1 if axis == 0 else 0]
    extreme = float(u.max() if sign > 0 else u.min())
    floor = floor_top(scene)
    boxes = [(obj.aabb_min, obj.aabb_max) for obj in scene.objects if obj.type != "Floor"]
    rows: dict[int, float] = {}
    for row in sorted({round(value / grid) for value in v}):
        centre = row * grid
        if not span[0] <= centre <= span[1]:
            continue
        on_row = u[np.abs(v - centre) < 1e-6]
        near = float(on_row.max() if sign > 0 else on_row.min())
        if abs(extreme - near) > DOOR_REACH + 1e-9 or abs(wall - near) > WALL_REACH:
            continue
        lo_u, hi_u = min(near, wall), max(near, wall)
        volume_lo = {axis: lo_u, other: centre - DOOR_WIDTH / 2.0, 1: floor}
        volume_hi = {axis: hi_u, other: centre + DOOR_WIDTH / 2.0, 1: floor + DOOR_HEIGHT}
        if not any(all(lo[k] < volume_hi[k] and hi[k] > volume_lo[k] for k in (0, 1, 2)) for lo, hi in boxes):
            rows[row] = near
    return _Side(wall=float(wall), rows=rows)


@dataclass
class _Placed:
    scene: Scene
    offset: tuple[float, float, float]

    def shift(self, point: Iterable[float]) -> tuple[float, float, float]:
        x, y, z = point
        return (x + self.offset[0], y + self.offset[1], z + self.offset[2])

    def extent(self, axis: int) -> tuple[float, float]:
        return (self.scene.bounds_min[axis] + self.offset[axis], self.scene.bounds_max[axis] + self.offset[axis])


@dataclass(frozen=True)
class _Attachment:
    """One way to put the next room beside the previous one: across the previous room's wall facing
    ``sign`` along ``axis``, shifted by ``shift`` grid rows along the other axis; ``rows`` can hold the door."""

    axis: int
    sign: int
    steps_u: int
    shift: int
    rows: tuple[int, ...]


def _attachments(prev: _Placed, room: Scene, placed: list[_Placed]) -> list[_Attachment]:
    """Rule 2-3: every side, shift and door row that joins ``room`` to ``prev`` without overlapping a placed room."""
    grid = room.grid_size
    out = []
    for axis in (0, 2):
        other = 2 - axis
        for sign in (1, -1):
            far, near = door_rows(prev.scene, axis, sign), door_rows(room, axis, -sign)
            prev_v = round(prev.offset[other] / grid)
            wall = far.wall + prev.offset[axis]
            if sign > 0:
                steps_u = math.ceil((wall + MIN_WALL - near.wall) / grid - 1e-9)
            else:
                steps_u = math.floor((wall - MIN_WALL - near.wall) / grid + 1e-9)
            shifts: dict[int, set[int]] = {}
            for a in far.rows:
                for b in near.rows:
                    shifts.setdefault(a + prev_v - b, set()).add(a + prev_v)
            for shift, rows in sorted(shifts.items()):
                offset = [0.0, 0.0, 0.0]
                offset[axis], offset[other] = steps_u * grid, shift * grid
                candidate = _Placed(room, (offset[0], 0.0, offset[2]))
                if not any(_overlap(candidate, other_room) for other_room in placed):
                    out.append(_Attachment(axis, sign, steps_u, shift, tuple(sorted(rows))))
    return out


def _overlap(a: _Placed, b: _Placed) -> bool:
    """Whether two rooms' x-z bounds come closer than a wall's thickness."""
    return all(a.extent(k)[0] < b.extent(k)[1] + MIN_WALL - 1e-9 and b.extent(k)[0] < a.extent(k)[1] + MIN_WALL - 1e-9
               for k in (0, 2))


def hub_first(rooms: list[Scene]) -> list[Scene]:
    """Rule 2's order: 2 rooms as drawn; 3-4 rooms the hub (the living room, else the most reachable points) first."""
    if len(rooms) < 3:
        return list(rooms)
    living = [room for room in rooms if room.room_type == "LivingRoom"]
    hub = living[0] if living else max(rooms, key=lambda room: len(room.reachable))  # max keeps the first of ties
    return [hub] + [room for room in rooms if room is not hub]


def _place_rooms(
    rooms: list[Scene], rng: random.Random
) -> tuple[list[_Placed], list[Doorway], list[tuple[float, float]]] | None:
    """Rules 2-4: rooms[0] is the hub; each other room beside it, else beside the latest placed room that takes it,
    through one doorway; None when some room can't be joined to any."""
    grid = rooms[0].grid_size
    placed = [_Placed(rooms[0], (0.0, -floor_top(rooms[0]), 0.0))]
    doors: list[Doorway] = []
    passage: list[tuple[float, float]] = []
    for room in rooms[1:]:
        neighbours = [placed[0]] + placed[:0:-1]  # the hub, then the chain: latest placed first
        found = next(((prev, options) for prev in neighbours if (options := _attachments(prev, room, placed))), None)
        if found is None:
            return None
        prev, options = found
        pick = rng.choice(options)
        row = rng.choice(pick.rows)
        axis, other = pick.axis, 2 - pick.axis
        offset = [0.0, -floor_top(room), 0.0]
        offset[axis], offset[other] = pick.steps_u * grid, pick.shift * grid
        current = _Placed(room, (offset[0], offset[1], offset[2]))
        prev_near = door_rows(prev.scene, axis, pick.sign).rows[row - round(prev.offset[other] / grid)] + prev.offset[axis]
        room_near = door_rows(room, axis, -pick.sign).rows[row - pick.shift] + offset[axis]
        low, high = (prev, current) if pick.sign > 0 else (current, prev)
        u_from, u_to = sorted((prev_near, room_near))
        v = row * grid
        for step in range(round(u_from / grid) + 1, round(u_to / grid)):
            passage.append((step * grid, v) if axis == 0 else (v, step * grid))
        wall = (low.extent(axis)[1], high.extent(axis)[0])
        centre_u = (wall[0] + wall[1]) / 2.0
        doors.append(Doorway(rooms=(low.scene.name, high.scene.name), center=(centre_u, v) if axis == 0 else (v, centre_u),
                             normal="x" if axis == 0 else "z", width=DOOR_WIDTH, height=DOOR_HEIGHT, wall=wall))
        placed.append(current)
    return placed, doors, passage


def _moved_object(obj: SceneObject, place: _Placed) -> SceneObject:
    prefix = place.scene.name + "/"
    return SceneObject(
        id=prefix + obj.id,
        type=obj.type,
        position=place.shift(obj.position),
        rotation=obj.rotation,
        aabb_center=place.shift(obj.aabb_center),
        aabb_size=obj.aabb_size,
        oobb=tuple(place.shift(corner) for corner in obj.oobb) if obj.oobb is not None else None,
        parent_receptacles=tuple(prefix + parent for parent in obj.parent_receptacles),
        receptacle=obj.receptacle,
        pickupable=obj.pickupable,
        moveable=obj.moveable,
        openable=obj.openable,
        is_open=obj.is_open,
    )


def _moved_pose(pose: Pose, place: _Placed) -> Pose:
    x, y, z = place.shift((pose.x, pose.y, pose.z))
    return Pose(x, y, z, pose.yaw, pose.horizon)


def compose_house(name: str, rooms: list[Scene], rng: random.Random) -> Scene | None:
    """One house from the rooms drawn (rule 2: ordered hub first); None when some room can't be joined."""
    grids = {room.grid_size for room in rooms}
    if len(grids) != 1:
        raise ComposeError(f"rooms {', '.join(r.name for r in rooms)} have different grid sizes {sorted(grids)}")
    rooms = hub_first(rooms)
    layout = _place_rooms(rooms, rng)
    if layout is None:
        return None
    placed, doors, passage = layout
    grid = rooms[0].grid_size
    objects = tuple(_moved_object(obj, place) for place in placed for obj in place.scene.objects)
    points = [place.scene.reachable + np.array([place.offset[0], place.offset[2]]) for place in placed]
    reachable = np.unique(np.round(np.concatenate([*points, np.array(passage).reshape(-1, 2)]) / grid) * grid, axis=0)
    if len(largest_component(reachable, grid)) != len(reachable):
        raise AssertionError(f"{name}: the composed grid is not one connected component (rule 4)")
    house_rooms = tuple(
        HouseRoom(place.scene.name, place.scene.room_type, place.offset, place.shift(place.scene.bounds_min),
                  place.shift(place.scene.bounds_max), _moved_pose(place.scene.agent_start, place))
        for place in placed
    )
    lows = np.array([room.bounds_min for room in house_rooms]).min(axis=0)
    highs = np.array([room.bounds_max for room in house_rooms]).max(axis=0)
    return Scene(
        name=name,
        room_type=HOUSE_ROOM_TYPE,
        objects=objects,
        reachable=reachable[np.lexsort((reachable[:, 1], reachable[:, 0]))],
        grid_size=grid,
        bounds_min=tuple(float(v) for v in lows),  # type: ignore[arg-type]
        bounds_max=tuple(float(v) for v in highs),  # type: ignore[arg-type]
        agent_start=_moved_pose(rooms[0].agent_start, placed[0]),
        notes=[_layout_note(rooms, doors)],
        house=HouseLayout(house_rooms, tuple(doors)),
    )


def _layout_note(rooms: list[Scene], doors: list[Doorway]) -> str:
    listed = " + ".join(f"{r.name} ({r.room_type})" for r in rooms)
    if len(rooms) < 3:
        return f"composed from {listed}, each room beside the previous one through a doorway"
    onto_hub = sum(rooms[0].name in door.rooms for door in doors)
    return (f"composed from {listed}: {onto_hub} of the other {len(rooms) - 1} rooms open onto the hub "
            f"{rooms[0].name}, the rest onto a room placed before them, each through one doorway")


def parse_room_range(text: str) -> tuple[int, int]:
    """``--rooms``: "N" or "A-B", 2 <= A <= B <= 4."""
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if not match:
        raise ComposeError(f"--rooms {text!r}: expected a number or a range such as 2-4")
    low = int(match.group(1))
    high = int(match.group(2) or low)
    if not 2 <= low <= high <= 4:
        raise ComposeError(f"--rooms {text!r}: a house has 2 to 4 rooms (e.g. --rooms 2-4 or --rooms 2)")
    return low, high


def compose_houses(rooms: list[Scene], count: int = DEFAULT_COUNT, room_range: tuple[int, int] = DEFAULT_ROOMS,
                   seed: int = DEFAULT_SEED) -> list[Scene]:
    """``count`` houses from ``rooms`` (rule 1): deterministic for a seed and the rooms given."""
    if not 1 <= count <= MAX_COUNT:
        raise ComposeError(f"--count {count}: must be 1..{MAX_COUNT}")
    by_type: dict[str, list[Scene]] = {}
    for room in rooms:
        by_type.setdefault(room.room_type, []).append(room)
    types = sorted(by_type)
    low, high = room_range
    if len(types) < 2:  # --rooms takes 2..4: no --rooms value can help, only another scene file
        raise ComposeError(f"--scenes: the scene file holds {'one room type' if types else 'no room type'} "
                           f"({', '.join(types) or 'none'}); a house joins rooms of 2 to 4 different types, so give a "
                           "scene file with more room types (without --scenes: the built-in iTHOR rooms)")
    if len(types) < low:
        raise ComposeError(f"--rooms {low}-{high}: the scene file holds {len(types)} room types "
                           f"({', '.join(types)}); a house takes each type at most once, so ask for "
                           f"--rooms {'2' if len(types) == 2 else f'2-{len(types)}'} or give a scene file with more "
                           "room types")
    high = min(high, len(types))
    rng = random.Random(f"houses:{seed}")
    houses: list[Scene] = []
    used: set[tuple[str, ...]] = set()
    for index in range(count):
        house = None
        for _ in range(MAX_ATTEMPTS_PER_HOUSE):
            chosen_types = rng.sample(types, rng.randint(low, high))
            chosen = [rng.choice(by_type[t]) for t in chosen_types]
            key = tuple(sorted(room.name for room in chosen))
            if key in used:
                continue
            house = compose_house(f"House{index:03d}", chosen, rng)
            if house is not None:
                used.add(key)
                break
        if house is None:
            raise ComposeError(f"--count {count}: only {len(houses)} distinct houses could be composed from these "
                               f"rooms; ask for fewer")
        houses.append(house)
    return houses


def room_of_object(scene: Scene, obj: SceneObject) -> str | None:
    """The house room holding an object's box centre; None outside every room (or not a house)."""
    if scene.house is None:
        return None
    room = scene.house.room_at(obj.aabb_center[0], obj.aabb_center[2])
    return room.name if room is not None else None


def house_file_content(houses: list[Scene], generator: dict[str, object]) -> dict[str, object]:
    """A scene file (``ithor_offline_scenes/v1``) holding the houses, with how they were made."""
    return {"format": SCENES_FORMAT, "generator": generator, "scenes": [scene_to_json(house) for house in houses]}


def write_house_file(content: dict[str, object], path: Path) -> None:
    """JSON, or gzip-compressed JSON for ``.gz``; the same content gives the same bytes (gzip mtime 0)."""
    payload = (json.dumps(content, separators=(",", ":")) + "\n").encode("utf-8")
    if path.name.endswith(".gz"):  # GzipFile, not gzip.compress: its header (OS byte) is the committed file's
        buffer = io.BytesIO()
        with gzip.GzipFile(filename="", mode="wb", fileobj=buffer, mtime=0, compresslevel=9) as zipped:
            zipped.write(payload)
        payload = buffer.getvalue()
    write_atomic(path, payload)  # whole or not at all: an earlier file survives a full disk
