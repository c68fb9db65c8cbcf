"""A box-world renderer: RGB, z-depth and an instance mask of a scene from a camera pose.

Every object is a box: its oriented box where the scene gives one (``oobb``, 8 corner
points; its centre and 3 axes are derived from the corners; one within 2 degrees of the
world axes is drawn world-aligned), else its axis-aligned box; every box is at least 1 cm
thick. The room shell is the scene bounds box seen from the inside (walls at the bounds,
ceiling at ``bounds_max.y``) except for its floor, which sits at the top of the scene's
``Floor`` object where there is one: the iTHOR bounds reach 6 cm to 1.2 m below the real
floor. Shell pixels have instance -1. Objects of type ``Floor`` are not drawn (the shell's
floor replaces them); wall-mounted things (windows, paintings, light switches, ...) are.

Conventions are those of :mod:`hsgon_local.geometry` and AI2-THOR: Unity left-handed,
y up, yaw 0 looks to +z, yaw 90 to +x, a positive horizon looks down, the camera sits
``CAMERA_HEIGHT`` above the pose's y. Depth is the distance along the camera's forward
axis (AI2-THOR's depth frame), which is the ray parameter of a camera ray with z = 1.

Rules, chosen on and checked against the 60 real iTHOR scenes (tests/test_render.py):

1. Closed containers hide their contents. A *closed container* is a receptacle that is
   openable and not open (iTHOR: Cabinet, Drawer, Fridge, Microwave, Safe, LaundryHamper;
   Box when shut). An object is *hidden* (never drawn; ``Renderer.hidden``) when a closed
   container on its parent-receptacle chain (parents, their parents, ...) holds the
   object's box centre, within 2 cm, and is bigger than the object. These tests guard
   against bogus parent links: FloorPlan19's Fridge lists two Cabinets and a Drawer among
   its parents, FloorPlan310's wall cabinets are each other's parents, and FloorPlan8's and
   FloorPlan9's wall cabinets have the Mug or Cup inside them as parent (the chain never
   returns to the object itself). A closed container is drawn as a solid box.
2. Surfaces and shelving show what is on them: any other object R that isn't itself
   pickupable has its box top lowered to the lowest bottom of its *contents* (kept at
   least 2 mm tall; ``Renderer.clipped`` gives the drop in metres). R's contents are the
   drawn objects that list R as a parent, or list another receptacle whose box centre lies
   inside R's box (the SinkBasin in a Sink, the Shelf in a ShelvingUnit or Desk hutch),
   counted where their x-z box overlaps R's footprint by 1 cm or more both ways and their
   bottom is at most 2 cm below R's bottom (a thing resting on R can't reach under it:
   FloorPlan19's Fridge, "on" a CounterTop, doesn't count). Thin CounterTop slabs barely
   change; Sink, SinkBasin, ShelvingUnit, Bed (which loses its headboard), Desk, Dresser
   and the like open up, so what sits on them is on top of the box that holds it. A Shelf's
   box is the compartment above the board, so a Shelf is drawn as a 2 cm board at its
   bottom even when empty. Vessels (pickupable receptacles: Pot, Bowl, Mug, Box, ...) keep
   their shape: their contents show through them by rule 3. Oriented boxes tilted more
   than 18 degrees are not clipped.
3. Guests show through their hosts ("x-ray", ``Renderer.xray``: object -> hosts). What
   still sits inside a bigger box after rule 2 is drawn in front of that box wherever a
   ray hits both: a pickupable object whose centre lies inside (a DishSponge in a Sink
   basin that the Cabinet below overlaps, desk items inside a tucked-in Chair's box, a
   Dumbbell under a Desk), or any object whose whole box lies inside (within 2 cm): a
   Drawer in its Dresser, a Shelf in its ShelvingUnit, a Cabinet under its Sink, Blinds in
   their Window; such furniture-in-furniture shows through the host's sides only, so a
   dresser's top stays the dresser's. The host is drawn everywhere else.
4. Walkable floor is kept free. iTHOR gives L- and U-shaped counters (and some desks) one
   box over the whole corner, which would put a slab over the floor the agent walks on.
   A world-aligned box that starts below 1.8 m and has at least 2 reachable grid points
   10 cm or more inside its footprint is split into pieces that leave free the 0.25 m grid
   cell of every reachable point (``Renderer.carved``: object -> number of pieces). A
   point is at least the agent's radius (~0.2 m) from any obstacle, so the cell (corner
   0.18 m from the point) never cuts a real object. CounterTops also get a hole over each
   SinkBasin, so what lies in the basin can be seen.
5. A wall-mounted thing (Window, Painting, Mirror, Poster, LightSwitch, Blinds, Curtains)
   whose box is more than 0.3 m deep both ways is cut to a slab at the box face nearest its
   position (``Renderer.flattened``): some corner windows span the room (FloorPlan320).
6. Otherwise the z-buffer decides; boxes are drawn biggest first and a later box wins a
   tie, so a drawer front flush with its dresser or a picture flush with a wall shows. A
   box that holds the camera is not drawn in that frame (one sees out of it, as in Unity,
   which culls back faces).

Speed: the shell is intersected analytically for all pixels; each box's 8 corners are
projected (its edges clipped at a 1 cm near plane) to get its screen rectangle, and a
vectorised slab test runs on that rectangle only, keeping the nearest hit. Colours are a
flat colour per object type (``type_colour``), shaded per face by a fixed light direction.
"""

