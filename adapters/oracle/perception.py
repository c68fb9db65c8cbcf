"""Oracle perception: the simulator's instance masks standing in for real models.

They return only what a real model would (a label, a box, a mask, a workspace *name*), never
a simulator id, so instance association, merging and edges run on geometry exactly as with
real models. Optional seeded noise (missed detections, box jitter, wrong workspace names)
supports robustness studies (``--perception-noise``); the noise is reseeded at every episode
start from the adapter's seed and the episode's, so a result never depends on which episodes a
process ran before it (one worker or many give the same bytes).
"""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np

from hsgon_local.types import Detection, GroundTruth, Observation, Segment
from hsgon_local.types.errors import HsgonInputError
from hsgon_local.types.vocabulary import THOR_TO_COCO, natural_name

# Wrong answers the noisy LVLM picks from: common household workspaces.
DISTRACTOR_WORKSPACES = ("countertop", "dining table", "desk", "bed", "shelf", "floor", "sink", "dresser")


class GroundTruthMissingError(HsgonInputError, ValueError):
    """An oracle adapter was given an observation without the simulator's ground-truth channel (a camera frame)."""


def _ground_truth(observation: Observation, adapter: str) -> GroundTruth:
    if observation.ground_truth is None:
        raise GroundTruthMissingError(
            f"the oracle {adapter} reads the simulator's ground truth (Observation.ground_truth), and this observation "
            "has none (a camera frame carries none): use model perception (RobotAgent.from_profile(perception=\"models\"), "
            "`--perception models`, or a config file naming a model detector, lvlm and segmenter), or pass an "
            "observation from a simulated environment (env.observe()), which carries its ground truth"
        )
    return observation.ground_truth


class OracleSettingError(HsgonInputError, ValueError):
    """An oracle adapter built with a noise setting out of its range."""


def _box_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.any(mask, axis=1), np.any(mask, axis=0)
    y1, y2 = np.argmax(rows), len(rows) - np.argmax(rows[::-1])
    x1, x2 = np.argmax(cols), len(cols) - np.argmax(cols[::-1])
    return (int(x1), int(y1), int(x2), int(y2))


def _instances(ground_truth: GroundTruth, min_pixels: int) -> list[int]:
    """The index of every instance owning at least ``min_pixels`` pixels, in order (its mask: ``_mask``)."""
    pixels = ground_truth.instance_mask.reshape(-1)
    return np.flatnonzero(np.bincount(pixels[pixels >= 0]) >= min_pixels).tolist()


def _mask(ground_truth: GroundTruth, index: int) -> np.ndarray:
    return ground_truth.instance_mask == index


class OracleDetector:
    """Detections of the instances whose type is in the vocabulary (default: the COCO-80 mapped types)."""

    name = "oracle"

    def __init__(
        self,
        vocabulary: dict[str, str] | None = None,
        min_pixels: int = 30,
        miss_rate: float = 0.0,
        seed: int = 0,
        jitter: int = 0,
    ) -> None:
        if not 0.0 <= miss_rate <= 1.0:
            raise OracleSettingError(f"OracleDetector miss_rate must be in [0, 1], got {miss_rate}")
        if not 0 <= jitter <= 1000:
            raise OracleSettingError(f"OracleDetector jitter must be 0..1000 pixels, got {jitter}")
        self.vocabulary = dict(THOR_TO_COCO if vocabulary is None else vocabulary)
        self.min_pixels, self.miss_rate, self.jitter = min_pixels, miss_rate, jitter
        self._seed = seed
        self._rng = random.Random(seed)

    def reset(self, seed: int) -> None:
        self._rng = random.Random(f"oracle-detector:{self._seed}:{seed}")

    def detect(self, observation: Observation) -> list[Detection]:
        truth = _ground_truth(observation, "detector")
        detections = []
        for index in _instances(truth, self.min_pixels):
            label = self.vocabulary.get(truth.object_types[index])
            if label is None or (self.miss_rate and self._rng.random() < self.miss_rate):
                continue
            mask = _mask(truth, index)
            if self.jitter:
                # A jittered box, without the mask: what a box-only detector gives (its pixels bleed into the background).
                detections.append(Detection(label=label, box=self._jittered(_box_of(mask), mask.shape), score=1.0))
            else:
                detections.append(Detection(label=label, box=_box_of(mask), score=1.0, mask=mask))
        return detections

    def _jittered(self, box: tuple[int, int, int, int], shape: tuple[int, ...]) -> tuple[int, int, int, int]:
        height, width = shape[:2]
        x1, y1, x2, y2 = (v + self._rng.randint(-self.jitter, self.jitter) for v in box)
        x1, x2 = sorted((min(max(x1, 0), width - 1), min(max(x2, 1), width)))
        y1, y2 = sorted((min(max(y1, 0), height - 1), min(max(y2, 1), height)))
        return (x1, y1, max(x2, x1 + 1), max(y2, y1 + 1))


class OracleWorkspaceLVLM:
    """Answers with the natural name of the object's furniture-level parent receptacle."""

    name = "oracle"

    def __init__(self, wrong_rate: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= wrong_rate <= 1.0:
            raise OracleSettingError(f"OracleWorkspaceLVLM wrong_rate must be in [0, 1], got {wrong_rate}")
        self.wrong_rate = wrong_rate
        self._seed = seed
        self._rng = random.Random(seed)

    def reset(self, seed: int) -> None:
        self._rng = random.Random(f"oracle-lvlm:{self._seed}:{seed}")

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        truth = _ground_truth(observation, "LVLM")
        answers: dict[int, str] = {}
        for i, detection in enumerate(detections):
            index = self._instance_under(truth, detection)
            parent = truth.parent_types[index] if index is not None else None
            if parent is None:
                continue
            answer = natural_name(parent)
            if self.wrong_rate and self._rng.random() < self.wrong_rate:
                answer = self._rng.choice([w for w in DISTRACTOR_WORKSPACES if w != answer])
            answers[i] = answer
        return answers

    @staticmethod
    def _instance_under(truth: GroundTruth, detection: Detection) -> int | None:
        """The instance that owns most of the detection's mask (or box): how a box maps to an object."""
        if detection.mask is not None:
            values = truth.instance_mask[detection.mask]
        else:
            x1, y1, x2, y2 = detection.box
            values = truth.instance_mask[y1:y2, x1:x2].ravel()
        values = values[values >= 0]
        if len(values) == 0:
            return None
        return int(np.bincount(values).argmax())


class OracleSegmenter:
    """One segment per visible instance whose natural type name is one of the asked-for names."""

    name = "oracle"

    def __init__(self, min_pixels: int = 30) -> None:
        self.min_pixels = min_pixels

    def segment(self, observation: Observation, names: Sequence[str]) -> list[Segment]:
        truth = _ground_truth(observation, "segmenter")
        wanted = set(names)
        segments = []
        for index in _instances(truth, self.min_pixels):
            name = natural_name(truth.object_types[index])
            if name in wanted:
                mask = _mask(truth, index)
                segments.append(Segment(name=name, box=_box_of(mask), mask=mask))
        return segments
