"""A box-world renderer: RGB, z-depth and an instance mask of a scene from a camera pose.

What is drawn, as which boxes, and what shows through what (closed containers hide their
contents, surfaces open up, guests show through hosts, walkable floor stays free, wall-mounted
slabs, draw order, house walls with door openings) is decided once per scene by
:mod:`hsgon_local.world.scene_prep`; this module rasterises that result and refuses to decide
visibility itself. Shell pixels (walls, floor, ceiling, and a house's wall, floor and ceiling
slabs) have instance -1.

Conventions are those of :mod:`hsgon_local.types.geometry` and AI2-THOR: Unity left-handed,
y up, yaw 0 looks to +z, yaw 90 to +x, a positive horizon looks down, the camera sits
``CAMERA_HEIGHT`` above the pose's y. Depth is the distance along the camera's forward
axis (AI2-THOR's depth frame), which is the ray parameter of a camera ray with z = 1.

The z-buffer decides between boxes; boxes are drawn in the prepared order (biggest first) and a
later box wins a tie, so a drawer front flush with its dresser or a picture flush with a wall
shows; guests are drawn last, in front of their hosts. A box that holds the camera is not drawn
in that frame (one sees out of it, as in Unity, which culls back faces).

Speed: the shell is intersected analytically for all pixels; each box's 8 corners are
projected (its edges clipped at a 1 cm near plane) to get its screen rectangle, and a
vectorised slab test runs on that rectangle only, keeping the nearest hit. Colours are a
flat colour per object type (``type_colour``), shaded per face by a fixed light direction.
"""

from __future__ import annotations

import colorsys
import zlib
from dataclasses import dataclass

import numpy as np

from hsgon_local.types import Intrinsics, Pose
from hsgon_local.types.geometry import camera_rotation, pixel_rays_camera, project_points
from hsgon_local.world.scene_prep import (  # re-exported: callers import the rules from here too
    box_corners,
    hidden_objects,
    is_axis_aligned,
    is_closed_container,
    object_box,
    prepare_scene,
)
from hsgon_local.world.scenes import Scene

__all__ = ["DEFAULT_INTRINSICS", "Frame", "Renderer", "hidden_objects", "is_closed_container", "object_box",
           "type_colour"]

NEAR_PLANE = 0.01  # metres; box parts closer than this to the camera plane don't widen a rectangle
BATCH_AREA = 256  # pixels; boxes whose screen rectangle is at most this big are drawn in one batch
LIGHT_DIRECTION = np.array([0.4, 1.0, 0.25]) / np.linalg.norm([0.4, 1.0, 0.25])  # towards the light
AMBIENT, DIFFUSE = 0.7, 0.3  # intensity = AMBIENT + DIFFUSE * (normal . light), from 0.4 to 1.0
WALL_COLOUR = (196, 188, 172)
FLOOR_COLOUR = (122, 96, 70)
CEILING_COLOUR = (232, 232, 226)
DEFAULT_INTRINSICS = Intrinsics()  # 224 x 224, vertical field of view 90 degrees

_AXES = tuple(np.uint8(axis) for axis in range(3))  # a face value per world axis, as the face buffer holds it


def _face_code_table() -> np.ndarray:
    """Face code by ``face value << 3 | sign bits``: for the shell and world-aligned boxes (face value k < 3) the code
    is 2k + the sign bit of the ray along axis k; oriented boxes stored 3 + their code already."""
    table = np.zeros(16 << 3, dtype=np.uint8)
    for value in range(16):
        for signs in range(8):
            table[value << 3 | signs] = 2 * value + (signs >> value & 1) if value < 3 else (value - 3) & 0xFF
    return table


_FACE_CODE = _face_code_table()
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
        self.camera = self.origin.tolist()  # as Python floats, for set-up on a few numbers


