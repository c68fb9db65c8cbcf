"""ONNX detectors on real pixels: CenterNet on the real AI2-THOR frames (and where its boxes land in 3-D
with depth rendered from each frame's recorded pose), NanoDet agreeing with CenterNet on a COCO photo,
a random-weights YOLOv8n export built offline by ultralytics, YOLO decoding on a hand-built output, and
what a hostile user can hand them."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED, skip_or_fail
from hsgon_local.adapters.onnx.detectors import (
    CenterNetDetector,
    DetectorInputError,
    DetectorModelError,
    NanoDetDetector,
    YoloOnnxDetector,
    decode_yolo_output,
    gfl_distances,
    letterbox,
    letterbox_geometry,
    nms_per_class,
)
from hsgon_local.adapters.ultralytics.random_model import offline_settings, random_onnx_export
from PIL import Image

from hsgon_local.types import CAMERA_HEIGHT, Detection, Intrinsics, Observation, Pose
from hsgon_local.types.errors import MissingDependencyError, UserError
from hsgon_local.types.geometry import backproject, box_iou, box_mask
from hsgon_local.types.interfaces import Detector
from hsgon_local.types.vocabulary import COCO80_CLASSES
from hsgon_local.world.render import Renderer


@pytest.fixture(scope="module")
def detectors_dir() -> Path:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        skip_or_fail("onnxruntime is not installed (extra onnx)")
    folder = Path(os.environ.get("HSGON_SHARED", SHARED)) / "models" / "detectors"
    if not (folder / "centernet_coco80.onnx").is_file() or not (folder / "nanodet_coco80.onnx").is_file():
        skip_or_fail(f"the real COCO-80 ONNX detectors are not in {folder}")
    return folder


@pytest.fixture(scope="module")
def centernet(detectors_dir: Path) -> CenterNetDetector:
    return CenterNetDetector(detectors_dir / "centernet_coco80.onnx", threads=1)


@pytest.fixture(scope="module")
def nanodet(detectors_dir: Path) -> NanoDetDetector:
    return NanoDetDetector(detectors_dir / "nanodet_coco80.onnx", threads=1)


def photo(path: Path) -> Observation:
    if not path.is_file():
        skip_or_fail(f"real image {path} is missing")
    rgb = np.asarray(Image.open(path).convert("RGB"))
    height, width = rgb.shape[:2]
    return Observation(rgb, np.zeros((height, width), np.float32), Pose(0.0, 0.0, 0.0), Intrinsics(width, height, 90.0))


def frames_index() -> list[dict]:
    index = SHARED / "ithor" / "frames" / "frames_index.json"
    if not index.is_file():
        skip_or_fail(f"real AI2-THOR frames index {index} is missing")
    return json.loads(index.read_text())


def frame_pose(entry: dict) -> Pose:
    camera = entry["camera_position"]
    yaw, horizon = entry["camera_yaw_deg"], entry["camera_pitch_horizon_deg"]
    return Pose(camera["x"], camera["y"] - CAMERA_HEIGHT, camera["z"], yaw, horizon)


def labels(detections: list[Detection]) -> set[str]:
    return {d.label for d in detections}


def assert_invariants(detections: list[Detection], width: int, height: int, threshold: float, iou: float) -> None:
    for d in detections:
        x1, y1, x2, y2 = d.box
        assert 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height, d
        assert d.score > threshold and d.label in COCO80_CLASSES
    assert [d.score for d in detections] == sorted((d.score for d in detections), reverse=True)
    # NMS ran on the float boxes before clipping to the frame: check the boxes clipping didn't change,
    # allowing for the outward rounding to whole pixels.
    inside = [d for d in detections if d.box[0] > 0 and d.box[1] > 0 and d.box[2] < width and d.box[3] < height]
    for i, a in enumerate(inside):
        for b in inside[i + 1 :]:
            if a.label == b.label:
                assert box_iou(a.box, b.box) <= iou + 0.02, (a, b)


# --------------------------------------------------------------------------------------------- real frames


def test_detectors_satisfy_the_protocol(centernet: CenterNetDetector, nanodet: NanoDetDetector) -> None:
    assert isinstance(centernet, Detector) and centernet.name == "centernet"
    assert isinstance(nanodet, Detector) and nanodet.name == "nanodet"
    assert centernet.labels == COCO80_CLASSES


def test_labels_file_is_the_coco80_table(detectors_dir: Path) -> None:
    names = (detectors_dir / "coco80_labels.txt").read_text().split("\n")
    assert tuple(n for n in names if n) == COCO80_CLASSES


def test_centernet_finds_the_furniture_of_the_real_ithor_frames(centernet: CenterNetDetector) -> None:
    expected = {"FloorPlan1": {"refrigerator"}, "FloorPlan2": {"sink", "bowl"}, "FloorPlan301": {"bed"}}
    for entry in frames_index():
        observation = photo(SHARED / "ithor" / "frames" / entry["file"])
        found = centernet.detect(observation)
        assert expected[entry["scene"]] <= labels(found), (entry["scene"], found)
        assert_invariants(found, 600, 600, centernet.score_threshold, centernet.nms_iou)


def footprint_distance(point: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """Horizontal distance from a point to a box's x-z footprint, 0 inside."""
    dx = max(low[0] - point[0], 0.0, point[0] - high[0])
    dz = max(low[2] - point[2], 0.0, point[2] - high[2])
    return float(np.hypot(dx, dz))


