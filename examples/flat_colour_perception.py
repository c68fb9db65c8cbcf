"""A deterministic perception stand-in that reads only the frame: the offline renderer's flat colours.

The offline world draws every object type in one flat colour, shaded per face (``hsgon_local.world.render``), so a
frame's pixels name their object types exactly. These three adapters use that and nothing else a robot
would not have: the colour image, the depth image, the pose and the camera (no ground-truth channel).
That makes them the test double for a robot's models wherever the ground truth can't travel (over HTTP,
through ROS, on a recorded sequence) while the decisions stay those of real perception, not a scan-and-
explore loop. They need the scene the frames came from (its types and colours) and refuse other frames only
in the sense that nothing is detected.

    import flat_colour_perception as fcp
    config = fcp.flat_colour_config("FloorPlan1")            # a RunConfig (local profile, semantic ranker)

- detector: one detection per COCO-mapped object type with at least ``min_pixels`` pixels in the frame;
- LVLM: the furniture parent of the scene object of that type nearest to the detection's back-projected
  median point (the oracle's answer, found by geometry instead of the instance mask);
- segmenter: one segment per asked-for workspace name, the pixels of the types with that name.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np

from hsgon_local.config.adapter_registry import PIXELS, AdapterConfig, BuildContext, adapter_types, register_adapter
from hsgon_local.config.run_config import RunConfig, make_run_config
from hsgon_local.types import Detection, Observation, Segment
from hsgon_local.types.geometry import backproject
from hsgon_local.types.vocabulary import THOR_TO_COCO, natural_name
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import Scene, load_scenes


@lru_cache(maxsize=8)
def _scene(scenes: str | None, name: str) -> Scene:
    return load_scenes(scenes)[name]


@lru_cache(maxsize=8)
def colour_table(scenes: str | None, name: str) -> tuple[dict[int, str], Scene]:
    """Packed RGB (r << 16 | g << 8 | b) -> object type, for every shaded face colour of the scene's objects.

    Colours two types share are left out (ambiguous); the room shell's colours map to nothing."""
    scene = _scene(scenes, name)
    renderer = Renderer(scene)
    lut = renderer._lut.reshape(-1, 6, 3)  # the renderer's own colour table: the exact shaded colours
    owners: dict[int, set[str]] = {}
    for index, obj in enumerate(scene.objects):
        for colour in lut[index]:
            owners.setdefault(_pack(colour), set()).add(obj.type)
    shell = {_pack(c) for row in lut[len(scene.objects):] for c in row}
    return {code: next(iter(types)) for code, types in owners.items() if len(types) == 1 and code not in shell}, scene


def _pack(colour: np.ndarray) -> int:
    r, g, b = (int(v) for v in colour)
    return (r << 16) | (g << 8) | b


def type_masks(rgb: np.ndarray, table: dict[int, str]) -> dict[str, np.ndarray]:
    """Object type -> boolean mask of its pixels, types in sorted order (deterministic)."""
    packed = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    codes = np.unique(packed)
    masks: dict[str, np.ndarray] = {}
    for code in codes:
        kind = table.get(int(code))
        if kind is not None:
            mask = packed == code
            masks[kind] = masks[kind] | mask if kind in masks else mask
    return dict(sorted(masks.items()))


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)


class FlatColourDetector:
    name = "flat-colour"

    def __init__(self, scenes: str | None, scene: str, min_pixels: int) -> None:
        self.table, self.scene = colour_table(scenes, scene)
        self.min_pixels = min_pixels

    def detect(self, observation: Observation) -> list[Detection]:
        detections = []
        for kind, mask in type_masks(observation.rgb, self.table).items():
            label = THOR_TO_COCO.get(kind)
            if label is not None and int(mask.sum()) >= self.min_pixels:
                detections.append(Detection(label=label, box=_box(mask), score=1.0, mask=mask))
        return detections


class FlatColourLVLM:
    name = "flat-colour"

    def __init__(self, scenes: str | None, scene: str) -> None:
        self.table, self.scene = colour_table(scenes, scene)

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        answers: dict[int, str] = {}
        masks = type_masks(observation.rgb, self.table)
        for i, detection in enumerate(detections):
            kind = next((k for k, m in masks.items() if detection.mask is not None and (m & detection.mask).any()), None)
            if kind is None or detection.mask is None:
                continue
            points = backproject(observation.depth, observation.pose, observation.intrinsics, detection.mask)
            if len(points) == 0:
                continue
            centre = np.median(points, axis=0)
            candidates = self.scene.objects_of_type(kind)
            nearest = min(candidates, key=lambda o: float(np.linalg.norm(np.asarray(o.aabb_center) - centre)))
            parent = self.scene.furniture_parent(nearest)
            if parent is not None and parent.type != "Floor":
                answers[i] = natural_name(parent.type)
        return answers


class FlatColourSegmenter:
    name = "flat-colour"

    def __init__(self, scenes: str | None, scene: str, min_pixels: int) -> None:
        self.table, self.scene = colour_table(scenes, scene)
        self.min_pixels = min_pixels

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]:
        wanted = set(names)
        segments = []
        for kind, mask in type_masks(observation.rgb, self.table).items():
            name = natural_name(kind)
            if name in wanted and int(mask.sum()) >= self.min_pixels:
                segments.append(Segment(name=name, box=_box(mask), mask=mask))
        return segments


def _register(name: str, role: str) -> Any:
    """Register once: a test module and an example may both import this file."""
    if name in adapter_types(role):
        from hsgon_local.config.adapter_registry import adapter_class

        existing = adapter_class(name, role)
        return lambda cls: existing
    return register_adapter(name, role)


@_register("flat-colour-detector", "detector")
@dataclass(frozen=True)
class FlatColourDetectorConfig(AdapterConfig):
    scene: str = "FloorPlan1"
    scenes: str | None = None  # scene file; None: the built-in iTHOR scenes
    min_pixels: int = field(default=30, metadata=PIXELS)  # a declared range, as every config number (design.md 4)

    def build(self, context: BuildContext) -> Any:
        return FlatColourDetector(self.scenes, self.scene, self.min_pixels)


@_register("flat-colour-lvlm", "lvlm")
@dataclass(frozen=True)
class FlatColourLVLMConfig(AdapterConfig):
    scene: str = "FloorPlan1"
    scenes: str | None = None

    def build(self, context: BuildContext) -> Any:
        return FlatColourLVLM(self.scenes, self.scene)


@_register("flat-colour-segmenter", "segmenter")
@dataclass(frozen=True)
class FlatColourSegmenterConfig(AdapterConfig):
    scene: str = "FloorPlan1"
    scenes: str | None = None
    min_pixels: int = field(default=30, metadata=PIXELS)  # a declared range, as every config number (design.md 4)

    def build(self, context: BuildContext) -> Any:
        return FlatColourSegmenter(self.scenes, self.scene, self.min_pixels)


def flat_colour_config(scene: str, scenes: str | None = None, ranker: str = "semantic",
                       setting: str = "constrained") -> RunConfig:
    """The local profile with flat-colour perception of one scene (the frames must come from that scene)."""
    from hsgon_local.config.adapter_registry import adapter_class

    base = make_run_config("local", ranker, "oracle", setting=setting)
    return replace(base, perception="flat-colour",
                   detector=adapter_class("flat-colour-detector")(scene=scene, scenes=scenes),
                   lvlm=adapter_class("flat-colour-lvlm")(scene=scene, scenes=scenes),
                   segmenter=adapter_class("flat-colour-segmenter")(scene=scene, scenes=scenes)).validated()
