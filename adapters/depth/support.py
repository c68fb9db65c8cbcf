"""Workspace naming with no vision-language model: what each detected object stands on, from depth.

``SupportWorkspaceNamer`` (``name = "support"``) is a ``WorkspaceLVLM`` for robots with 2 CPU cores
and no VLM. For every detection of a frame it back-projects the depth (metres; ``geometry``'s pixel
rays and the frame's pose, the same arithmetic as ``geometry.backproject``) and answers with the
name of the surface under the object. Nothing is learnt; every number below is a documented
constant (class attributes and module tables, so a robot with another camera height can change
them). The constants were chosen on rendered frames of the 60 real iTHOR scenes, the same frames
``benchmarks/support_namer.py`` measures on: there is no held-out set, so read its rates as a fit.

How the support is found, per detection:

0. *Cut off by the frame's bottom edge*: a furniture detection whose box (or mask) reaches the last
   row is answered "floor" with kind "assumed": what it stands on is out of view, and furniture
   stands on the floor (a prior, not a measurement). Other cut-off objects go through 1-3 with the
   lowest points in view.
1. *The object's foot.* The bottom band of its pixels (the mask's lowest ``BAND`` fraction of rows
   when the detection has a mask, else the box's, central 60 % of columns) plus a strip just below
   the box (where the surface in front of the object shows) are back-projected. The foot is the
   median x-z of the band's points; the object's bottom is the 20th height percentile of band and
   strip (boxes include surface pixels in front of the object, which are at the support's
   height), the 5th for a furniture detection (its band is mostly its own seat or front).
2. *Furniture a COCO detector sees* (``FURNITURE``: dining table, bed, couch, chair, bench, toilet,
   sink, refrigerator, oven, microwave, tv). A furniture detection's top is the highest
   horizontal plane among its points whose height lies in the class's ``TOP_RANGE`` (seats 0.3-0.65 m
   above the floor, bed 0.3-0.8, dining table 0.55-1.0, sink 0.5-1.1, refrigerator 1.4-2.3,
   microwave 1.1-2.2, tv 0.4-2.5: a box around a chair tucked under a desk also holds the desk's
   top) found with a 2 cm height histogram (the highest bin holding at least ``PEAK_SHARE`` of the
   biggest bin); its footprint is the x-z extent of that plane's points. The object rests *on* it
   when its bottom is within ``ON_TOLERANCE`` (8 cm) of the top and its foot within
   ``FOOTPRINT_MARGIN`` (10 cm) of the footprint. A sink holds things only *inside*: the bottom 3 cm
   or more below the sink's top (its rim) and more than 0.3 m above the floor, the foot over the
   points below the rim. An oven never supports (a stove top is level with the counter beside it;
   the fitted surface names what is there). Among several, the top nearest the bottom wins.
3. *Otherwise a horizontal surface fitted in the depth under the object*: among the frame's points
   within ``NEIGHBOURHOOD`` (0.3 m) horizontally of the foot and no higher than the object's
   bottom + 5 cm, the highest 2 cm height bin holding at least ``PEAK_SHARE`` of the biggest one.
   The surface's patch is the set of frame points at that height (+-3 cm) connected to the foot
   on a 5 cm x-z grid, at most ``PATCH_RADIUS`` (1.5 m) away; its longer and shorter x-z extent
   are measured.

How a fitted surface is named (``name_surface``), by what can be measured: h = height above the
floor (the floor is the median height of the frame's points within 0.25 m of the prior the camera
height gives, ``CAMERA_ABOVE_FLOOR`` = 1.576 m for AI2-THOR's default agent), the patch's longer
extent, what stands on it, and the room the frame's detections suggest (kitchen cues:
refrigerator, oven, microwave, toaster, sink, dining table and kitchenware; bedroom cues: bed,
laptop, book, clock, teddy bear, cell phone, keyboard, mouse, remote; a tie is no room):

- h < 0.2 m: "floor";  h > 1.15 m: "shelf";
- bedroom: h >= 0.9 "dresser"; h >= 0.74, or a laptop, keyboard or mouse on the patch, or a patch
  longer than 1.2 m: "desk"; h >= 0.5 "side table"; lower "shelf";
- kitchen or no cue, 0.8-1.15 m: "countertop" in a kitchen or when longer than 1.2 m, else "table";
  0.6-0.8 m: "dining table" in a kitchen, else "table"; 0.2-0.6 m: "shelf".

Workspace words are the oracle's (natural names of AI2-THOR types: "fridge", "sofa", "television"
for a furniture detection labelled refrigerator, couch, tv), so graphs built by either compare.

Fitted surfaces as workspace segments (``surfaces_in`` / ``surfaces_of_last_frame``): a COCO detector
boxes no countertop, shelf or desk, so a segmenter that refines detection boxes has nothing to cut
for the names step 3 gives. The namer keeps, for the last frame it measured, every surface it
fitted (``FittedSurface``: name, height, the pixel region of the plane and the detections on it),
and ``adapters/depth/depth_plane.py`` returns a workspace segment for each one whose name is asked for.
The pixel region is the frame's pixels on the fitted plane's height (+-3 cm), facing up (normal
within 20 degrees of vertical: a wall crossing that height is not the surface) and inside the
patch's x-z cells; surfaces of one name at one height whose regions touch are one surface (three
mugs on a counter give one countertop). ``surfaces_in(observation, detections)`` answers from the
last measurement when it was of this very frame (the same objects, as the agent hands them to the
namer and then to the segmenter), else measures the frame again.

What it refuses to do: guess without depth (a frame with no valid depth under an object gets no
name for it, as an LVLM that can't see it), or name an object's support from another frame.
``support_of`` returns the whole measurement (``Support``), which the benchmark
(``benchmarks/support_namer.py``) checks against the simulator's parent receptacle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hsgon_local.types import Detection, FittedSurface, Observation
from hsgon_local.types.errors import UserError
from hsgon_local.types.geometry import backproject_image, box_mask

FURNITURE = frozenset(
    {"dining table", "bed", "couch", "chair", "bench", "toilet", "sink", "refrigerator", "oven", "microwave", "tv"}
)
# Where each furniture class's top can be, in metres above the floor: a box drawn around a chair
# tucked under a desk also holds the desk's top, and a box around a microwave the counter it stands on.
TOP_RANGE = {
    "chair": (0.3, 0.65), "bench": (0.3, 0.65), "couch": (0.3, 0.65), "toilet": (0.3, 0.65), "bed": (0.3, 0.8),
    "dining table": (0.55, 1.0), "sink": (0.5, 1.1), "refrigerator": (1.4, 2.3), "microwave": (1.1, 2.2),
    "tv": (0.4, 2.5),
}
# Things sit *inside* a sink (below its rim, over its basin), never on it; a stove top (oven) is level
# with the counter beside it, so its box can't tell them apart and the fitted surface names what is there.
INSIDE_ONLY = frozenset({"sink"})
NEVER_SUPPORTS = frozenset({"oven"})
KITCHEN_CUES = frozenset(
    {"refrigerator", "oven", "microwave", "toaster", "sink", "bowl", "knife", "fork", "spoon", "apple", "banana",
     "orange", "wine glass", "dining table"}
)
BEDROOM_CUES = frozenset({"bed", "laptop", "book", "clock", "teddy bear", "cell phone", "keyboard", "mouse", "remote"})
DESK_THINGS = frozenset({"laptop", "keyboard", "mouse"})
# Workspace names are spelled as the oracle LVLM spells them (natural names of AI2-THOR types), so a
# graph built with this namer and one built with the oracle use the same words for the same furniture.
WORKSPACE_WORD = {"refrigerator": "fridge", "couch": "sofa", "tv": "television"}


class FrameError(UserError, ValueError):
    """A frame the depth-based adapters cannot read (no (H, W) depth map matching the RGB frame)."""


@dataclass(frozen=True)
class Support:
    """What an object was found to stand on: a furniture detection or a fitted horizontal surface."""

    name: str
    kind: str  # "furniture" (on or inside a detection), "surface" (fitted in the depth) or "assumed" (see below)
    height: float  # world y of the supporting surface, metres
    centre: tuple[float, float, float]  # world centroid of the supporting plane's points
    extent: tuple[float, float]  # longer and shorter x-z size of that plane's points, metres
    furniture: int | None = None  # index of the furniture detection, for kind "furniture"


@dataclass(frozen=True)
class _Patch:
    """The x-z cells a fitted plane was grown over: ``reached[i, j]`` covers ``origin + (i, j) * cell``."""

    height: float
    origin: tuple[float, float]
    reached: np.ndarray  # (n, n) bool


@dataclass
class _LastFrame:
    """What ``support_of`` measured last: the frame (by identity), its points and the fitted patches."""

    observation: Observation
    detections: list[Detection]
    frame: _Frame
    supports: dict[int, Support]
    patches: dict[int, _Patch]


@dataclass
class _Frame:
    """Per-frame world coordinates of every pixel (NaN where the depth is invalid) and the floor."""

    points: np.ndarray  # (H, W, 3)
    valid: np.ndarray  # (H, W) bool
    floor: float
    flat: np.ndarray  # (N, 3) the valid pixels' points, gathered once per frame


class SupportWorkspaceNamer:
    """WorkspaceLVLM: names each detection's workspace from 3-D support in the same frame's depth."""

    name = "support"

    BAND = 0.2  # bottom fraction of an object's rows that holds its lowest points
    BELOW = 0.15  # strip under the box, as a fraction of its height, where the surface in front shows
    BIN = 0.02  # metres: height histogram bin
    PEAK_SHARE = 0.25  # a plane is a height bin with at least this share of the biggest bin
    PLANE_TOLERANCE = 0.03  # metres: a point belongs to a plane within this height
    ON_TOLERANCE = 0.08  # metres: an object's bottom this close to a furniture top rests on it
    FOOTPRINT_MARGIN = 0.10  # metres: how far outside a furniture footprint the foot may be
    NEIGHBOURHOOD = 0.3  # metres: horizontal radius around the foot searched for a surface
    PATCH_RADIUS = 1.5  # metres: how far a fitted patch is grown from the foot
    CELL = 0.05  # metres: x-z grid used to grow a patch
    CAMERA_ABOVE_FLOOR = 1.576  # metres: AI2-THOR's default agent (0.901 + 0.675)
    FLOOR_SEARCH = 0.25  # metres: the floor plane is looked for this far around the prior

    def __init__(self, max_depth: float | None = None) -> None:
        self.max_depth = max_depth
        self._last: _LastFrame | None = None

    # -- WorkspaceLVLM ----------------------------------------------------------------------------

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        return {i: support.name for i, support in self.support_of(observation, detections).items()}

    # -- fitted surfaces as workspace segments ------------------------------------------------------

    def surfaces_in(self, observation: Observation, detections: Sequence[Detection]) -> list[FittedSurface]:
        """The surfaces fitted under ``detections`` in ``observation``: the last measurement's when it was of
        these very objects (no second fit), else the frame is measured now."""
        last = self._last
        same = (last is not None and last.observation is observation and len(last.detections) == len(detections)
                and all(a is b for a, b in zip(last.detections, detections, strict=True)))
        if not same:
            self.support_of(observation, detections)
        return self.surfaces_of_last_frame()

    def surfaces_of_last_frame(self) -> list[FittedSurface]:
        """Every surface fitted in the last frame ``support_of`` measured, one per name, height and region."""
        last = self._last
        if last is None:
            return []
        surfaces: list[FittedSurface] = []
        for index, patch in sorted(last.patches.items()):
            mask = self._patch_pixels(last.frame, patch)
            if not mask.any():
                continue
            score = float(last.detections[index].score)
            fitted = FittedSurface(last.supports[index].name, patch.height, mask, (index,), score)
            surfaces = _merge_surface(surfaces, fitted, self.PLANE_TOLERANCE)
        return surfaces

    def _patch_pixels(self, frame: _Frame, patch: _Patch) -> np.ndarray:
        """(H, W) bool: pixels on the patch's plane, facing up, inside its reached x-z cells."""
        on_plane = frame.valid & (np.abs(np.nan_to_num(frame.points[..., 1], nan=np.inf) - patch.height)
                                  <= self.PLANE_TOLERANCE)
        size = patch.reached.shape[0]
        cells = np.floor((frame.points[..., [0, 2]] - np.asarray(patch.origin)) / self.CELL)
        inside = on_plane & np.all((cells >= 0) & (cells < size), axis=-1)
        rows, cols = np.nonzero(inside)
        reached = np.zeros_like(inside)
        cell = cells[rows, cols].astype(int)
        reached[rows, cols] = patch.reached[cell[:, 0], cell[:, 1]]
        if not reached.any():
            return reached
        # normals only inside the region's bounding box (plus a pixel of rim): the costly part
        top, bottom = max(0, rows.min() - 1), min(inside.shape[0], rows.max() + 2)
        left, right = max(0, cols.min() - 1), min(inside.shape[1], cols.max() + 2)
        upward = np.zeros_like(inside)
        upward[top:bottom, left:right] = horizontal_pixels(frame.points[top:bottom, left:right])
        return reached & upward

    # -- measurement ------------------------------------------------------------------------------

    def support_of(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, Support]:
        """The support of every detection that has depth under it, by detection index."""
        frame = self._frame(observation)
        tops = {j: self._furniture_top(frame, d) for j, d in enumerate(detections) if d.label in FURNITURE}
        feet = {i: self._foot(frame, d) for i, d in enumerate(detections)}
        room = _room_cue([d.label for d in detections])
        supports: dict[int, Support] = {}
        patches: dict[int, _Patch] = {}
        for i in range(len(detections)):
            foot = feet[i]
            if foot is None:
                continue
            if detection_cut_off_below(detections[i], frame.valid.shape) and detections[i].label in FURNITURE:
                # What it stands on is out of view; furniture stands on the floor (a prior, not a measurement).
                supports[i] = Support("floor", "assumed", frame.floor, (foot[0], frame.floor, foot[2]), (0.0, 0.0))
                continue
            on_furniture = self._on_furniture(i, foot, tops, detections, frame.floor)
            if on_furniture is not None:
                supports[i] = on_furniture
                continue
            fitted = self._fitted_surface(frame, foot, detections, feet, room)
            if fitted is not None:
                supports[i], patches[i] = fitted
        self._last = _LastFrame(observation, list(detections), frame, supports, patches)
        return supports

    def _frame(self, observation: Observation) -> _Frame:
        points, valid = world_points(observation, self.max_depth)
        floor = estimate_floor(points, valid, observation, self.CAMERA_ABOVE_FLOOR, self.FLOOR_SEARCH)
        # Surfaces are fitted on every k-th pixel each way, k keeping about 300 pixels a side: a 600x600
        # frame costs what a 300x300 one does, and a 5 cm patch grid needs no more.
        step = max(1, round(max(valid.shape) / 300))
        return _Frame(points, valid, floor, points[::step, ::step][valid[::step, ::step]])

    def _region(self, frame: _Frame, detection: Detection) -> np.ndarray:
        shape = frame.valid.shape
        if detection.mask is not None and detection.mask.shape == shape and detection.mask.any():
            return detection.mask.astype(bool)
        return box_mask(shape, detection.box)

    def _foot(self, frame: _Frame, detection: Detection) -> tuple[float, float, float] | None:
        """(x, bottom height, z) of the object's lowest points, or None without depth there."""
        region = self._region(frame, detection)
        rows = np.flatnonzero(region.any(axis=1))
        cols = np.flatnonzero(region.any(axis=0))
        if len(rows) == 0:
            return None
        top, bottom, left, right = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        band_rows = max(2, int(round((bottom - top) * self.BAND)))
        margin = int((right - left) * 0.2)
        band = np.zeros_like(region)
        band[bottom - band_rows : bottom, left + margin : right - margin] = True
        band &= region
        points = frame.points[band & frame.valid]
        if len(points) < 3:
            return None
        below = np.zeros_like(region)
        below[bottom : bottom + max(2, int(round((bottom - top) * self.BELOW))), left + margin : right - margin] = True
        under = frame.points[below & frame.valid]
        heights = np.concatenate([points[:, 1], under[:, 1]]) if len(under) else points[:, 1]
        # furniture's bottom band is mostly its own seat or front: only its lowest points reach the floor
        lowest = np.percentile(heights, 5 if detection.label in FURNITURE else 20)
        return (float(np.median(points[:, 0])), float(lowest), float(np.median(points[:, 2])))

    def _furniture_top(self, frame: _Frame, detection: Detection) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(top height, plane points, all points above the floor) of a furniture detection."""
        if detection.label in NEVER_SUPPORTS:
            return None
        points = frame.points[self._region(frame, detection) & frame.valid]
        points = points[points[:, 1] > frame.floor + 0.1]
        low, high = TOP_RANGE.get(detection.label, (0.1, 3.0))
        in_range = points[(points[:, 1] >= frame.floor + low) & (points[:, 1] <= frame.floor + high)]
        if len(in_range) < 10:
            return None
        top = highest_plane(in_range[:, 1], self.BIN, self.PEAK_SHARE)
        plane = points[np.abs(points[:, 1] - top) <= self.PLANE_TOLERANCE]
        return top, plane, points

    def _on_furniture(
        self,
        i: int,
        foot: tuple[float, float, float],
        tops: dict[int, tuple[float, np.ndarray, np.ndarray] | None],
        detections: Sequence[Detection],
        floor: float,
    ) -> Support | None:
        x, bottom, z = foot
        best: tuple[float, Support] | None = None
        for j, top_info in tops.items():
            if j == i or top_info is None:
                continue
            top, plane, points = top_info
            label = detections[j].label
            resting = (
                label not in INSIDE_ONLY
                and abs(bottom - top) <= self.ON_TOLERANCE
                and _inside_xz(plane, x, z, self.FOOTPRINT_MARGIN)
            )
            basin = points[points[:, 1] < top - self.PLANE_TOLERANCE]
            inside = (
                label in INSIDE_ONLY
                and floor + 0.3 < bottom < top - self.PLANE_TOLERANCE
                and _inside_xz(basin, x, z, 0.0)
            )
            if not (resting or inside):
                continue
            gap = abs(bottom - top)
            if best is None or gap < best[0]:
                word = WORKSPACE_WORD.get(label, label)
                best = (gap, Support(word, "furniture", top, _centroid(plane), _extent(plane), j))
        return best[1] if best else None

    def _fitted_surface(
        self,
        frame: _Frame,
        foot: tuple[float, float, float],
        detections: Sequence[Detection],
        feet: dict[int, tuple[float, float, float] | None],
        room: str,
    ) -> tuple[Support, _Patch] | None:
        x, bottom, z = foot
        points = frame.flat
        # a cheap square cut first: the rest of the work then runs on the patch's surroundings only
        points = points[(np.abs(points[:, 0] - x) <= self.PATCH_RADIUS) & (np.abs(points[:, 2] - z) <= self.PATCH_RADIUS)]
        near = points[np.hypot(points[:, 0] - x, points[:, 2] - z) <= self.NEIGHBOURHOOD]
        near = near[near[:, 1] <= bottom + 0.05]
        if len(near) < 5:
            return None
        height = highest_plane(near[:, 1], self.BIN, self.PEAK_SHARE)
        patch, cells = _grow_patch(points, (x, z), height, self.PLANE_TOLERANCE, self.CELL, self.PATCH_RADIUS)
        if len(patch) == 0:
            patch = near[np.abs(near[:, 1] - height) <= self.PLANE_TOLERANCE]
            cells = _cells_of(patch, (x, z), self.CELL, self.PATCH_RADIUS)
        extent = _extent(patch)
        standing = [
            d.label for d, f in zip(detections, (feet[k] for k in range(len(detections))), strict=True)
            if f is not None and abs(f[1] - height) <= self.ON_TOLERANCE and _inside_xz(patch, f[0], f[2], self.CELL)
        ]
        name = name_surface(height - frame.floor, extent, standing, room)
        return Support(name, "surface", height, _centroid(patch), extent), _Patch(height, *cells)


# --------------------------------------------------------------------------------------------- frame geometry


def world_points(observation: Observation, max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) world coordinates of every pixel (NaN without a valid depth) and the (H, W) validity mask: the
    frame checked, then ``geometry.backproject_image``."""
    depth = np.asarray(observation.depth, dtype=np.float32)
    frame_size = np.asarray(observation.rgb).shape[:2]
    if depth.ndim != 2 or depth.shape != frame_size:
        raise FrameError(
            f"observation.depth must be an (H, W) map in metres the size of the RGB frame {frame_size}, got {depth.shape}"
        )
    return backproject_image(depth, observation.pose, observation.intrinsics, max_depth)