class Renderer:
    """Renders one scene; everything that depends only on the scene and intrinsics is built here."""

    # Small world-aligned boxes drawn one by one give the batch's frame bit for bit (the same float32 products and
    # comparisons, and drawn in order a later box wins a tie as in the batch), with far fewer numpy calls; an oriented
    # one sends a frame's small boxes to the batch (its einsum need not round like a box's own matrix product).
    # False: always the batch (tests compare the two).
    small_boxes_alone = True

    def __init__(self, scene: Scene, intrinsics: Intrinsics = DEFAULT_INTRINSICS) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        objects = scene.objects
        n = len(objects)
        prepared = prepare_scene(scene)
        self.hidden: frozenset[int] = prepared.hidden
        self.flattened: frozenset[int] = prepared.flattened
        self.clipped: dict[int, float] = prepared.clipped
        self.carved: dict[int, int] = prepared.carved
        self.xray: dict[int, frozenset[int]] = prepared.xray
        self._shell_min, self._shell_max = prepared.shell_min, prepared.shell_max
        boxes = prepared.boxes
        parts = prepared.parts
        self._parts = parts
        self._part_hosts = [tuple(sorted(self.xray.get(i, ()))) for i, _ in parts]
        self._part_sides_only = [i >= n or not objects[i].pickupable for i, _ in parts]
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
        # the same as Python floats: a part drawn alone does its per-axis set-up on three numbers
        self._aabb_bounds = list(zip(self._aabb_min.tolist(), self._aabb_max.tolist(), strict=True))
        self._part_is_guest = np.array([bool(hosts) for hosts in self._part_hosts], dtype=bool)
        self._part_obb_array = np.array(self._part_obb, dtype=bool)
        self._part_slot_array = np.array(self._part_slot, dtype=np.int64)
        self._part_object_array = np.array(self._part_object, dtype=np.int32)
        self._obb_centre = np.array([c for c, _, _ in oriented]).reshape(-1, 3)
        self._obb_axes = np.array([a for _, a, _ in oriented]).reshape(-1, 3, 3)
        self._obb_half = np.array([h for _, _, h in oriented]).reshape(-1, 3)
        self._corners = np.array([box_corners(*box) for _, box in parts]).reshape(-1, 8, 3)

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
        self._lut_rows = self._lut.view(np.dtype("V3")).reshape(-1)  # a colour as one 3-byte item: a faster take
        self._n = n
        self._instance_of_row = np.arange(n + 3, dtype=np.int32)  # row index -> instance: the shell's rows are -1
        self._instance_of_row[n:] = -1

        rays = pixel_rays_camera(intrinsics)  # (H, W, 3)
        self._rays = np.ascontiguousarray(rays.reshape(-1, 3).T, dtype=np.float32)  # (3, H*W)

    # ------------------------------------------------------------ rendering

    def render(self, pose: Pose) -> Frame:
        depth, index, face, signs = self._rasterise(pose)
        face <<= 3  # (face value, sign bits) -> face code, one table look-up (_FACE_CODE)
        face |= signs
        row = index * 6
        row += _FACE_CODE.take(face)
        rgb = self._lut_rows.take(row).view(np.uint8)
        height, width = self.intrinsics.height, self.intrinsics.width
        instance = self._instance_of_row.take(index)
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
        bits = positive.view(np.uint8)  # 0 or 1: shifts stay in bytes
        signs = bits[2] << 2
        signs |= bits[1] << 1
        signs |= bits[0]

        # the room shell, from the inside; widened to hold the camera if it strays outside
        lo = (np.minimum(self._shell_min, origin - 0.01) - origin).astype(f32)
        hi = (np.maximum(self._shell_max, origin + 0.01) - origin).astype(f32)
        t_exit = np.where(positive, hi[:, None], lo[:, None])
        t_exit *= inv
        t_xy = np.minimum(t_exit[0], t_exit[1])
        depth = np.minimum(t_xy, t_exit[2])
        wall_z = t_exit[2] < t_xy
        vertical = t_exit[1] < t_exit[0]
        vertical &= ~wall_z
        face = wall_z.view(np.uint8) << 1
        face |= vertical
        ceiling = vertical & positive[1]
        shell = ceiling.view(np.uint8) + vertical.view(np.uint8)  # 0 wall, 1 floor, 2 ceiling
        index = np.add(shell, self._n, dtype=np.int32)

        # boxes: big rectangles one by one, small ones in one vectorised batch (or one by one too where all
        # are world-aligned, see small_boxes_alone), guests last (after their hosts, which are bigger)
        buffers = _Buffers(self.intrinsics, depth, index, face, dirs, inv, origin)
        parts, bounds, nearest = self._screen_rects(pose, origin)
        guest = self._part_is_guest[parts]
        small = (bounds[:, 2] - bounds[:, 0]) * (bounds[:, 3] - bounds[:, 1]) <= BATCH_AREA
        small &= ~guest
        big = ~(small | guest)
        batch = not self.small_boxes_alone or bool((small & self._part_obb_array[parts]).any())
        big, small, guests = (_rect_list(parts[which], bounds[which], nearest[which]) for which in (big, small, guest))
        for rect in big:
            self._draw_part(buffers, *rect)
        if batch and small:
            self._draw_batch(buffers, small)
        else:
            for k, x0, x1, y0, y1, _ in small:
                self._draw_part(buffers, k, x0, x1, y0, y1, -np.inf)  # no early return: the batch has none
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
            low, high = self._aabb_bounds[slot]
            t_near = t_far = hit_axis = None
            for axis in range(3):
                a, b = low[axis] - buf.camera[axis], high[axis] - buf.camera[axis]
                iv = buf.inv3[axis, y0:y1, x0:x1]
                if a > 0.0 or b < 0.0:
                    near, far = (a, b) if a > 0.0 else (b, a)
                    t_in = iv * f32(near)
                    t_out = iv * f32(far)
                    if t_near is None:
                        t_near, hit_axis = t_in, _AXES[axis]
                    else:
                        hit_axis = np.where(t_in > t_near, _AXES[axis], hit_axis)
                        np.maximum(t_near, t_in, out=t_near)  # arrays made here: updated in place
                else:
                    t_out = np.maximum(iv * f32(a), iv * f32(b))
                if t_far is None:
                    t_far = t_out
                else:
                    np.minimum(t_far, t_out, out=t_far)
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
        obb = self._part_obb_array[part]
        slot = self._part_slot_array[part]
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
        buf.index[pixel] = self._part_object_array[part[won]]
        buf.face[pixel] = face[won]

    def _screen_rects(self, pose: Pose, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every part that may cover a pixel and doesn't hold the camera, in draw order: (parts,), its screen
        rectangle (parts, 4: x0, y0, x1, y1) and its nearest depth (parts,)."""
        corners = self._corners
        m = len(corners)
        if m == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4), dtype=np.int64), np.zeros(0)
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
        return parts, np.concatenate([start[parts], stop[parts]], axis=1).astype(np.int64), nearest

    def _camera_inside(self, origin: np.ndarray) -> np.ndarray:
        """Per part, in draw order: does the box hold the camera?"""
        inside = np.zeros(len(self._part_obb), dtype=bool)
        inside[self._aligned_parts] = np.all((self._aabb_min < origin) & (origin < self._aabb_max), axis=1)
        local = np.einsum("kji,kj->ki", self._obb_axes, origin - self._obb_centre)
        inside[self._oriented_parts] = np.all(np.abs(local) < self._obb_half, axis=1)
        return inside


def _rect_list(parts: np.ndarray, bounds: np.ndarray, nearest: np.ndarray) -> list[tuple[int, int, int, int, int, float]]:
    """(part, x0, x1, y0, y1, nearest depth) tuples, as the drawing functions take them."""
    x0, y0, x1, y1 = bounds.T.tolist()
    return list(zip(parts.tolist(), x0, x1, y0, y1, nearest.tolist(), strict=True))