@pytest.mark.parametrize(
    ("scene_name", "label", "thor_type"), [("FloorPlan1", "refrigerator", "Fridge"), ("FloorPlan301", "bed", "Bed")]
)
def test_centernet_boxes_back_project_onto_the_real_objects(
    centernet: CenterNetDetector, ithor_scenes, scene_name: str, label: str, thor_type: str
) -> None:
    entry = next(e for e in frames_index() if e["scene"] == scene_name)
    observation = photo(SHARED / "ithor" / "frames" / entry["file"])
    box = max((d for d in centernet.detect(observation) if d.label == label), key=lambda d: d.score).box
    scene = ithor_scenes[scene_name]
    intrinsics = Intrinsics(entry["width"], entry["height"], entry["vertical_fov_deg"])
    pose = frame_pose(entry)
    depth = Renderer(scene, intrinsics).render(pose).depth
    # The central half of the box: the object, not the wall or floor at its corners.
    x1, y1, x2, y2 = box
    core = (x1 + (x2 - x1) // 4, y1 + (y2 - y1) // 4, x2 - (x2 - x1) // 4, y2 - (y2 - y1) // 4)
    points = backproject(depth, pose, intrinsics, box_mask(depth.shape, core))
    centre = np.median(points, axis=0)
    target = min(scene.objects_of_type(thor_type), key=lambda o: footprint_distance(centre, o.aabb_min, o.aabb_max))
    assert footprint_distance(centre, target.aabb_min, target.aabb_max) <= 0.5, (centre, target.aabb_min, target.aabb_max)


def test_nanodet_and_centernet_agree_on_the_dog_photo(centernet: CenterNetDetector, nanodet: NanoDetDetector) -> None:
    observation = photo(SHARED / "images" / "coco-samples" / "dog.jpg")
    ours, theirs = centernet.detect(observation), nanodet.detect(observation)
    for label in ("dog", "bicycle", "car"):
        a = max((d for d in ours if d.label == label), key=lambda d: d.score)
        b = max((d for d in theirs if d.label == label), key=lambda d: d.score)
        assert box_iou(a.box, b.box) >= 0.5, (label, a.box, b.box)
    assert_invariants(theirs, 768, 576, nanodet.score_threshold, nanodet.nms_iou)


def test_detection_is_deterministic(centernet: CenterNetDetector, nanodet: NanoDetDetector) -> None:
    observation = photo(SHARED / "images" / "coco-samples" / "dog.jpg")
    for detector in (centernet, nanodet):
        first, second = detector.detect(observation), detector.detect(observation)
        assert [(d.label, d.box, d.score) for d in first] == [(d.label, d.box, d.score) for d in second]


def test_threads_and_spinning_give_the_same_detections(detectors_dir: Path, centernet: CenterNetDetector) -> None:
    frames = [photo(SHARED / "images" / "coco-samples" / "dog.jpg"), *(photo(SHARED / "ithor" / "frames" / e["file"])
                                                                   for e in frames_index()[:2])]
    spinning = CenterNetDetector(detectors_dir / "centernet_coco80.onnx", threads=2, spin="run")
    for observation in frames:
        ours, reference = spinning.detect(observation), centernet.detect(observation)
        assert [(d.label, d.box) for d in ours] == [(d.label, d.box) for d in reference]
        assert np.allclose([d.score for d in ours], [d.score for d in reference], atol=1e-5)


def test_the_spin_option_is_checked_everywhere_and_left_out_of_the_digest_at_its_default(
    detectors_dir: Path, tmp_path: Path, capsys
) -> None:
    from hsgon_local.adapters.onnx.config import CenterNetConfig

    from hsgon_local.cli import main

    assert "spin" not in CenterNetConfig().to_dict() and CenterNetConfig(spin="run").to_dict()["spin"] == "run"
    with pytest.raises(DetectorModelError, match="spin must be one of off, run"):
        CenterNetDetector(detectors_dir / "centernet_coco80.onnx", spin="always")
    common = ["episode", "--scene", "FloorPlan1", "--target", "Kettle", "--perception", "models"]
    with pytest.raises(SystemExit) as exited:
        main([*common, "--perception-spin", "always"])
    assert exited.value.code == 2 and "--perception-spin" in capsys.readouterr().err
    config = tmp_path / "run.toml"
    config.write_text('backend = "local"\nperception = "models"\n[detector]\ntype = "centernet-onnx"\nspin = "always"\n')
    assert main(["episode", "--scene", "FloorPlan1", "--target", "Kettle", "--config", str(config)]) == 2
    assert "spin must be one of off, run" in capsys.readouterr().err


def test_a_higher_threshold_keeps_a_subset(detectors_dir: Path) -> None:
    observation = photo(SHARED / "images" / "coco-samples" / "dog.jpg")
    loose = CenterNetDetector(detectors_dir / "centernet_coco80.onnx", score_threshold=0.2).detect(observation)
    strict = CenterNetDetector(detectors_dir / "centernet_coco80.onnx", score_threshold=0.5).detect(observation)
    assert strict and all(d.score > 0.5 for d in strict)
    assert {(d.label, d.box) for d in strict} <= {(d.label, d.box) for d in loose}


# --------------------------------------------------------------------------------------------- decoding


def test_gfl_distances_are_the_expected_bin_times_the_stride() -> None:
    logits = np.full((1, 4, 8), -50.0)
    for side, bin_index in enumerate((0, 2, 5, 7)):
        logits[0, side, bin_index] = 50.0
    assert gfl_distances(logits.reshape(1, 32), 16.0) == pytest.approx(np.array([[0.0, 32.0, 80.0, 112.0]]))
    uniform = gfl_distances(np.zeros((1, 4 * 11)), 8.0)  # the mean of bins 0..10 is 5
    assert uniform == pytest.approx(np.full((1, 4), 40.0))


def test_per_class_nms_keeps_overlaps_of_different_classes() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [50, 50, 60, 60]], dtype=float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    classes = np.array([0, 0, 1, 0])
    assert nms_per_class(boxes, scores, classes, 0.5).tolist() == [0, 2, 3]