def horizontal_pixels(points: np.ndarray, max_tilt_deg: float = 20.0) -> np.ndarray:
    """(H, W) bool: pixels whose surface normal (from neighbouring points) is within ``max_tilt_deg`` of vertical.

    A wall or the side of a box crosses every height, so a height band alone would keep a stripe of
    it; the normal tells a horizontal surface from those. Pixels next to a depth edge or without
    depth are False.
    """
    across = np.full(points.shape, np.nan)
    down = np.full(points.shape, np.nan)
    across[:, 1:-1] = points[:, 2:] - points[:, :-2]
    down[1:-1] = points[2:] - points[:-2]
    ax, ay, az = across[..., 0], across[..., 1], across[..., 2]
    bx, by, bz = down[..., 0], down[..., 1], down[..., 2]
    # the cross product written out: only its y component and its length are needed
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    with np.errstate(invalid="ignore", divide="ignore"):
        upright = np.abs(ny) / np.sqrt(nx * nx + ny * ny + nz * nz)
    return np.nan_to_num(upright, nan=0.0) >= np.cos(np.radians(max_tilt_deg))


def estimate_floor(
    points: np.ndarray, valid: np.ndarray, observation: Observation, camera_above_floor: float, search: float
) -> float:
    """The floor's world height: the median of the points near the camera-height prior, else the prior."""
    prior = observation.pose.camera_position[1] - camera_above_floor
    heights = points[..., 1][valid]
    near = heights[np.abs(heights - prior) <= search]
    return float(np.median(near)) if len(near) >= max(20, 0.02 * valid.size) else prior


