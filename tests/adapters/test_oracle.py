"""Oracle perception: COCO-only detections from instance masks, furniture-level workspace names,
segments of the asked-for types, seeded noise, and no simulator id anywhere in what they return."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hsgon_local.adapters.oracle.perception import (
    DISTRACTOR_WORKSPACES,
    OracleDetector,
    OracleSegmenter,
    OracleWorkspaceLVLM,
)

from hsgon_local.types import Detection, GroundTruth, Intrinsics, Observation, Pose
from hsgon_local.types.errors import HsgonInputError
from hsgon_local.types.interfaces import Detector, Segmenter, WorkspaceLVLM
from hsgon_local.types.vocabulary import THOR_TO_COCO, natural_name

IDS = [
    "Mug|+01.00|+00.90|-00.50",
    "CounterTop|+00.50|+00.95|-00.25",
    "Pillow|-01.20|+00.60|+02.00",
    "DiningTable|-02.00|+00.00|+01.00",
    "Apple|-01.90|+00.80|+01.10",
    "Fork|+00.10|+00.90|+00.10",
    "Bread|+00.30|+00.95|-00.20",
]
TYPES = [i.split("|")[0] for i in IDS]
PARENTS = ["CounterTop", None, "Bed", None, "DiningTable", "CounterTop", "CounterTop"]


def synthetic_truth() -> GroundTruth:
    mask = np.full((40, 60), -1, dtype=np.int32)
    mask[20:40, 0:60] = 1  # countertop: bottom half
    mask[10:20, 5:15] = 0  # mug: 100 px, box (5, 10, 15, 20)
    mask[0:8, 40:55] = 2  # pillow: not a COCO class
    mask[0:10, 20:30] = 3  # dining table: 100 px
    mask[12:15, 30:40] = 4  # apple: 30 px exactly
    mask[12:14, 45:59] = 5  # fork: 28 px, below the default min_pixels
    mask[22:26, 20:23] = 6  # bread on the counter: 12 px
    return GroundTruth(mask, list(IDS), list(TYPES), list(PARENTS))


def observation(truth: GroundTruth | None) -> Observation:
    return Observation(np.zeros((40, 60, 3), np.uint8), np.ones((40, 60), np.float32), Pose(0, 0.9, 0),
                       Intrinsics(60, 40, 90.0), truth)


def fields_of(item) -> list[str]:
    return [str(v) for v in dataclasses.asdict(item).values() if not isinstance(v, np.ndarray)]


# ---------------------------------------------------------------- protocols


def test_oracles_satisfy_the_protocols():
    assert isinstance(OracleDetector(), Detector)
    assert isinstance(OracleWorkspaceLVLM(), WorkspaceLVLM)
    assert isinstance(OracleSegmenter(), Segmenter)


# ---------------------------------------------------------------- detector


def test_detector_returns_only_coco_types_with_coco_labels_and_mask_boxes():
    detections = OracleDetector().detect(observation(synthetic_truth()))
    assert [(d.label, d.box) for d in detections] == [
        ("cup", (5, 10, 15, 20)),  # Mug -> cup
        ("dining table", (20, 0, 30, 10)),
        ("apple", (30, 12, 40, 15)),
    ]
    truth = synthetic_truth()
    for detection, index in zip(detections, (0, 3, 4), strict=True):
        assert detection.mask is not None and detection.mask.dtype == bool
        np.testing.assert_array_equal(detection.mask, truth.instance_mask == index)
        rows, cols = np.nonzero(detection.mask)
        assert detection.box == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)  # x2, y2 exclusive
        assert detection.score == 1.0


def test_detector_min_pixels():
    obs = observation(synthetic_truth())
    assert "fork" not in [d.label for d in OracleDetector(min_pixels=30).detect(obs)]  # 28 px
    assert "apple" in [d.label for d in OracleDetector(min_pixels=30).detect(obs)]  # exactly 30 px
    assert "apple" not in [d.label for d in OracleDetector(min_pixels=31).detect(obs)]
    assert [d.label for d in OracleDetector(min_pixels=1).detect(obs)] == ["cup", "dining table", "apple", "fork"]


def test_detector_custom_vocabulary():
    detections = OracleDetector(vocabulary={"Pillow": "pillow", "Mug": "mug"}).detect(observation(synthetic_truth()))
    assert [d.label for d in detections] == ["mug", "pillow"]


def test_detector_miss_rate_is_seeded():
    obs = observation(synthetic_truth())

    def labels(detector: OracleDetector) -> list[list[str]]:
        return [[d.label for d in detector.detect(obs)] for _ in range(20)]

    a = labels(OracleDetector(min_pixels=1, miss_rate=0.5, seed=3))
    b = labels(OracleDetector(min_pixels=1, miss_rate=0.5, seed=3))
    assert a == b
    assert a != labels(OracleDetector(min_pixels=1, miss_rate=0.5, seed=4))
    counts = [len(frame) for frame in a]
    assert 0 < sum(counts) < 4 * 20  # some missed, some kept
    assert labels(OracleDetector(min_pixels=1, miss_rate=1.0)) == [[]] * 20
    assert labels(OracleDetector(min_pixels=1, miss_rate=0.0, seed=9)) == [["cup", "dining table", "apple", "fork"]] * 20


@pytest.mark.parametrize("rate", [-0.1, 1.5])
def test_bad_rates_are_rejected(rate):
    with pytest.raises(ValueError):
        OracleDetector(miss_rate=rate)
    with pytest.raises(ValueError):
        OracleWorkspaceLVLM(wrong_rate=rate)


# ---------------------------------------------------------------- LVLM


def test_lvlm_answers_the_furniture_parent_natural_name():
    obs = observation(synthetic_truth())
    detections = OracleDetector(min_pixels=1).detect(obs)
    answers = OracleWorkspaceLVLM().infer(obs, detections)
    # cup on the countertop, dining table (no parent: no answer), apple on the dining table, fork on the countertop
    assert answers == {0: "countertop", 2: "dining table", 3: "countertop"}


def test_lvlm_uses_the_box_without_a_mask():
    obs = observation(synthetic_truth())
    # the instance owning most of the box decides: here the counter (18 of 30 px), which has no parent
    assert OracleWorkspaceLVLM().infer(obs, [Detection("bread", (19, 21, 24, 27))]) == {}
    assert OracleWorkspaceLVLM().infer(obs, [Detection("bread", (20, 22, 23, 26))]) == {0: "countertop"}
    assert OracleWorkspaceLVLM().infer(obs, [Detection("cup", (5, 10, 15, 20))]) == {0: "countertop"}
    assert OracleWorkspaceLVLM().infer(obs, [Detection("ghost", (0, 0, 3, 3))]) == {}  # nothing under it


def test_lvlm_wrong_rate_is_seeded():
    obs = observation(synthetic_truth())
    detections = OracleDetector(min_pixels=1).detect(obs)
    truth = OracleWorkspaceLVLM().infer(obs, detections)

    def answers(lvlm: OracleWorkspaceLVLM) -> list[dict[int, str]]:
        return [lvlm.infer(obs, detections) for _ in range(20)]

    a = answers(OracleWorkspaceLVLM(wrong_rate=0.5, seed=1))
    assert a == answers(OracleWorkspaceLVLM(wrong_rate=0.5, seed=1))
    assert a != answers(OracleWorkspaceLVLM(wrong_rate=0.5, seed=2))
    assert any(x != truth for x in a) and any(x == truth for x in a)
    for wrong in answers(OracleWorkspaceLVLM(wrong_rate=1.0, seed=5)):
        assert wrong.keys() == truth.keys()
        for i, answer in wrong.items():
            assert answer != truth[i] and answer in DISTRACTOR_WORKSPACES


# ---------------------------------------------------------------- segmenter


def test_segmenter_returns_masks_of_the_named_types_only():
    obs = observation(synthetic_truth())
    truth = synthetic_truth()
    segments = OracleSegmenter().segment(obs, ["countertop", "dining table"])
    assert [(s.name, s.box) for s in segments] == [("countertop", (0, 20, 60, 40)), ("dining table", (20, 0, 30, 10))]
    np.testing.assert_array_equal(segments[0].mask, truth.instance_mask == 1)
    assert segments[0].mask.sum() == 20 * 60 - 12  # the bread sits on it
    assert OracleSegmenter().segment(obs, ["bed"]) == []
    assert OracleSegmenter().segment(obs, []) == []
    assert [s.name for s in OracleSegmenter(min_pixels=200).segment(obs, ["countertop", "dining table"])] == ["countertop"]


# ---------------------------------------------------------------- missing truth, simulator ids


def test_missing_ground_truth_is_a_clear_error():
    obs = observation(None)
    for call in (
        lambda: OracleDetector().detect(obs),
        lambda: OracleWorkspaceLVLM().infer(obs, [Detection("cup", (0, 0, 2, 2))]),
        lambda: OracleSegmenter().segment(obs, ["countertop"]),
    ):
        with pytest.raises(HsgonInputError, match=r"reads the simulator's ground truth .* use model perception") as info:
            call()
        assert isinstance(info.value, ValueError)  # what it raised before: callers catching that still catch it


def test_no_simulator_id_in_synthetic_outputs():
    obs = observation(synthetic_truth())
    detections = OracleDetector(min_pixels=1).detect(obs)
    segments = OracleSegmenter(min_pixels=1).segment(obs, ["countertop", "dining table", "bread", "cup"])
    answers = OracleWorkspaceLVLM().infer(obs, detections)
    text = " ".join([*(f for d in detections for f in fields_of(d)), *(f for s in segments for f in fields_of(s)),
                     *answers.values()])
    for simulator_id in IDS:
        assert simulator_id not in text
    assert "|" not in text


def test_real_frame(ithor_scenes):
    """On a rendered FloorPlan1 frame: labels are COCO names of the instance types, parents are
    furniture-level, segments are the named instances, and no simulator id comes out."""
    from hsgon_local.envs.offline import OfflineEnvironment

    scene = ithor_scenes["FloorPlan1"]
    env = OfflineEnvironment(ithor_scenes)
    start = scene.agent_start
    checked = 0
    for yaw in (0.0, 90.0, 180.0, 270.0):
        obs = env.reset("FloorPlan1", Pose(start.x, start.y, start.z, yaw, 30.0))
        truth = obs.ground_truth
        detections = OracleDetector().detect(obs)
        answers = OracleWorkspaceLVLM().infer(obs, detections)
        segments = OracleSegmenter().segment(obs, sorted(set(answers.values())))
        for i, detection in enumerate(detections):
            index = int(np.bincount(truth.instance_mask[detection.mask]).argmax())
            obj = scene.objects[index]
            assert detection.label == THOR_TO_COCO[obj.type]
            assert detection.mask.sum() >= 30
            parent = scene.furniture_parent(obj)
            assert answers.get(i) == (natural_name(parent.type) if parent is not None else None)
            checked += 1
        for segment in segments:
            index = int(np.bincount(truth.instance_mask[segment.mask]).argmax())
            assert natural_name(scene.objects[index].type) == segment.name
            assert np.all(truth.instance_mask[segment.mask] == index)
        text = " ".join([*(f for d in detections for f in fields_of(d)), *(f for s in segments for f in fields_of(s)),
                         *answers.values()])
        assert not any(obj.id in text for obj in scene.objects)
    assert checked >= 5