def test_letterbox_matches_ultralytics_geometry() -> None:
    assert letterbox_geometry((600, 400), (320, 320)) == pytest.approx((320 / 600, 320, 213, 0, 53))
    image, scale, left, top = letterbox(np.zeros((400, 600, 3), np.uint8), (320, 320))
    assert image.shape == (320, 320, 3) and (left, top) == (0, 53)
    assert (image[:53] == 114).all() and (image[53 + 213 :] == 114).all() and (image[60:260] == 0).all()


def test_yolo_output_decodes_back_to_frame_pixels() -> None:
    """A hand-built (1, 4 + 3, N) output for a 600x400 frame letterboxed into 320x320."""
    scale, _, _, left, top = letterbox_geometry((600, 400), (320, 320))
    frame_boxes = np.array([[100.0, 50.0, 300.0, 250.0], [400.0, 100.0, 580.0, 390.0]])
    input_boxes = frame_boxes * scale + np.array([left, top, left, top])
    centres, sizes = (input_boxes[:, :2] + input_boxes[:, 2:]) / 2, input_boxes[:, 2:] - input_boxes[:, :2]
    output = np.zeros((1, 7, 3), np.float32)
    output[0, 0:2, :2], output[0, 2:4, :2] = centres.T, sizes.T
    output[0, 4 + 2, 0], output[0, 4 + 0, 1] = 0.9, 0.6  # box 0 is class 2, box 1 class 0
    output[0, 4 + 1, 2] = 0.1  # a third, weak candidate
    boxes, scores, classes = decode_yolo_output(output, scale, left, top)
    assert boxes[:2] == pytest.approx(frame_boxes, abs=1e-3)
    assert scores.tolist() == pytest.approx([0.9, 0.6, 0.1]) and classes.tolist() == [2, 0, 1]