# --------------------------------------------------------------------------------------------- naming


def name_surface(height_above_floor: float, extent: tuple[float, float], standing: Sequence[str], room: str) -> str:
    """The name of a fitted horizontal surface from its height, size and what stands on it (module docstring)."""
    h, longer = height_above_floor, extent[0]
    if h < 0.2:
        return "floor"
    if h > 1.15:
        return "shelf"
    if room == "bedroom":
        if h >= 0.9:
            return "dresser"
        if h >= 0.74 or DESK_THINGS & set(standing) or longer > 1.2:
            return "desk"
        return "side table" if h >= 0.5 else "shelf"
    if h >= 0.8:
        return "countertop" if room == "kitchen" or longer > 1.2 else "table"
    if h >= 0.6:
        return "dining table" if room == "kitchen" else "table"
    return "shelf"


def _room_cue(labels: Sequence[str]) -> str:
    kitchen = sum(label in KITCHEN_CUES for label in labels)
    bedroom = sum(label in BEDROOM_CUES for label in labels)
    if kitchen == bedroom:
        return "unknown"
    return "kitchen" if kitchen > bedroom else "bedroom"


# --------------------------------------------------------------------------------------------- geometry


def detection_cut_off_below(detection: Detection, shape: tuple[int, int]) -> bool:
    """Whether the detection reaches the frame's bottom row (its lowest points may be out of view)."""
    if detection.mask is not None and detection.mask.shape == shape:
        return bool(detection.mask[-1].any())
    return detection.box[3] >= shape[0]