from __future__ import annotations

import colorsys
import math
import zlib
from dataclasses import dataclass

import numpy as np

from hsgon_local.geometry import camera_rotation, pixel_rays_camera, project_points
from hsgon_local.scenes import Scene, SceneObject
from hsgon_local.types import Intrinsics, Pose

NEAR_PLANE = 0.01  # metres; box parts closer than this to the camera plane don't widen a rectangle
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
BATCH_AREA = 256  # pixels; boxes whose screen rectangle is at most this big are drawn in one batch
AGENT_HEIGHT = 1.8  # metres; boxes whose bottom is higher than this above the floor are never carved
CARVE_MARGIN = 0.1  # metres; reachable points this far inside a box's footprint count as inside it
CARVE_MIN_POINTS = 2  # boxes with fewer reachable points inside are left whole
LIGHT_DIRECTION = np.array([0.4, 1.0, 0.25]) / np.linalg.norm([0.4, 1.0, 0.25])  # towards the light
AMBIENT, DIFFUSE = 0.7, 0.3  # intensity = AMBIENT + DIFFUSE * (normal . light), from 0.4 to 1.0
WALL_COLOUR = (196, 188, 172)
FLOOR_COLOUR = (122, 96, 70)
CEILING_COLOUR = (232, 232, 226)
DEFAULT_INTRINSICS = Intrinsics()  # 224 x 224, vertical field of view 90 degrees

# corner k of a box has the sign pattern of bit 0 (axis 0), bit 1 (axis 1), bit 2 (axis 2)
_CORNER_SIGNS = np.array([[1.0 if k & (1 << a) else -1.0 for a in range(3)] for k in range(8)])
_EDGES = np.array([(k, k | (1 << a)) for k in range(8) for a in range(3) if not k & (1 << a)])  # (12, 2)


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the camera's forward axis
    instance: np.ndarray  # (H, W) int32, index into scene.objects, -1 for the room shell


def type_colour(object_type: str) -> tuple[int, int, int]:
    """A deterministic colour per object type (independent of PYTHONHASHSEED)."""
    code = zlib.crc32(object_type.encode("utf-8"))
    hue = (code & 0xFFFF) / 65536.0
    saturation = 0.45 + 0.4 * ((code >> 16) & 0xFF) / 255.0
    value = 0.6 + 0.35 * ((code >> 24) & 0xFF) / 255.0
    r, g, b = colorsys.hsv_to_rgb(hue, saturation, value)
    return (round(r * 255), round(g * 255), round(b * 255))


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
    rebuilt = centre + (_CORNER_SIGNS * half) @ axes.T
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


