"""The perception of one frame: detect -> name the workspace each detection sits on -> segment the named workspaces.

The agent runs it on every frame and ``hsgon perceive`` on the one frame a person wants to check, so both see
the same detections, names and segments from the same adapters. Each role runs in a timing span (``detect``,
``lvlm``, ``segment``) with the counters its adapter reported. The frame is first cut to the setting's depth
range (readings beyond it read 0, no reading), for every role alike: a depth-based namer must not see the far
wall the graph may not use.

An LVLM that keys its answers by graph object (``InstanceKeyed``: the per-instance answer cache) gets, per
detection, the graph object it is: the caller's ``instance_keys`` says (the agent associates each detection with
its graph once, and uses that association again when it merges the frame).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from hsgon_local.types import Detection, Observation, Segment
from hsgon_local.types.interfaces import (
    Detector,
    ImageEncoder,
    InstanceKeyed,
    Segmenter,
    UsageReporting,
    UsesDetections,
    WorkspaceLVLM,
    usage_of,
)
from hsgon_local.types.timing import Timer

InstanceKeys = Callable[[Observation, Sequence[Detection]], Sequence[str | None]]  # the graph object of each


@dataclass
class Perception:
    """The three perception roles, and optionally an image encoder; any adapter satisfying the Protocols fits.

    With an ``image_encoder`` every detection's box is embedded and the merge's association also asks the
    embeddings to agree (``graph.OBJECT_MATCH_COSINE``, docs/protocol.md); without one (the default) it goes by
    names and geometry alone."""

    detector: Detector
    lvlm: WorkspaceLVLM
    segmenter: Segmenter
    image_encoder: ImageEncoder | None = None


@dataclass
class PerceivedFrame:
    """What the roles found in a frame: detections, the workspace name of each detection the LVLM named (by index),
    the segments of the named workspaces; ``counters`` per stage (what a cache replays) and the frame as perceived
    (within the depth range)."""

    observation: Observation
    detections: list[Detection]
    names: dict[int, str] = field(default_factory=dict)
    segments: list[Segment] = field(default_factory=list)
    counters: dict[str, dict[str, float]] = field(default_factory=dict)
    embeddings: dict[int, np.ndarray] | None = None  # by detection index, when the run has an image encoder


class PerceptionPipeline:
    """Runs the roles of a ``Perception`` on frames, timing each on ``timer``. Capabilities are checked once."""

    def __init__(self, perception: Perception, timer: Timer | None = None) -> None:
        self.perception = perception
        self.timer = timer or Timer()
        self._keyed = perception.lvlm if isinstance(perception.lvlm, InstanceKeyed) else None
        self._refines = perception.segmenter if isinstance(perception.segmenter, UsesDetections) else None
        self._reports: dict[int, tuple[object, bool]] = {}  # id -> (adapter, reports usage): a Protocol check costs ~20 us

    def _usage(self, adapter: object) -> dict[str, float]:
        """``usage_of``, with the capability checked once per adapter rather than on every frame."""
        known = self._reports.get(id(adapter))
        if known is None or known[0] is not adapter:
            known = self._reports[id(adapter)] = (adapter, isinstance(adapter, UsageReporting))
        return usage_of(adapter) if known[1] else {}

    @property
    def keyed(self) -> InstanceKeyed | None:
        """The LVLM, when it takes instance keys and wants to be told what each named detection became."""
        return self._keyed

    def perceive(self, observation: Observation, depth_range: float | None = None,
                 instance_keys: InstanceKeys | None = None) -> PerceivedFrame:
        """Detect, name, segment. ``instance_keys`` is asked only when the LVLM is keyed and there are detections."""
        observation = within_range(observation, depth_range)
        detector, lvlm, segmenter = self.perception.detector, self.perception.lvlm, self.perception.segmenter
        with self.timer.span("detect", detector.name) as span:
            detections = detector.detect(observation)
            span.add(frames=1, detections=len(detections), **self._usage(detector))
        frame = PerceivedFrame(observation, detections, counters={"detect": dict(span.counters)})
        encoder = self.perception.image_encoder
        if encoder is not None and detections:
            with self.timer.span("embed", encoder.name) as span:
                rows = encoder.encode_images(observation, [d.box for d in detections])
                span.add(boxes=len(detections), **self._usage(encoder))
            frame.counters["embed"] = dict(span.counters)
            frame.embeddings = dict(enumerate(np.asarray(rows, dtype=np.float32)))
        if detections:
            with self.timer.span("lvlm", lvlm.name) as span:
                if self._keyed is not None and instance_keys is not None:
                    # An instance already in the graph is asked about once: its id is the cache key.
                    keys = list(instance_keys(observation, detections))
                    frame.names = lvlm.infer(observation, detections, instance_keys=keys)  # type: ignore[call-arg]
                else:
                    frame.names = lvlm.infer(observation, detections)
                span.add(objects=len(detections), **self._usage(lvlm))
            frame.counters["lvlm"] = dict(span.counters)
        if frame.names:
            if self._refines is not None:
                self._refines.use_detections(detections)
            workspace_names = sorted(set(frame.names.values()))
            with self.timer.span("segment", segmenter.name) as span:
                frame.segments = segmenter.segment(observation, workspace_names)
                span.add(queries=len(workspace_names), segments=len(frame.segments), **self._usage(segmenter))
            frame.counters["segment"] = dict(span.counters)
        return frame

    def replay(self, counters: dict[str, dict[str, float]]) -> None:
        """Count a frame perceived earlier (a cache hit) as perceived again: the same counters, flagged as replays."""
        roles = {"detect": self.perception.detector, "lvlm": self.perception.lvlm, "segment": self.perception.segmenter,
                 "embed": self.perception.image_encoder}
        for stage, values in counters.items():
            with self.timer.span(stage, roles[stage].name) as span:
                span.add(cache_replays=1, **values)


def within_range(observation: Observation, depth_range: float | None) -> Observation:
    """The frame as the setting's sensor sees it: depth beyond ``depth_range`` reads 0 (no reading)."""
    if depth_range is None or not (observation.depth > depth_range).any():
        return observation
    return replace(observation, depth=np.where(observation.depth > depth_range, np.float32(0.0), observation.depth))
