"""A CPU-cheap segmenter for robots: a named furniture's detection box cut down to its dominant horizontal plane.

``DepthPlaneSegmenter`` (``name = "depth-plane"``) is a ``Segmenter`` with no segmentation model.
For each requested workspace name it takes the boxes of that name among the current frame's
detections, back-projects the box's depth pixels (``geometry.backproject``), builds a height
histogram (``bin_size``, 2 cm) of the points that face up (surface normal, from neighbouring
points, within ``max_tilt_deg`` = 20 degrees of vertical: a wall or a box side crosses every
height and would otherwise leave a stripe) and lie more than ``floor_clearance`` above the floor
(unless the name is "floor"), and keeps those within ``plane_tolerance`` (3 cm) of the fullest
bin's median height: a table's top without the floor seen under it, the wall behind or the
clutter on it. A box whose fullest bin holds fewer than ``min_pixels`` points (a vertical front, no depth) yields
no segment.

Where the boxes come from (the ``Segmenter`` protocol passes only the frame and the names):

- ``use_detections(detections)`` hands over the detector's detections of the frame about to be
  segmented; the next ``segment`` call uses them and forgets them (one frame, never reused);
- otherwise the ``detector`` given at construction is asked (``detector.detect(observation)``);
- with neither, ``segment`` refuses with a ``SegmenterInputError``.

Names match detection labels directly or through the oracle's spellings ("fridge" for
"refrigerator", "sofa" for "couch", "television" for "tv").

Surfaces no detector boxes (``surfaces``): a COCO detector has no countertop, shelf or desk, the
names the ``support`` namer gives most. Built with ``surfaces=`` a ``SurfaceSource`` (the support
namer: ``SupportWorkspaceNamer.surfaces_in``), the segmenter also returns one segment per surface
that source fitted under the frame's detections whose name is asked for: its mask is the fitted
plane's pixels (adapters/depth/support.py), its score the best score of the detections standing on it.
Handed the same namer object the agent names workspaces with, nothing is fitted twice; another
instance fits the frame again (same constants, same answer; about 15 ms a 224 x 224 frame).

It does not segment things neither a detector boxed nor a surface source fitted, and it does not
merge boxes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from hsgon_local.adapters.depth.support import WORKSPACE_WORD, estimate_floor, horizontal_pixels, world_points

from hsgon_local.types import Detection, Observation, Segment
from hsgon_local.types.errors import UserError
from hsgon_local.types.geometry import box_mask
from hsgon_local.types.interfaces import Detector, SurfaceSource

CAMERA_ABOVE_FLOOR = 1.576  # metres: AI2-THOR's default agent; the floor prior (see adapters/depth/support.py)


class SegmenterInputError(UserError, ValueError):
    """The depth-plane segmenter was given no boxes to refine, or an option out of range."""


class DepthPlaneSegmenter:
    """Segmenter: detection boxes of the asked-for names refined to their dominant horizontal plane."""

    name = "depth-plane"

    def __init__(
        self,
        detector: Detector | None = None,
        bin_size: float = 0.02,
        plane_tolerance: float = 0.03,
        floor_clearance: float = 0.1,
        min_pixels: int = 20,
        max_tilt_deg: float = 20.0,
        max_depth: float | None = None,
        camera_above_floor: float = CAMERA_ABOVE_FLOOR,
        surfaces: SurfaceSource | None = None,
    ) -> None:
        if bin_size <= 0 or plane_tolerance <= 0 or floor_clearance < 0 or min_pixels < 1:
            raise SegmenterInputError(
                "depth-plane options: bin_size and plane_tolerance must be > 0, floor_clearance >= 0, min_pixels >= 1"
            )
        self.detector = detector
        self.bin_size, self.plane_tolerance, self.floor_clearance = bin_size, plane_tolerance, floor_clearance
        self.min_pixels, self.max_depth, self.camera_above_floor = min_pixels, max_depth, camera_above_floor
        self.max_tilt_deg = max_tilt_deg
        self.surfaces = surfaces
        self._handed: list[Detection] | None = None

    def use_surfaces_of(self, source: SurfaceSource) -> None:
        """Segment the surfaces ``source`` fits in place of this segmenter's own source (a run hands over its
        support namer, so each frame is fitted once); a segmenter built without fitted surfaces ignores it."""
        if self.surfaces is not None:
            self.surfaces = source

    def use_detections(self, detections: Sequence[Detection]) -> None:
        """The current frame's detections, for the next ``segment`` call only."""
        self._handed = list(detections)

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]:
        detections = self._detections(observation)
        wanted = {name: _labels_for(name) for name in dict.fromkeys(names)}
        segments = self._from_boxes(observation, detections, wanted)
        if self.surfaces is not None and detections and wanted:
            segments += self._from_surfaces(observation, detections, wanted)
        return segments

    def _from_boxes(
        self, observation: Observation, detections: Sequence[Detection], wanted: dict[str, set[str]]
    ) -> list[Segment]:
        if not any(d.label in labels for d in detections for labels in wanted.values()):
            return []
        points, valid = world_points(observation, self.max_depth)
        floor = estimate_floor(points, valid, observation, self.camera_above_floor, 0.25)
        segments = []
        for name, labels in wanted.items():
            for detection in detections:
                if detection.label in labels:
                    mask = self._plane_mask(points, valid, detection.box, floor, keep_floor=name == "floor")
                    if mask is not None:
                        segments.append(Segment(name=name, box=_box_of(mask), mask=mask, score=detection.score))
        return segments

    def _from_surfaces(
        self, observation: Observation, detections: Sequence[Detection], wanted: dict[str, set[str]]
    ) -> list[Segment]:
        assert self.surfaces is not None
        segments = []
        for surface in self.surfaces.surfaces_in(observation, detections):
            if surface.name in wanted and int(surface.mask.sum()) >= self.min_pixels:
                segments.append(Segment(surface.name, _box_of(surface.mask), surface.mask.copy(), surface.score))
        return segments

    def _detections(self, observation: Observation) -> list[Detection]:
        if self._handed is not None:
            handed, self._handed = self._handed, None
            return handed
        if self.detector is None:
            raise SegmenterInputError(
                "the depth-plane segmenter has no boxes: build it with detector=... or call use_detections(...) first"
            )
        return self.detector.detect(observation)

    def _plane_mask(
        self, points: np.ndarray, valid: np.ndarray, box: tuple[int, int, int, int], floor: float, keep_floor: bool
    ) -> np.ndarray | None:
        region = box_mask(valid.shape, box) & valid
        if not region.any():
            return None
        # normals only inside the box (plus a pixel so its rim has neighbours): the costly part
        rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
        top, bottom = max(0, rows[0] - 1), min(valid.shape[0], rows[-1] + 2)
        left, right = max(0, cols[0] - 1), min(valid.shape[1], cols[-1] + 2)
        upward = np.zeros_like(region)
        upward[top:bottom, left:right] = horizontal_pixels(points[top:bottom, left:right], self.max_tilt_deg)
        region &= upward
        heights = np.where(region, points[..., 1], np.nan)
        if not keep_floor:
            heights[heights <= floor + self.floor_clearance] = np.nan
        chosen = np.isfinite(heights)
        if chosen.sum() < self.min_pixels:
            return None
        values = heights[chosen]
        bins = np.floor((values - values.min()) / self.bin_size).astype(int)
        counts = np.bincount(bins)
        if counts.max() < self.min_pixels:
            return None
        plane = float(np.median(values[bins == counts.argmax()]))
        return chosen & (np.abs(np.nan_to_num(heights, nan=np.inf) - plane) <= self.plane_tolerance)


def _labels_for(name: str) -> set[str]:
    """Detector labels that answer a workspace name (COCO labels and the oracle's spellings of them)."""
    return {name} | {label for label, word in WORKSPACE_WORD.items() if word == name}


def _box_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