# --------------------------------------------------------------------------------------------- YOLO export


@pytest.fixture(scope="module")
def yolo_export(tmp_path_factory) -> Path:
    """yolov8n.yaml with random weights (seeded), exported to ONNX at 320 px, offline."""
    try:
        import torch  # noqa: F401
        import ultralytics  # noqa: F401
    except ImportError:
        skip_or_fail("ultralytics and torch (torch==2.14.1 torchvision==0.29.1) are needed to build a YOLO export")
    folder = tmp_path_factory.mktemp("yolo")
    saved = dict(os.environ)
    try:
        offline_settings(folder)
        exported = random_onnx_export(folder, 320)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return exported


def test_yolo_export_loads_with_names_from_its_metadata(yolo_export: Path) -> None:
    detector = YoloOnnxDetector(yolo_export, threads=1)
    assert isinstance(detector, Detector) and detector.name == "yolo"
    assert detector.labels == COCO80_CLASSES  # ultralytics' COCO names are the same words
    assert (detector.input_width, detector.input_height) == (320, 320)


def test_yolo_random_weights_give_well_formed_detections(yolo_export: Path) -> None:
    # Random weights score every class near sigmoid(-10): threshold 0 keeps them all, so NMS has work to do.
    detector = YoloOnnxDetector(yolo_export, score_threshold=0.0, nms_iou=0.45, max_detections=50, threads=1)
    observation = photo(SHARED / "images" / "coco-samples" / "dog.jpg")
    found = detector.detect(observation)
    assert 0 < len(found) <= 50
    assert_invariants(found, 768, 576, 0.0, 0.45)
    again = detector.detect(observation)
    assert [(d.label, d.box, d.score) for d in found] == [(d.label, d.box, d.score) for d in again]


def test_yolo_agrees_with_the_ultralytics_predictor_on_the_same_export(yolo_export: Path, monkeypatch) -> None:
    """Ultralytics' own ONNX predictor (its letterbox, decoding, NMS and scaling back) on the same frames."""
    for variable in ("YOLO_OFFLINE", "HF_HUB_OFFLINE"):
        monkeypatch.setenv(variable, "1")
    monkeypatch.setenv("YOLO_AUTOINSTALL", "0")
    from ultralytics import YOLO

    ours = YoloOnnxDetector(yolo_export, score_threshold=0.0001, nms_iou=0.45, max_detections=50, threads=1)
    theirs = YOLO(str(yolo_export), task="detect")
    for name in ("dog.jpg", "person.jpg"):
        observation = photo(SHARED / "images" / "coco-samples" / name)
        found = sorted((d.label, d.box, round(d.score, 6)) for d in ours.detect(observation))
        bgr = observation.rgb[..., ::-1].copy()  # ultralytics takes numpy frames as OpenCV does, BGR
        boxes = theirs.predict(bgr, imgsz=320, conf=0.0001, iou=0.45, max_det=50, verbose=False)[0].boxes
        expected = sorted(
            (COCO80_CLASSES[int(c)], tuple(float(v) for v in box), round(float(score), 6))
            for box, c, score in zip(boxes.xyxy.numpy(), boxes.cls.numpy(), boxes.conf.numpy(), strict=True)
        )
        assert len(found) == len(expected) > 0
        for (label, box, score), (their_label, their_box, their_score) in zip(found, expected, strict=True):
            # x2/y2 here are whole pixels rounded outward (exclusive); theirs are floats
            assert label == their_label and score == pytest.approx(their_score, abs=1e-6)
            assert np.abs(np.asarray(box) - np.asarray(their_box)).max() <= 1.0, (box, their_box)