def highest_plane(heights: np.ndarray, bin_size: float, share: float) -> float:
    """Centre of the highest height bin holding at least ``share`` of the biggest bin's count."""
    low = float(heights.min())
    bins = np.floor((heights - low) / bin_size).astype(int)
    counts = np.bincount(bins)
    qualified = np.flatnonzero(counts >= max(1, share * counts.max()))
    top_bin = int(qualified[-1])
    members = heights[bins == top_bin]
    return float(np.median(members))


def _inside_xz(points: np.ndarray, x: float, z: float, margin: float) -> bool:
    if len(points) == 0:
        return False
    low, high = points[:, [0, 2]].min(axis=0) - margin, points[:, [0, 2]].max(axis=0) + margin
    return bool(low[0] <= x <= high[0] and low[1] <= z <= high[1])


def _centroid(points: np.ndarray) -> tuple[float, float, float]:
    centre = np.median(points, axis=0) if len(points) else np.full(3, np.nan)
    return (float(centre[0]), float(centre[1]), float(centre[2]))


def _extent(points: np.ndarray) -> tuple[float, float]:
    if len(points) == 0:
        return (0.0, 0.0)
    size = points[:, [0, 2]].max(axis=0) - points[:, [0, 2]].min(axis=0)
    return (float(size.max()), float(size.min()))


