"""Scene preparation for the box renderer: which objects are drawn, as which boxes, and what shows through what.

Everything here depends on the scene alone (no camera): :class:`hsgon_local.world.render.Renderer`
calls :func:`prepare_scene` once per scene and rasterises the result. Each rule is a function
that can be run and tested alone. This module draws nothing and never looks at a camera pose.

Every object is a box: its oriented box where the scene gives one (``oobb``, 8 corner
points; its centre and 3 axes are derived from the corners; one within 2 degrees of the
world axes is drawn world-aligned), else its axis-aligned box; every box is at least 1 cm
thick (:func:`object_box`). The room shell is the scene bounds box seen from the inside (walls
at the bounds, ceiling at ``bounds_max.y``) except for its floor, which sits at the top of the
scene's ``Floor`` object where there is one: the iTHOR bounds reach 6 cm to 1.2 m below the real
floor. Objects of type ``Floor`` are not drawn (the shell's floor replaces them); wall-mounted
things (windows, paintings, light switches, ...) are.

Rules, chosen on and checked against the 60 real iTHOR scenes (tests/test_render.py):

1. Closed containers hide their contents (:func:`hidden_objects`). A *closed container* is a
   receptacle that is openable and not open (iTHOR: Cabinet, Drawer, Fridge, Microwave, Safe,
   LaundryHamper; Box when shut). An object is *hidden* (never drawn) when a closed container on
   its parent-receptacle chain (parents, their parents, ...) holds the object's box centre,
   within 2 cm, and is bigger than the object. These tests guard against bogus parent links:
   FloorPlan19's Fridge lists two Cabinets and a Drawer among its parents, FloorPlan310's wall
   cabinets are each other's parents, and FloorPlan8's and FloorPlan9's wall cabinets have the
   Mug or Cup inside them as parent (the chain never returns to the object itself). A closed
   container is drawn as a solid box.
2. Surfaces and shelving show what is on them (:func:`clip_receptacles`): any other object R
   that isn't itself pickupable has its box top lowered to the lowest bottom of its *contents*
   (kept at least 2 mm tall; the drop in metres is recorded). R's contents are the drawn objects
   that list R as a parent, or list another receptacle whose box centre lies inside R's box (the
   SinkBasin in a Sink, the Shelf in a ShelvingUnit or Desk hutch), counted where their x-z box
   overlaps R's footprint by 1 cm or more both ways and their bottom is at most 2 cm below R's
   bottom (a thing resting on R can't reach under it: FloorPlan19's Fridge, "on" a CounterTop,
   doesn't count). Thin CounterTop slabs barely change; Sink, SinkBasin, ShelvingUnit, Bed
   (which loses its headboard), Desk, Dresser and the like open up, so what sits on them is on
   top of the box that holds it. A Shelf's box is the compartment above the board, so a Shelf
   is drawn as a 2 cm board at its bottom even when empty. Vessels (pickupable receptacles: Pot,
   Bowl, Mug, Box, ...) keep their shape: their contents show through them by rule 3. Oriented
   boxes tilted more than 18 degrees are not clipped.
3. Guests show through their hosts ("x-ray", :func:`guests`: object -> hosts). What still sits
   inside a bigger box after rule 2 is drawn in front of that box wherever a ray hits both: a
   pickupable object whose centre lies inside (a DishSponge in a Sink basin that the Cabinet
   below overlaps, desk items inside a tucked-in Chair's box, a Dumbbell under a Desk), or any
   object whose whole box lies inside (within 2 cm): a Drawer in its Dresser, a Shelf in its
   ShelvingUnit, a Cabinet under its Sink, Blinds in their Window; such furniture-in-furniture
   shows through the host's sides only, so a dresser's top stays the dresser's. The host is
   drawn everywhere else.
4. Walkable floor is kept free (:func:`carve`). iTHOR gives L- and U-shaped counters (and some
   desks) one box over the whole corner, which would put a slab over the floor the agent walks
   on. A world-aligned box that starts below 1.8 m and has at least 2 reachable grid points 10
   cm or more inside its footprint is split into pieces that leave free the 0.25 m grid cell of
   every reachable point (object -> number of pieces). A point is at least the agent's radius
   (~0.2 m) from any obstacle, so the cell (corner 0.18 m from the point) never cuts a real
   object. CounterTops also get a hole over each SinkBasin, so what lies in the basin can be seen.
5. A wall-mounted thing (Window, Painting, Mirror, Poster, LightSwitch, Blinds, Curtains) whose
   box is more than 0.3 m deep both ways is cut to a slab at the box face nearest its position
   (:func:`flatten_to_wall`): some corner windows span the room (FloorPlan320).
6. Draw order: biggest first (summed over an object's pieces), so that smaller boxes win ties on
   shared faces (drawer fronts on a dresser, pictures flush with a wall) and hosts come before
   their guests.
7. Houses (a scene with a ``house`` layout, :mod:`hsgon_local.world.houses`) get a shell per room
   (:func:`house_shell_parts`): four wall slabs just outside the room's bounds, ``WALL_THICKNESS``
   (0.15 m) thick, from the floor to ``WALL_THICKNESS`` above the room's ceiling, and a ceiling slab
   at the room's ``bounds_max.y``. A wall with a doorway fills the whole gap to the next room (the
   doorway's ``wall`` extent) and has the door's opening (width x height, from the floor) cut out, so
   a camera at a doorway sees both rooms; a wall with two doorways (to two rooms at different gaps)
   stays thin and each door gets a reveal filling its own gap, ``JAMB_REVEAL`` (0.1 m) beside the
   opening. The scene's own shell (its bounds, widened by the walls)
   stays behind them. Shell slabs are drawn first and show as wall or ceiling (instance -1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hsgon_local.world.scenes import Doorway, Scene, SceneObject

MIN_THICKNESS = 0.01  # metres; boxes are at least this thick (1 cm) along every axis
CONTAIN_TOLERANCE = 0.02  # metres, for "the centre lies inside the container"
SNAP_COS = math.cos(math.radians(2.0))  # oriented boxes within 2 degrees of the world axes are drawn world-aligned
WALL_MOUNTED = frozenset({"Window", "Painting", "Mirror", "Poster", "LightSwitch", "Blinds", "Curtains"})
WALL_SLAB = 0.3  # metres; a wall-mounted box deeper than this both ways is cut to a slab at its wall
GUEST_MARGIN = 0.0  # metres; a centre this far inside another box makes the object that box's guest
CLIP_FLOOR = 0.002  # metres; a clipped box keeps at least this much height
FOOTPRINT_OVERLAP = 0.01  # metres; contents overlapping a box's x-z footprint by less don't lower its top
BOARD_TYPES = frozenset({"Shelf"})  # boxes that are compartments: drawn as a board at their bottom
BOARD_THICKNESS = 0.02  # metres
BASIN_TYPES = frozenset({"SinkBasin", "BathtubBasin"})  # countertops get a hole over these
AGENT_HEIGHT = 1.8  # metres; boxes whose bottom is higher than this above the floor are never carved
CARVE_MARGIN = 0.1  # metres; reachable points this far inside a box's footprint count as inside it
CARVE_MIN_POINTS = 2  # boxes with fewer reachable points inside are left whole
TILT_LIMIT_DEGREES = 18.0  # oriented boxes tilted more than this are never clipped
WALL_THICKNESS = 0.15  # metres; house walls that don't face another room
JAMB_REVEAL = 0.1  # metres of wall beside a door's opening, filling the gap to its room, on a wall with two doors
WALL, FLOOR, CEILING = 0, 1, 2  # shell rows after the objects: part index n + these

Box = tuple[np.ndarray, np.ndarray, np.ndarray]  # centre (3,), axes (3, 3) as columns, half sizes (3,)
Part = tuple[int, Box]  # (object index, one box it is drawn as)

# corner k of a box has the sign pattern of bit 0 (axis 0), bit 1 (axis 1), bit 2 (axis 2)
CORNER_SIGNS = np.array([[1.0 if k & (1 << a) else -1.0 for a in range(3)] for k in range(8)])


@dataclass
class PreparedScene:
    """What the rasteriser needs from a scene: the parts in draw order and what each rule did."""

    hidden: frozenset[int]  # rule 1: objects never drawn
    flattened: frozenset[int]  # rule 5: wall-mounted boxes cut to a slab
    clipped: dict[int, float]  # rule 2: object -> metres its top was lowered
    carved: dict[int, int]  # rule 4: object -> number of pieces
    xray: dict[int, frozenset[int]]  # rule 3: guest -> hosts
    boxes: dict[int, Box]  # drawn object -> its box after rules 2 and 5 (before carving)
    parts: list[Part]  # the boxes drawn, in draw order (rules 6 and 7; house shell parts have index n + WALL/CEILING)
    shell_min: np.ndarray  # the room shell box, floor at the Floor object's top
    shell_max: np.ndarray


def prepare_scene(scene: Scene) -> PreparedScene:
    """Apply rules 1-6 to a scene."""
    objects = scene.objects
    hidden = hidden_objects(scene)
    drawn = [i for i, obj in enumerate(objects) if obj.type != "Floor" and i not in hidden]

    boxes = {i: object_box(objects[i]) for i in drawn}
    flattened = frozenset(i for i in drawn if objects[i].type in WALL_MOUNTED and flatten_to_wall(boxes, i, objects[i]))
    boxes = {i: (c, a, np.maximum(h, MIN_THICKNESS / 2.0)) for i, (c, a, h) in boxes.items()}
    clipped = clip_receptacles(scene, boxes, drawn)
    shell_min, shell_max = room_shell(scene)

    # the boxes actually drawn ("parts"): one per object, or several where carving split it
    carved: dict[int, int] = {}
    parts: list[Part] = []
    basins = [np.array([lo[0], hi[0], lo[2], hi[2]]) for lo, hi in
              (world_extent(*boxes[i]) for i in drawn if objects[i].type in BASIN_TYPES)]
    for i in drawn:
        holes = basins if objects[i].type == "CounterTop" else []
        pieces = carve(scene, boxes[i], shell_min[1], holes) if is_axis_aligned(boxes[i][1]) else None
        if pieces is None:
            parts.append((i, boxes[i]))
        else:
            carved[i] = len(pieces)
            parts.extend((i, piece) for piece in pieces)
    volume: dict[int, float] = {}
    for i, (_, _, half) in parts:
        volume[i] = volume.get(i, 0.0) + float(np.prod(2.0 * half))
    parts.sort(key=lambda part: (-volume[part[0]], part[0]))
    xray = guests(scene, parts, volume)
    if scene.house is not None:
        parts = house_shell_parts(scene, float(shell_min[1])) + parts
        shell_min[[0, 2]] -= WALL_THICKNESS
        shell_max[[0, 2]] += WALL_THICKNESS
        shell_max[1] += WALL_THICKNESS
    return PreparedScene(hidden=hidden, flattened=flattened, clipped=clipped, carved=carved, xray=xray, boxes=boxes,
                         parts=parts, shell_min=shell_min, shell_max=shell_max)


def house_shell_parts(scene: Scene, floor_y: float) -> list[Part]:
    """Rule 7: each room's walls (with door openings) and ceiling as world-aligned boxes."""
    assert scene.house is not None
    n = len(scene.objects)
    t = WALL_THICKNESS
    parts: list[Part] = []
    for room in scene.house.rooms:
        lo, hi = np.array(room.bounds_min, dtype=float), np.array(room.bounds_max, dtype=float)
        top = hi[1] + t
        for axis in (0, 2):
            for sign in (-1, 1):
                face = hi[axis] if sign > 0 else lo[axis]
                doors = [d for d in scene.house.doorways if d.normal == "xz"[axis // 2] and room.name in d.rooms
                         and abs((d.wall[0] if sign > 0 else d.wall[1]) - face) < 1e-6]
                for box_lo, box_hi in _room_wall(axis, sign, face, (lo[2 - axis] - t, hi[2 - axis] + t),
                                                 (floor_y, top), doors):
                    parts.append((n + WALL, ((box_lo + box_hi) / 2.0, np.eye(3), (box_hi - box_lo) / 2.0)))
        ceiling_lo = np.array([lo[0] - t, hi[1], lo[2] - t])
        ceiling_hi = np.array([hi[0] + t, top, hi[2] + t])
        parts.append((n + CEILING, ((ceiling_lo + ceiling_hi) / 2.0, np.eye(3), (ceiling_hi - ceiling_lo) / 2.0)))
    return parts


def _room_wall(axis: int, sign: int, face: float, along: tuple[float, float], height: tuple[float, float],
               doors: list[Doorway]) -> list[tuple[np.ndarray, np.ndarray]]:
    """One wall of a room (its face at ``face`` along ``axis``, facing ``sign``) as boxes (lo, hi), door openings cut."""
    other = 2 - axis
    openings = [(d.center[other // 2] - d.width / 2.0, d.center[other // 2] + d.width / 2.0, height[0] + d.height)
                for d in doors]
    if len(doors) == 1:  # the wall fills the gap to the next room
        slabs = [(doors[0].wall, along)]
    else:  # no door or several: a wall WALL_THICKNESS thick (thinner than any gap), each door's reveal filling its gap
        thick = min([WALL_THICKNESS] + [d.wall[1] - d.wall[0] for d in doors])
        slabs = [((face, face + thick) if sign > 0 else (face - thick, face), along)]
        slabs += [(d.wall, (o[0] - JAMB_REVEAL, o[1] + JAMB_REVEAL)) for d, o in zip(doors, openings, strict=True)]
    boxes = []
    for depth, span in slabs:
        for a, b in _wall_pieces(span, height, [o for o in openings if span[0] < o[0] < span[1]]):
            box_lo, box_hi = np.zeros(3), np.zeros(3)
            box_lo[axis], box_hi[axis] = depth
            box_lo[other], box_hi[other] = a[0], b[0]
            box_lo[1], box_hi[1] = a[1], b[1]
            boxes.append((box_lo, box_hi))
    return boxes


def _wall_pieces(
    along: tuple[float, float], height: tuple[float, float], openings: list[tuple[float, float, float]]
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """A wall (along x height) minus door openings (from, to, top; each from the floor): rectangles
    ((along0, y0), (along1, y1))."""
    pieces = []
    start = along[0]
    for a, b, top in sorted(openings):
        if a > start:
            pieces.append(((start, height[0]), (a, height[1])))
        if top < height[1]:
            pieces.append(((a, top), (b, height[1])))
        start = b
    if start < along[1]:
        pieces.append(((start, height[0]), (along[1], height[1])))
    return pieces


def room_shell(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The shell box: walls at the bounds, ceiling at bounds_max.y, floor at the Floor object's top."""
    floors = [obj for obj in scene.objects if obj.type == "Floor"]
    shell_min = np.array(scene.bounds_min, dtype=float)
    shell_max = np.array(scene.bounds_max, dtype=float)
    if floors:
        floor_top = max(float(obj.aabb_max[1]) for obj in floors)
        if shell_min[1] < floor_top < shell_max[1]:
            shell_min[1] = floor_top
    return shell_min, shell_max


def is_closed_container(obj: SceneObject) -> bool:
    return obj.receptacle and obj.openable and not obj.is_open


def object_box(obj: SceneObject) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The box an object is drawn as, before clipping: centre (3,), axes (3, 3) as columns, half sizes (3,).

    The oriented box where ``oobb`` holds 8 usable corners, else the axis-aligned box; an
    oriented box whose axes are the world axes comes back with identity axes.
    """
    if obj.oobb is not None:
        box = _box_from_corners(np.asarray(obj.oobb, dtype=float))
        if box is not None:
            return box
    return (np.asarray(obj.aabb_center, dtype=float), np.eye(3), np.maximum(np.asarray(obj.aabb_size) / 2.0, 0.0))


def _box_from_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    if corners.shape != (8, 3) or not np.all(np.isfinite(corners)):
        return None
    centre = corners.mean(axis=0)
    edges = corners[1:] - corners[0]
    lengths = np.sqrt((edges * edges).sum(axis=1))
    order = [i for i in np.argsort(lengths).tolist() if lengths[i] > 1e-4]
    if not order:
        return None
    first = edges[order[0]] / lengths[order[0]]
    units = edges[order[1:]] / lengths[order[1:], None]
    square = np.flatnonzero(np.abs(units @ first) < 0.05)
    if not len(square):  # all corners on one line: give up on the oriented box
        return None
    second = units[square[0]] - (units[square[0]] @ first) * first
    second /= np.sqrt(second @ second)
    third = np.array([
        first[1] * second[2] - first[2] * second[1],
        first[2] * second[0] - first[0] * second[2],
        first[0] * second[1] - first[1] * second[0],
    ])
    axes = np.stack([first, second, third], axis=1)
    half = np.abs((corners - centre) @ axes).max(axis=0)
    rebuilt = centre + (CORNER_SIGNS * half) @ axes.T
    gaps = corners[:, None, :] - rebuilt[None, :, :]
    if np.sqrt((gaps * gaps).sum(axis=2)).min(axis=1).max() > 0.01:  # not a box
        return None
    magnitude = np.abs(axes)
    if np.all(magnitude.max(axis=0) > SNAP_COS):  # (nearly) axis-aligned: the corners' world box
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        return (lo + hi) / 2.0, np.eye(3), (hi - lo) / 2.0
    # sort the axes so that axis k is the one closest to world axis k, keeping a proper frame
    order = _closest_world_order(magnitude)
    axes, half = axes[:, order], half[order]
    for k in range(3):
        if axes[k, k] < 0:
            axes[:, k] = -axes[:, k]
    return centre, axes, half


def _closest_world_order(magnitude: np.ndarray) -> list[int]:
    best, best_score = [0, 1, 2], -1.0
    for perm in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        score = sum(magnitude[world, axis] for world, axis in enumerate(perm))
        if score > best_score:
            best, best_score = perm, score
    return best


def box_corners(centre: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    return centre + (CORNER_SIGNS * half) @ axes.T


def hidden_objects(scene: Scene) -> frozenset[int]:
    """Rule 1: indices of the objects shut inside a closed container."""
    index = {obj.id: i for i, obj in enumerate(scene.objects)}
    hidden: set[int] = set()
    for i, obj in enumerate(scene.objects):
        centre = np.asarray(obj.aabb_center)
        size = float(np.prod(obj.aabb_size))
        seen: set[str] = {obj.id}  # parent links run in cycles (FloorPlan8: a Cabinet's parent is the Mug in it)
        stack = list(obj.parent_receptacles)
        while stack:
            parent_id = stack.pop()
            if parent_id in seen or parent_id not in index:
                continue
            seen.add(parent_id)
            parent = scene.objects[index[parent_id]]
            if (
                is_closed_container(parent)
                and float(np.prod(parent.aabb_size)) > size
                and _inside(centre, parent.aabb_min, parent.aabb_max)
            ):
                hidden.add(i)
                break
            stack.extend(parent.parent_receptacles)
    return frozenset(hidden)


def _inside(point: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float = CONTAIN_TOLERANCE) -> bool:
    return bool(np.all(point >= lo - tol) and np.all(point <= hi + tol))




def flatten_to_wall(boxes: dict[int, Box], i: int, obj: SceneObject) -> bool:
    """Rule 5: cut a deep world-aligned box of a wall-mounted thing to a slab at the face nearest its position.

    iTHOR gives some corner windows one box that spans the room (FloorPlan320); the object's
    position sits on the wall it belongs to.
    """
    centre, axes, half = boxes[i]
    if not is_axis_aligned(axes) or min(half[0], half[2]) * 2.0 <= WALL_SLAB:
        return False
    lo, hi = centre - half, centre + half
    position = np.asarray(obj.position, dtype=float)
    gaps = [(abs(position[k] - lo[k]), k, 0) for k in (0, 2)] + [(abs(hi[k] - position[k]), k, 1) for k in (0, 2)]
    _, k, side = min(gaps)
    depth = min(max(2.0 * abs(position[k] - (hi[k] if side else lo[k])), MIN_THICKNESS), WALL_SLAB)
    if side:
        lo[k] = hi[k] - depth
    else:
        hi[k] = lo[k] + depth
    boxes[i] = ((lo + hi) / 2.0, axes, (hi - lo) / 2.0)
    return True


def world_extent(centre: np.ndarray, axes: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    reach = np.abs(axes) @ half
    return centre - reach, centre + reach


def lower_top(
    centre: np.ndarray, axes: np.ndarray, half: np.ndarray, drop: float
) -> Box | None:
    """The box with its top face lowered by ``drop`` metres of world height; None for a tilted box."""
    k = int(np.argmax(np.abs(axes[1])))
    cos = abs(float(axes[1, k]))
    if cos < math.cos(math.radians(TILT_LIMIT_DEGREES)):
        return None
    up = axes[:, k] * (1.0 if axes[1, k] > 0 else -1.0)
    along = min(drop / cos, 2.0 * half[k] - CLIP_FLOOR)
    if along <= 0:
        return None
    new_half = half.copy()
    new_half[k] = half[k] - along / 2.0
    return centre - up * (along / 2.0), axes, new_half


def is_axis_aligned(axes: np.ndarray) -> bool:
    return bool(np.array_equal(axes, np.eye(3)))


def rectangles(occupied: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the true cells of a 2-D grid with disjoint rectangles (x0, x1, z0, z1), cell indices, ends exclusive.

    Runs along the second axis, merged across consecutive rows that have the same run.
    """
    open_runs: dict[tuple[int, int], int] = {}  # (z0, z1) -> first row
    out: list[tuple[int, int, int, int]] = []
    rows = occupied.shape[0]
    for x in range(rows + 1):
        runs: set[tuple[int, int]] = set()
        if x < rows:
            row = occupied[x]
            z = 0
            while z < len(row):
                if row[z]:
                    start = z
                    while z < len(row) and row[z]:
                        z += 1
                    runs.add((start, z))
                else:
                    z += 1
        for run in list(open_runs):
            if run not in runs:
                out.append((open_runs.pop(run), x, run[0], run[1]))
        for run in runs:
            open_runs.setdefault(run, x)
    return out


def clip_receptacles(scene: Scene, boxes: dict[int, Box], drawn: list[int]) -> dict[int, float]:
    """Rule 2: lower the top of each surface to the lowest bottom of its contents, in ``boxes``; object -> drop (m)."""
    objects = scene.objects
    clipped: dict[int, float] = {}
    index = {obj.id: i for i, obj in enumerate(objects)}
    drawn_set = set(drawn)
    children: dict[int, list[int]] = {}
    for i in drawn:
        for parent_id in objects[i].parent_receptacles:
            p = index.get(parent_id)
            if p is not None and p != i:
                children.setdefault(p, []).append(i)
    extent = {i: world_extent(*boxes[i]) for i in drawn}
    for r in drawn:
        obj = objects[r]
        if is_closed_container(obj) or obj.pickupable:  # vessels (Pot, Bowl, Mug, ...) keep their shape
            continue
        lo, hi = extent[r]
        holders = [r] + [
            s for s in children if s != r and s in drawn_set and _inside(boxes[s][0], lo, hi, tol=0.0)
        ]
        bottoms = []
        for holder in holders:
            for c in children.get(holder, ()):
                if c == r or c not in drawn_set:
                    continue
                c_lo, c_hi = extent[c]
                overlap = np.minimum(hi, c_hi) - np.maximum(lo, c_lo)
                if overlap[0] < FOOTPRINT_OVERLAP or overlap[2] < FOOTPRINT_OVERLAP:
                    continue
                if c_lo[1] < lo[1] - CONTAIN_TOLERANCE:
                    continue
                bottoms.append(c_lo[1])
        if obj.type in BOARD_TYPES:  # a shelf's box is its compartment: draw the board under it
            bottoms.append(lo[1] + BOARD_THICKNESS)
        if not bottoms:
            continue
        new_top = max(min(bottoms), lo[1] + CLIP_FLOOR)
        drop = hi[1] - new_top
        if drop <= 1e-4:
            continue
        lowered = lower_top(*boxes[r], drop)
        if lowered is not None:
            boxes[r] = lowered
            clipped[r] = float(drop)
    return clipped



def carve(scene: Scene, box: Box, floor_y: float, holes: list[np.ndarray]) -> list[Box] | None:
    """Rule 4: split a world-aligned box into pieces that leave free the reachable floor cells and the
    given x-z holes (x0, x1, z0, z1); None: leave it whole."""
    centre, _, half = box
    lo, hi = centre - half, centre + half
    points = scene.reachable.reshape(-1, 2)
    cell = scene.grid_size / 2.0
    m = CARVE_MARGIN
    inside = (
        (points[:, 0] > lo[0] + m) & (points[:, 0] < hi[0] - m) & (points[:, 1] > lo[2] + m) & (points[:, 1] < hi[2] - m)
    )
    rects = [h for h in holes if h[0] < hi[0] and h[1] > lo[0] and h[2] < hi[2] and h[3] > lo[2]]
    if lo[1] < floor_y + AGENT_HEIGHT and int(inside.sum()) >= CARVE_MIN_POINTS:
        near = (
            (points[:, 0] + cell > lo[0]) & (points[:, 0] - cell < hi[0])
            & (points[:, 1] + cell > lo[2]) & (points[:, 1] - cell < hi[2])
        )
        rects += [np.array([x - cell, x + cell, z - cell, z + cell]) for x, z in points[near]]
    if not rects:
        return None
    free_rects = np.array(rects)  # (r, 4)
    xs = np.unique(np.clip(np.concatenate([[lo[0], hi[0]], free_rects[:, 0], free_rects[:, 1]]), lo[0], hi[0]))
    zs = np.unique(np.clip(np.concatenate([[lo[2], hi[2]], free_rects[:, 2], free_rects[:, 3]]), lo[2], hi[2]))
    mx, mz = (xs[:-1] + xs[1:]) / 2.0, (zs[:-1] + zs[1:]) / 2.0
    free = (
        (mx[:, None, None] > free_rects[None, None, :, 0]) & (mx[:, None, None] < free_rects[None, None, :, 1])
        & (mz[None, :, None] > free_rects[None, None, :, 2]) & (mz[None, :, None] < free_rects[None, None, :, 3])
    ).any(axis=2)
    pieces = []
    for x0, x1, z0, z1 in rectangles(~free):
        a = np.array([xs[x0], lo[1], zs[z0]])
        b = np.array([xs[x1], hi[1], zs[z1]])
        if min(b[0] - a[0], b[2] - a[2]) < 1e-3:
            continue
        pieces.append(((a + b) / 2.0, np.eye(3), (b - a) / 2.0))
    return pieces



def guests(scene: Scene, parts: list[Part], volume: dict[int, float]) -> dict[int, frozenset[int]]:
    """Rule 3: object -> the bigger objects it sits inside: it is drawn in front of those ("x-ray").

    A pickupable object sits inside a box that holds its centre; any other object, inside
    a box that holds its whole box (within 2 cm): a Drawer in its Dresser, a Shelf in its
    ShelvingUnit, a Cabinet under its Sink, Blinds in their Window.
    """
    objects = scene.objects
    owners = np.array([i for i, _ in parts])
    centres = np.array([c for _, (c, _, _) in parts]).reshape(-1, 3)
    frames = np.array([a for _, (_, a, _) in parts]).reshape(-1, 3, 3)
    halves = np.array([h for _, (_, _, h) in parts]).reshape(-1, 3)
    sizes = np.array([volume[i] for i in owners])
    corners: dict[int, list[np.ndarray]] = {}
    for i, box in parts:
        corners.setdefault(i, []).append(box_corners(*box))
    out: dict[int, set[int]] = {}
    for i in volume:
        if objects[i].pickupable:
            points, margin = np.asarray(objects[i].aabb_center, dtype=float)[None, :], -GUEST_MARGIN
        else:
            points, margin = np.concatenate(corners[i]), CONTAIN_TOLERANCE
        local = np.einsum("pnj,pjk->pnk", points[None, :, :] - centres[:, None, :], frames)
        holds = np.all(np.abs(local) < halves[:, None, :] + margin, axis=(1, 2))
        holds &= (owners != i) & (sizes > volume[i])
        if holds.any():
            out[i] = {int(j) for j in owners[holds]}
    return {i: frozenset(hosts) for i, hosts in out.items()}