def _box_corners(centre: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    return centre + (_CORNER_SIGNS * half) @ axes.T


def hidden_objects(scene: Scene) -> frozenset[int]:
    """Indices of the objects shut inside a closed container (rule 1 of the module docstring)."""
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


@dataclass
class _Buffers:
    """One frame's z-buffer and rays, flat and as (H, W) views of the same memory."""

    intrinsics: Intrinsics
    depth: np.ndarray
    index: np.ndarray
    face: np.ndarray
    dirs: np.ndarray
    inv: np.ndarray
    origin: np.ndarray

    def __post_init__(self) -> None:
        height, width = self.intrinsics.height, self.intrinsics.width
        self.width = width
        self.depth2 = self.depth.reshape(height, width)
        self.index2 = self.index.reshape(height, width)
        self.face2 = self.face.reshape(height, width)
        self.dirs3 = self.dirs.reshape(3, height, width)
        self.inv3 = self.inv.reshape(3, height, width)


class Renderer:
    """Renders one scene; everything that depends only on the scene and intrinsics is built here."""

    def __init__(self, scene: Scene, intrinsics: Intrinsics = DEFAULT_INTRINSICS) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        objects = scene.objects
        n = len(objects)
        self.hidden: frozenset[int] = hidden_objects(scene)
        drawn = [i for i, obj in enumerate(objects) if obj.type != "Floor" and i not in self.hidden]

        boxes = {i: object_box(objects[i]) for i in drawn}
        self.flattened: frozenset[int] = frozenset(
            i for i in drawn if objects[i].type in WALL_MOUNTED and _flatten_to_wall(boxes, i, objects[i])
        )
        boxes = {i: (c, a, np.maximum(h, MIN_THICKNESS / 2.0)) for i, (c, a, h) in boxes.items()}
        self.clipped: dict[int, float] = {}
        self._clip_receptacles(boxes, drawn)

        # room shell: walls at the bounds, ceiling at bounds_max.y, floor at the Floor object's top
        floors = [obj for obj in objects if obj.type == "Floor"]
        shell_min = np.array(scene.bounds_min, dtype=float)
        shell_max = np.array(scene.bounds_max, dtype=float)
        if floors:
            floor_top = max(float(obj.aabb_max[1]) for obj in floors)
            if shell_min[1] < floor_top < shell_max[1]:
                shell_min[1] = floor_top
        self._shell_min, self._shell_max = shell_min, shell_max

        # the boxes actually drawn ("parts"): one per object, or several where carving split it
        self.carved: dict[int, int] = {}
        parts: list[tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]] = []
        basins = [np.array([lo[0], hi[0], lo[2], hi[2]]) for lo, hi in
                  (_world_extent(*boxes[i]) for i in drawn if objects[i].type in BASIN_TYPES)]
        for i in drawn:
            holes = basins if objects[i].type == "CounterTop" else []
            pieces = self._carve(boxes[i], shell_min[1], holes) if is_axis_aligned(boxes[i][1]) else None
            if pieces is None:
                parts.append((i, boxes[i]))
            else:
                self.carved[i] = len(pieces)
                parts.extend((i, piece) for piece in pieces)
        # draw order: biggest first, so that smaller boxes win ties on shared faces (drawer
        # fronts on a dresser, pictures flush with a wall) and hosts come before their guests
        volume: dict[int, float] = {}
        for i, (_, _, half) in parts:
            volume[i] = volume.get(i, 0.0) + float(np.prod(2.0 * half))
        parts.sort(key=lambda part: (-volume[part[0]], part[0]))
        self._parts = parts
        self.xray: dict[int, frozenset[int]] = self._guests(parts, volume)
        self._part_hosts = [tuple(sorted(self.xray.get(i, ()))) for i, _ in parts]
        self._part_sides_only = [not objects[i].pickupable for i, _ in parts]
        self._part_object = [i for i, _ in parts]
        self._part_obb = [not is_axis_aligned(box[1]) for _, box in parts]
        aligned = [box for (_, box), obb in zip(parts, self._part_obb, strict=True) if not obb]
        oriented = [box for (_, box), obb in zip(parts, self._part_obb, strict=True) if obb]
        counters = {False: 0, True: 0}
        self._part_slot = []
        for obb in self._part_obb:
            self._part_slot.append(counters[obb])
            counters[obb] += 1
        self._aligned_parts = np.array([k for k, obb in enumerate(self._part_obb) if not obb], dtype=np.int64)
        self._oriented_parts = np.array([k for k, obb in enumerate(self._part_obb) if obb], dtype=np.int64)
        self._aabb_min = np.array([c - h for c, _, h in aligned]).reshape(-1, 3)
        self._aabb_max = np.array([c + h for c, _, h in aligned]).reshape(-1, 3)
        self._obb_centre = np.array([c for c, _, _ in oriented]).reshape(-1, 3)
        self._obb_axes = np.array([a for _, a, _ in oriented]).reshape(-1, 3, 3)
        self._obb_half = np.array([h for _, _, h in oriented]).reshape(-1, 3)
        self._corners = np.array([_box_corners(*box) for _, box in parts]).reshape(-1, 8, 3)

        # colour look-up: row = object index (n, n+1, n+2: wall, floor, ceiling), column = face code
        # face code 2k + s: axis k of the box; s = 1 when the ray runs along +axis k (it hits the
        # -axis face, whose normal is -axis k), s = 0 when it hits the +axis face.
        lut = np.zeros((n + 3, 6, 3), dtype=np.float64)
        face_normals = np.zeros((n + 3, 6, 3))
        for i in range(n + 3):
            axes = boxes[i][1] if i in boxes else np.eye(3)
            for k in range(3):
                face_normals[i, 2 * k] = axes[:, k]
                face_normals[i, 2 * k + 1] = -axes[:, k]
        intensity = AMBIENT + DIFFUSE * (face_normals @ LIGHT_DIRECTION)
        base = np.array([type_colour(obj.type) for obj in objects] + [WALL_COLOUR, FLOOR_COLOUR, CEILING_COLOUR], float)
        lut[:] = base[:, None, :] * intensity[:, :, None]
        self._lut = np.clip(np.rint(lut), 0, 255).astype(np.uint8).reshape(-1, 3)
        self._n = n

        rays = pixel_rays_camera(intrinsics)  # (H, W, 3)
        self._rays = np.ascontiguousarray(rays.reshape(-1, 3).T, dtype=np.float32)  # (3, H*W)

    # ------------------------------------------------------------ scene preparation

    def _clip_receptacles(self, boxes: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], drawn: list[int]) -> None:
        objects = self.scene.objects
        index = {obj.id: i for i, obj in enumerate(objects)}
        drawn_set = set(drawn)
        children: dict[int, list[int]] = {}
        for i in drawn:
            for parent_id in objects[i].parent_receptacles:
                p = index.get(parent_id)
                if p is not None and p != i:
                    children.setdefault(p, []).append(i)
        extent = {i: _world_extent(*boxes[i]) for i in drawn}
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
            clipped = _lower_top(*boxes[r], drop)
            if clipped is not None:
                boxes[r] = clipped
                self.clipped[r] = float(drop)

    def _carve(
        self, box: tuple[np.ndarray, np.ndarray, np.ndarray], floor_y: float, holes: list[np.ndarray]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """Split a world-aligned box into pieces that leave free the reachable floor cells and the
        given x-z holes (x0, x1, z0, z1); None: leave it whole."""
        centre, _, half = box
        lo, hi = centre - half, centre + half
        points = self.scene.reachable.reshape(-1, 2)
        cell = self.scene.grid_size / 2.0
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
        for x0, x1, z0, z1 in _rectangles(~free):
            a = np.array([xs[x0], lo[1], zs[z0]])
            b = np.array([xs[x1], hi[1], zs[z1]])
            if min(b[0] - a[0], b[2] - a[2]) < 1e-3:
                continue
            pieces.append(((a + b) / 2.0, np.eye(3), (b - a) / 2.0))
        return pieces

    def _guests(
        self, parts: list[tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]], volume: dict[int, float]
    ) -> dict[int, frozenset[int]]:
        """Object -> the bigger objects it sits inside: it is drawn in front of those ("x-ray").

        A pickupable object sits inside a box that holds its centre; any other object, inside
        a box that holds its whole box (within 2 cm): a Drawer in its Dresser, a Shelf in its
        ShelvingUnit, a Cabinet under its Sink, Blinds in their Window.
        """
        objects = self.scene.objects
        owners = np.array([i for i, _ in parts])
        centres = np.array([c for _, (c, _, _) in parts]).reshape(-1, 3)
        frames = np.array([a for _, (_, a, _) in parts]).reshape(-1, 3, 3)
        halves = np.array([h for _, (_, _, h) in parts]).reshape(-1, 3)
        sizes = np.array([volume[i] for i in owners])
        corners: dict[int, list[np.ndarray]] = {}
        for i, box in parts:
            corners.setdefault(i, []).append(_box_corners(*box))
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

    # ------------------------------------------------------------ rendering

    def render(self, pose: Pose) -> Frame:
        depth, index, face, signs = self._rasterise(pose)
        # face value -> face code 2k + s: for the shell and world-aligned boxes s is the sign bit of
        # the ray direction along the hit axis; oriented boxes stored 3 + their code already
        aligned = face < 3
        positive = (signs >> np.minimum(face, 2)) & 1
        code = np.where(aligned, 2 * face + positive, face - 3)
        rgb = self._lut.take(index * 6 + code, axis=0)
        height, width = self.intrinsics.height, self.intrinsics.width
        instance = np.where(index >= self._n, -1, index).astype(np.int32)
        return Frame(
            rgb=rgb.reshape(height, width, 3),
            depth=depth.reshape(height, width),
            instance=instance.reshape(height, width),
        )

    def visible_pixel_counts(self, pose: Pose) -> dict[int, int]:
        """Object index -> the number of pixels it owns in the frame from ``pose`` (shell excluded)."""
        _, index, _, _ = self._rasterise(pose)
        counts = np.bincount(index, minlength=self._n + 3)[: self._n]
        return {int(i): int(counts[i]) for i in np.flatnonzero(counts)}

    def drawn_boxes(self, index: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The boxes object ``index`` is drawn as (centre, axes as columns, half sizes), after clipping and
        carving; empty where it isn't drawn."""
        return [(c.copy(), a.copy(), h.copy()) for i, (c, a, h) in self._parts if i == index]

    def _rasterise(self, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Flat (H*W,) arrays: depth (float32), row index (objects, then wall/floor/ceiling), face value, sign bits.

        Face value: 0..2 = the world axis whose face was hit (shell and world-aligned boxes),
        3 + face code for oriented boxes. Sign bit k is set where the ray runs along +axis k.
        """
        f32 = np.float32
        rotation = camera_rotation(pose.yaw, pose.horizon).astype(f32)
        origin = np.asarray(pose.camera_position, dtype=float)
        dirs = rotation @ self._rays  # (3, H*W) float32; the camera-frame ray has z = 1
        with np.errstate(divide="ignore"):
            inv = 1.0 / dirs  # +-inf where a ray runs parallel to a plane: the slab tests stay right
        positive = inv > 0  # also right for a signed zero
        signs = (positive[0] | (positive[1] << 1) | (positive[2] << 2)).astype(np.uint8)

        # the room shell, from the inside; widened to hold the camera if it strays outside
        lo = (np.minimum(self._shell_min, origin - 0.01) - origin).astype(f32)
        hi = (np.maximum(self._shell_max, origin + 0.01) - origin).astype(f32)
        t_exit = np.where(positive, hi[:, None], lo[:, None]) * inv
        t_xy = np.minimum(t_exit[0], t_exit[1])
        depth = np.minimum(t_xy, t_exit[2])
        wall_z = t_exit[2] < t_xy
        vertical = t_exit[1] < t_exit[0]
        vertical &= ~wall_z
        face = wall_z.astype(np.uint8) * 2
        face |= vertical
        n = self._n
        index = np.full(depth.shape, n, dtype=np.int32)
        index[vertical] = n + 1
        index[vertical & positive[1]] = n + 2

        # boxes: big rectangles one by one, small ones in one vectorised batch, guests last
        # (after their hosts, which are bigger)
        buffers = _Buffers(self.intrinsics, depth, index, face, dirs, inv, origin)
        big, small, guests = [], [], []
        for rect in self._screen_rects(pose, origin):
            k, x0, x1, y0, y1, _ = rect
            if self._part_hosts[k]:
                guests.append(rect)
            elif (x1 - x0) * (y1 - y0) <= BATCH_AREA:
                small.append(rect)
            else:
                big.append(rect)
        for rect in big:
            self._draw_part(buffers, *rect)
        if small:
            self._draw_batch(buffers, small)
        for rect in guests:
            self._draw_part(buffers, *rect)
        return depth, index, face, signs

    def _draw_part(self, buf: _Buffers, k: int, x0: int, x1: int, y0: int, y1: int, nearest: float) -> None:
        """Slab-test one part on its screen rectangle and keep its hits that are nearest (or inside a host)."""
        f32 = np.float32
        hosts = self._part_hosts[k]
        z = buf.depth2[y0:y1, x0:x1]
        if not hosts and z.max() < nearest:  # hidden behind what is drawn already
            return
        owner = buf.index2[y0:y1, x0:x1]
        slot = self._part_slot[k]
        if not self._part_obb[k]:
            # world-aligned box, camera outside it: along an axis whose slab doesn't hold the
            # camera, rays enter through the near face and leave through the far one, both
            # per-frame constants; inside a slab they only leave
            rel_min = self._aabb_min[slot] - buf.origin
            rel_max = self._aabb_max[slot] - buf.origin
            t_near = t_far = hit_axis = None
            for axis in range(3):
                a, b = float(rel_min[axis]), float(rel_max[axis])
                iv = buf.inv3[axis, y0:y1, x0:x1]
                if a > 0.0 or b < 0.0:
                    near, far = (a, b) if a > 0.0 else (b, a)
                    t_in = iv * f32(near)
                    t_out = iv * f32(far)
                    if t_near is None:
                        t_near, hit_axis = t_in, axis
                    else:
                        later = t_in > t_near
                        t_near = np.maximum(t_near, t_in)
                        hit_axis = np.where(later, axis, hit_axis)
                else:
                    t_out = np.maximum(iv * f32(a), iv * f32(b))
                t_far = t_out if t_far is None else np.minimum(t_far, t_out)
            if t_near is None:  # the camera is inside: not drawn
                return
            closer = t_near <= z
            if hosts:  # a guest shows through the boxes it sits inside
                closer |= self._through_host(buf, k, owner, y0, y1, x0, x1)
            closer &= t_near <= t_far
            closer &= t_near > 0
            if not closer.any():
                return
        else:
            axes = self._obb_axes[slot]
            shape = z.shape
            local = axes.T.astype(f32) @ buf.dirs3[:, y0:y1, x0:x1].reshape(3, -1)  # ray directions in the box frame
            with np.errstate(divide="ignore"):
                inv_local = 1.0 / local
            centre = axes.T @ (self._obb_centre[slot] - buf.origin)
            half = self._obb_half[slot]
            t1 = (centre - half).astype(f32)[:, None] * inv_local
            t2 = (centre + half).astype(f32)[:, None] * inv_local
            t_min = np.minimum(t1, t2)
            t_far = np.maximum(t1, t2).min(axis=0)
            t_01 = np.maximum(t_min[0], t_min[1])
            t_near = np.maximum(t_01, t_min[2])
            closer = t_near <= z.reshape(-1)
            if hosts:
                closer |= self._through_host(buf, k, owner, y0, y1, x0, x1).reshape(-1)
            closer = (closer & (t_near <= t_far) & (t_near > 0)).reshape(shape)
            if not closer.any():
                return
            axis = np.where(t_min[2] > t_01, 2, t_min[1] > t_min[0])
            along = np.where(axis == 2, inv_local[2], np.where(axis == 1, inv_local[1], inv_local[0])) > 0
            hit_axis = (3 + 2 * axis + along).reshape(shape)
            t_near = t_near.reshape(shape)
        np.copyto(z, t_near, where=closer)
        np.copyto(owner, self._part_object[k], where=closer)
        np.copyto(buf.face2[y0:y1, x0:x1], hit_axis, where=closer, casting="unsafe")

    def _through_host(self, buf: _Buffers, k: int, owner: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Where part k, a guest, may show whatever the depth: its hosts' pixels (for furniture inside
        furniture, a drawer in a dresser, only through the host's sides: the top stays the host's)."""
        mask = np.zeros(owner.shape, dtype=bool)
        for host in self._part_hosts[k]:
            mask |= owner == host
        if self._part_sides_only[k]:
            face = buf.face2[y0:y1, x0:x1]
            mask &= (face != 1) & (face != 5) & (face != 6)  # 1: a world-aligned y face; 5, 6: local axis 1
        return mask

    def _draw_batch(self, buf: _Buffers, rects: list[tuple[int, int, int, int, int, float]]) -> None:
        """Slab-test many parts with small rectangles at once (none of them a guest); a later part wins ties."""
        f32 = np.float32
        table = np.array([r[:5] for r in rects], dtype=np.int64)  # part, x0, x1, y0, y1
        width = table[:, 2] - table[:, 1]
        area = width * (table[:, 4] - table[:, 3])
        total = int(area.sum())
        member = np.repeat(np.arange(len(table)), area)  # which rectangle each (part, pixel) pair is from
        offset = np.arange(total) - np.repeat(np.cumsum(area) - area, area)
        pixel = (offset // width[member] + table[member, 3]) * buf.width + offset % width[member] + table[member, 1]
        part = table[member, 0]
        t_near = np.empty(total, dtype=f32)
        t_far = np.empty(total, dtype=f32)
        face = np.empty(total, dtype=np.uint8)
        obb = np.asarray(self._part_obb)[part]
        slot = np.asarray(self._part_slot)[part]
        for oriented in (False, True):
            rows = np.flatnonzero(obb == oriented)
            if not len(rows):
                continue
            if not oriented:
                iv = buf.inv[:, pixel[rows]]  # (3, m)
                t1 = (self._aabb_min[slot[rows]] - buf.origin).T.astype(f32) * iv
                t2 = (self._aabb_max[slot[rows]] - buf.origin).T.astype(f32) * iv
            else:
                frames = self._obb_axes[slot[rows]]  # (m, 3, 3), columns = box axes
                local = np.einsum("mjk,jm->km", frames.astype(f32), buf.dirs[:, pixel[rows]])
                with np.errstate(divide="ignore"):
                    iv = 1.0 / local
                centre = np.einsum("mjk,mj->km", frames, self._obb_centre[slot[rows]] - buf.origin)
                half = self._obb_half[slot[rows]].T
                t1 = (centre - half).astype(f32) * iv
                t2 = (centre + half).astype(f32) * iv
            t_min = np.minimum(t1, t2)
            t_far[rows] = np.maximum(t1, t2).min(axis=0)
            t_01 = np.maximum(t_min[0], t_min[1])
            t_near[rows] = np.maximum(t_01, t_min[2])
            axis = np.where(t_min[2] > t_01, 2, t_min[1] > t_min[0]).astype(np.uint8)
            if oriented:
                along = np.where(axis == 2, iv[2], np.where(axis == 1, iv[1], iv[0])) > 0
                axis = 3 + 2 * axis + along
            face[rows] = axis
        hit = np.flatnonzero((t_near <= t_far) & (t_near > 0) & (t_near <= buf.depth[pixel]))
        if not len(hit):
            return
        pixel, t_near = pixel[hit], t_near[hit]
        np.minimum.at(buf.depth, pixel, t_near)
        won = hit[t_near == buf.depth[pixel]][::-1]  # the nearest, latest first
        pixel = pixel[t_near == buf.depth[pixel]][::-1]
        _, first = np.unique(pixel, return_index=True)
        won, pixel = won[first], pixel[first]
        buf.index[pixel] = np.asarray(self._part_object, dtype=np.int32)[part[won]]
        buf.face[pixel] = face[won]

    def _screen_rects(self, pose: Pose, origin: np.ndarray) -> list[tuple[int, int, int, int, int, float]]:
        """(part, x0, x1, y0, y1, nearest depth) for every part that may cover a pixel and doesn't hold the camera."""
        corners = self._corners
        m = len(corners)
        if m == 0:
            return []
        intr = self.intrinsics
        uv, z = project_points(corners.reshape(-1, 3), pose, intr)
        uv = uv.reshape(m, 8, 2)
        z = z.reshape(m, 8)
        front = z > NEAR_PLANE
        lo = np.where(front[..., None], uv, np.inf).min(axis=1)  # (m, 2): u, v
        hi = np.where(front[..., None], uv, -np.inf).max(axis=1)
        n_front = front.sum(axis=1)
        partial = np.flatnonzero((n_front > 0) & (n_front < 8))
        if len(partial):
            # clip the box edges that cross the near plane, and add their crossing points
            za, zb = z[partial][:, _EDGES[:, 0]], z[partial][:, _EDGES[:, 1]]
            crossing = (za > NEAR_PLANE) != (zb > NEAR_PLANE)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(crossing, (NEAR_PLANE - za) / (zb - za), 0.0)
            pa, pb = corners[partial][:, _EDGES[:, 0]], corners[partial][:, _EDGES[:, 1]]
            puv, _ = project_points((pa + s[..., None] * (pb - pa)).reshape(-1, 3), pose, intr)
            puv = puv.reshape(len(partial), 12, 2)
            lo[partial] = np.minimum(lo[partial], np.where(crossing[..., None], puv, np.inf).min(axis=1))
            hi[partial] = np.maximum(hi[partial], np.where(crossing[..., None], puv, -np.inf).max(axis=1))
        size = np.array([intr.width, intr.height])
        with np.errstate(invalid="ignore"):
            start = np.clip(np.floor(lo - 0.5), 0, size)
            stop = np.clip(np.floor(hi + 0.5) + 1, 0, size)
        keep = (n_front > 0) & ~self._camera_inside(origin) & np.all(stop > start, axis=1)
        parts = np.flatnonzero(keep)
        nearest = np.maximum(z[parts].min(axis=1), 0.0)
        rects = np.concatenate([start[parts], stop[parts]], axis=1).astype(np.int64).tolist()
        return [
            (k, x0, x1, y0, y1, near)
            for k, (x0, y0, x1, y1), near in zip(parts.tolist(), rects, nearest.tolist(), strict=True)
        ]

    def _camera_inside(self, origin: np.ndarray) -> np.ndarray:
        """Per part, in draw order: does the box hold the camera?"""
        inside = np.zeros(len(self._part_obb), dtype=bool)
        inside[self._aligned_parts] = np.all((self._aabb_min < origin) & (origin < self._aabb_max), axis=1)
        local = np.einsum("kji,kj->ki", self._obb_axes, origin - self._obb_centre)
        inside[self._oriented_parts] = np.all(np.abs(local) < self._obb_half, axis=1)
        return inside


def _flatten_to_wall(boxes: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], i: int, obj: SceneObject) -> bool:
    """Cut a deep world-aligned box of a wall-mounted thing to a slab at the face nearest its position.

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


def _world_extent(centre: np.ndarray, axes: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    reach = np.abs(axes) @ half
    return centre - reach, centre + reach


def _lower_top(
    centre: np.ndarray, axes: np.ndarray, half: np.ndarray, drop: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The box with its top face lowered by ``drop`` metres of world height; None for a tilted box."""
    k = int(np.argmax(np.abs(axes[1])))
    cos = abs(float(axes[1, k]))
    if cos < math.cos(math.radians(18.0)):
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


def _rectangles(occupied: np.ndarray) -> list[tuple[int, int, int, int]]:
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