def _grow_patch(
    points: np.ndarray, seed: tuple[float, float], height: float, tolerance: float, cell: float, radius: float
) -> tuple[np.ndarray, tuple[tuple[float, float], np.ndarray]]:
    """Points at ``height`` connected to ``seed`` on an x-z grid of ``cell`` (8-connected, one-cell gaps bridged),
    and the grid: (its origin, the reached cells)."""
    on_plane = points[(np.abs(points[:, 1] - height) <= tolerance)]
    on_plane = on_plane[np.hypot(on_plane[:, 0] - seed[0], on_plane[:, 2] - seed[1]) <= radius]
    size = int(np.ceil(2 * radius / cell)) + 1
    origin = (seed[0] - radius, seed[1] - radius)
    if len(on_plane) == 0:
        return on_plane, (origin, np.zeros((size, size), dtype=bool))
    cells = np.floor((on_plane[:, [0, 2]] - np.asarray(origin)) / cell).astype(int).clip(0, size - 1)
    occupied = np.zeros((size, size), dtype=bool)
    occupied[cells[:, 0], cells[:, 1]] = True
    start = (min(size - 1, int(radius / cell)), min(size - 1, int(radius / cell)))
    reached = _flood(occupied, start)
    return on_plane[reached[cells[:, 0], cells[:, 1]]], (origin, reached)