def test_yolo_labels_can_be_overridden_but_must_fit_the_output(yolo_export: Path) -> None:
    with pytest.raises(DetectorModelError, match="expected one \\[1, 7, N\\]"):
        YoloOnnxDetector(yolo_export, labels=["a", "b", "c"])


# --------------------------------------------------------------------------------------------- bad input


def test_a_missing_model_file_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "centernet.onnx"
    for build in (CenterNetDetector, NanoDetDetector, YoloOnnxDetector):
        with pytest.raises(UserError, match=str(missing)):
            build(missing)


def test_a_folder_instead_of_a_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(DetectorModelError, match=f"{tmp_path} is a folder"):
        NanoDetDetector(tmp_path)


def test_a_file_that_is_not_onnx_is_named(tmp_path: Path, detectors_dir: Path) -> None:
    junk = tmp_path / "model.onnx"
    junk.write_bytes(b"<html>404 not found</html>" * 10)
    for build in (CenterNetDetector, NanoDetDetector, YoloOnnxDetector):
        with pytest.raises(DetectorModelError, match="not a loadable ONNX model"):
            build(junk)


def test_the_wrong_onnx_model_is_refused(detectors_dir: Path) -> None:
    with pytest.raises(DetectorModelError, match="not the CenterNet model"):
        CenterNetDetector(detectors_dir / "nanodet_coco80.onnx")
    with pytest.raises(DetectorModelError, match="not the NanoDet model"):
        NanoDetDetector(detectors_dir / "centernet_coco80.onnx")
    with pytest.raises(DetectorModelError, match="not a YOLO model|not an Ultralytics export"):
        YoloOnnxDetector(detectors_dir / "nanodet_coco80.onnx")


@pytest.mark.parametrize(
    "rgb",
    [
        np.zeros((64, 64), np.uint8),
        np.zeros((64, 64, 4), np.uint8),
        np.zeros((64, 64, 3), np.float32),
        np.zeros((1, 64, 3), np.uint8),
    ],
    ids=["grey", "rgba", "float", "one-row"],
)
def test_a_frame_that_is_not_rgb_uint8_is_refused(centernet: CenterNetDetector, nanodet: NanoDetDetector, rgb) -> None:
    observation = Observation(rgb, np.zeros(rgb.shape[:2], np.float32), Pose(0, 0, 0), Intrinsics(64, 64, 90))
    for detector in (centernet, nanodet):
        with pytest.raises(DetectorInputError, match=r"\(H, W, 3\) uint8"):
            detector.detect(observation)


@pytest.mark.parametrize("options", [{"score_threshold": 1.5}, {"nms_iou": 0.0}, {"max_detections": 0}, {"threads": 0}])
def test_bad_options_are_refused(detectors_dir: Path, options: dict) -> None:
    with pytest.raises(DetectorModelError, match=next(iter(options))):
        CenterNetDetector(detectors_dir / "centernet_coco80.onnx", **options)


def test_without_onnxruntime_the_error_names_the_extra(detectors_dir: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(MissingDependencyError, match=r"hsgon-local\[onnx\]"):
        CenterNetDetector(detectors_dir / "centernet_coco80.onnx")


def test_without_a_path_the_registry_finds_the_shared_weights(detectors_dir: Path) -> None:
    assert CenterNetDetector().model_path.resolve() == (detectors_dir / "centernet_coco80.onnx").resolve()
    assert NanoDetDetector().model_path.resolve() == (detectors_dir / "nanodet_coco80.onnx").resolve()


def test_weights_nowhere_is_one_line_saying_how_to_get_them(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("HSGON_SHARED", str(tmp_path))
    monkeypatch.delenv("HSGON_MODELS_DIR", raising=False)
    with pytest.raises(DetectorModelError, match="centernet_coco80.onnx .*not found.*human-models") as caught:
        CenterNetDetector()
    assert "\n" not in str(caught.value)
    with pytest.raises(DetectorModelError, match="needs a model path"):
        YoloOnnxDetector(None)  # type: ignore[arg-type]
