"""Camera geometry in AI2-THOR's conventions, shared by the renderer and back-projection.

Camera frame: x right, y up, z forward (Unity, left-handed). World frame: Unity world.
The same functions serve rendered and real AI2-THOR frames.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from hsgon_local.types import Intrinsics, Pose


def camera_rotation(yaw_deg: float, horizon_deg: float) -> np.ndarray:
    """3x3 rotation whose columns are the camera's right, up and forward axes in world coordinates."""
    yaw, pitch = math.radians(yaw_deg), math.radians(horizon_deg)
    sy, cy, sp, cp = math.sin(yaw), math.cos(yaw), math.sin(pitch), math.cos(pitch)
    right = (cy, 0.0, -sy)
    up = (sy * sp, cp, cy * sp)
    forward = (sy * cp, -sp, cy * cp)
    return np.array([right, up, forward]).T


def camera_to_world(pose: Pose) -> np.ndarray:
    """4x4 transform from camera coordinates (x right, y up, z forward) to world coordinates."""
    transform = np.eye(4)
    transform[:3, :3] = camera_rotation(pose.yaw, pose.horizon)
    transform[:3, 3] = pose.camera_position
    return transform


def pixel_rays_camera(intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions through pixel centres, scaled so z = 1."""
    us = (np.arange(intrinsics.width) + 0.5 - intrinsics.cx) / intrinsics.fx
    vs = -(np.arange(intrinsics.height) + 0.5 - intrinsics.cy) / intrinsics.fy
    rays = np.empty((intrinsics.height, intrinsics.width, 3))
    rays[..., 0] = us[None, :]
    rays[..., 1] = vs[:, None]
    rays[..., 2] = 1.0
    return rays


def project_points(points: np.ndarray, pose: Pose, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) to pixel coordinates (N, 2) and their forward depth (N,)."""
    transform = camera_to_world(pose)
    cam = (np.asarray(points, dtype=float) - transform[:3, 3]) @ transform[:3, :3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.cx + intrinsics.fx * cam[:, 0] / depth
        v = intrinsics.cy - intrinsics.fy * cam[:, 1] / depth
    return np.stack([u, v], axis=1), depth


def valid_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """Which readings are depth: finite, positive and (with ``max_depth``) no farther than it."""
    valid = np.isfinite(depth) & (depth > 0)
    if max_depth is not None:
        valid &= depth <= max_depth
    return valid


def camera_to_world_points(cam: np.ndarray, pose: Pose) -> np.ndarray:
    """Camera-frame points (..., 3) in world coordinates."""
    transform = camera_to_world(pose)
    return cam @ transform[:3, :3].T + transform[:3, 3]


def backproject(
    depth: np.ndarray,
    pose: Pose,
    intrinsics: Intrinsics,
    mask: np.ndarray | None = None,
    max_depth: float | None = None,
) -> np.ndarray:
    """World points (N, 3) of the pixels in ``mask`` that hold a valid depth reading (``valid_depth``).

    ``depth`` is the forward (z) distance in metres; zero, negative, non-finite or beyond
    ``max_depth`` readings are invalid and dropped. ``backproject_image`` is the same for a whole frame, kept
    image-shaped.
    """
    if mask is not None:
        # Test only the mask's pixels (masks are small, frames are not), in row-major order as a whole-frame pass.
        pixels = np.flatnonzero(mask)
        d = depth.reshape(-1)[pixels]
        valid = valid_depth(d, max_depth)
        vs, us = np.divmod(pixels[valid], depth.shape[1])
        d = d[valid].astype(float)
    else:
        valid = valid_depth(depth, max_depth)
        vs, us = np.nonzero(valid)
        d = depth[vs, us].astype(float)
    return _world_points(d, vs, us, pose, intrinsics)


def backproject_strided(depth: np.ndarray, pose: Pose, intrinsics: Intrinsics, stride: int,
                        max_depth: float | None = None) -> np.ndarray:
    """``backproject`` of every ``stride``-th pixel row and column (starting half a stride in), without building a
    full-frame mask: the same points, in the same order, as ``backproject`` with that pixel mask."""
    offset = stride // 2
    sub = depth[offset::stride, offset::stride]
    valid = valid_depth(sub, max_depth)
    rows, cols = np.nonzero(valid)
    d = sub[rows, cols].astype(float)
    return _world_points(d, rows * stride + offset, cols * stride + offset, pose, intrinsics)


def _world_points(d: np.ndarray, vs: np.ndarray, us: np.ndarray, pose: Pose, intrinsics: Intrinsics) -> np.ndarray:
    """World points (N, 3) of pixels (rows ``vs``, columns ``us``) at forward depths ``d``."""
    cam = np.stack(
        [
            (us + 0.5 - intrinsics.cx) / intrinsics.fx * d,
            -(vs + 0.5 - intrinsics.cy) / intrinsics.fy * d,
            d,
        ],
        axis=1,
    )
    return camera_to_world_points(cam, pose)


def backproject_image(depth: np.ndarray, pose: Pose, intrinsics: Intrinsics,
                      max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``backproject`` of every pixel, image-shaped: (H, W, 3) world points (NaN without a valid depth) and the
    (H, W) validity mask. The pixel rays times the depth on the whole image at once: for a whole frame about 10x
    faster than gathering the valid pixels first."""
    valid = valid_depth(depth, max_depth)
    cam = _pixel_rays(intrinsics) * np.where(valid, depth, np.nan)[..., None]
    return camera_to_world_points(cam, pose), valid


@lru_cache(maxsize=8)
def _pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    rays = pixel_rays_camera(intrinsics)
    rays.flags.writeable = False  # shared between calls
    return rays


def box_mask(shape: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    """A boolean (H, W) mask that is true inside the pixel box (x1, y1, x2, y2), clipped to the image."""
    height, width = shape
    x1, y1, x2, y2 = box
    mask = np.zeros((height, width), dtype=bool)
    mask[max(0, y1) : min(height, y2), max(0, x1) : min(width, x2)] = True
    return mask


def box_iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    return box_intersection(a, b) / max(1e-9, _area(a) + _area(b) - box_intersection(a, b))


def box_intersection(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return float(max(0, w) * max(0, h))


def _area(box: tuple[int, int, int, int]) -> float:
    return float(max(0, box[2] - box[0]) * max(0, box[3] - box[1]))


MAX_DEPTH_M = 20.0  # metres: farther than any indoor depth camera reads; a median beyond it means millimetres
MAX_DEPTH_MM = 20_000  # the same in uint16 millimetres


def depth_mm_problem(millimetres: np.ndarray) -> str | None:
    """What is wrong with a uint16 depth image in millimetres (0 = no reading, else 1..``MAX_DEPTH_MM``), or None.

    The words complete a sentence that begins with the image's name, as ``depth_problem``'s do."""
    deepest = int(millimetres.max(initial=0))
    if deepest > MAX_DEPTH_MM:
        return (f"reads up to {deepest} mm ({deepest / 1000:g} m), beyond {MAX_DEPTH_MM} mm (the {MAX_DEPTH_M:.0f} m a "
                "depth camera indoors measures): uint16 depth is millimetres, with 0 for pixels without a reading")
    return None


def depth_problem(metres: np.ndarray) -> str | None:
    """What is wrong with a float depth image in metres (0 = no reading, else (0, ``MAX_DEPTH_M``]), or None.

    The words complete a sentence that begins with the image's name (``depth holds ...``)."""
    if not np.isfinite(metres).all():
        return "holds non-finite values; use 0 for pixels without a reading"
    if (metres < 0).any():
        return f"holds negative readings (down to {float(metres.min()):.3g}); use 0 for pixels without a reading"
    valid = metres[metres > 0]
    if valid.size and float(np.median(valid)) > MAX_DEPTH_M:
        return (f"has a median reading of {float(np.median(valid)):.4g}: that is millimetres, not metres (give uint16 "
                "millimetres, or float metres: divide by 1000)")
    if valid.size and float(valid.max()) > MAX_DEPTH_M:
        return (f"reads up to {float(valid.max()):.3g} m, beyond the {MAX_DEPTH_M:.0f} m a depth camera indoors "
                "measures; use 0 for pixels without a reading")
    return None