def _cells_of(
    points: np.ndarray, seed: tuple[float, float], cell: float, radius: float
) -> tuple[tuple[float, float], np.ndarray]:
    """The grid ``_grow_patch`` uses, with the cells ``points`` fall in marked (no growing)."""
    size = int(np.ceil(2 * radius / cell)) + 1
    origin = (seed[0] - radius, seed[1] - radius)
    occupied = np.zeros((size, size), dtype=bool)
    if len(points):
        cells = np.floor((points[:, [0, 2]] - np.asarray(origin)) / cell).astype(int).clip(0, size - 1)
        occupied[cells[:, 0], cells[:, 1]] = True
    return origin, occupied


def _merge_surface(surfaces: list[FittedSurface], new: FittedSurface, tolerance: float) -> list[FittedSurface]:
    """``surfaces`` with ``new`` added, or united with the one of its name and height whose region it touches."""
    for k, old in enumerate(surfaces):
        if old.name == new.name and abs(old.height - new.height) <= tolerance and (_dilate(old.mask, 1) & new.mask).any():
            united = FittedSurface(old.name, old.height, old.mask | new.mask, old.detections + new.detections,
                                   max(old.score, new.score))
            return [*surfaces[:k], united, *surfaces[k + 1 :]]
    return [*surfaces, new]


def _flood(occupied: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells reachable from the occupied cell nearest ``start`` through occupied cells at most 2 apart."""
    reached = np.zeros_like(occupied)
    filled = np.argwhere(occupied)
    if len(filled) == 0:
        return reached
    first = filled[np.argmin(np.abs(filled - np.asarray(start)).sum(axis=1))]
    reached[first[0], first[1]] = True
    while True:  # grow by a 5x5 dilation restricted to occupied cells until nothing changes
        grown = _dilate(reached, 2) & occupied
        if (grown == reached).all():
            return reached
        reached = grown


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Square (2 radius + 1) dilation, separable: rows, then columns."""
    padded = np.pad(mask, radius)
    rows = np.zeros_like(padded)
    for shift in range(2 * radius + 1):
        rows[:, radius:-radius] |= padded[:, shift : shift + mask.shape[1]]
    out = np.zeros_like(mask)
    for shift in range(2 * radius + 1):
        out |= rows[shift : shift + mask.shape[0], radius:-radius]
    return out
