"""The ``ultralytics`` detector on .pt checkpoints built here with random weights (Ultralytics builds
yolov8n / yolov8n-seg / yolov8n-cls from their yaml offline and saves them with ``YOLO.save``): the
protocol, well-formed deterministic detections on a real photo, masks at the frame's size for a
segmentation checkpoint, the run configuration, and every file a hostile user could hand it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED, skip_or_fail
from hsgon_local.adapters.ultralytics.random_model import offline_settings, random_checkpoint
from PIL import Image

from hsgon_local.config.adapter_registry import BuildContext
from hsgon_local.config.run_config import ConfigError
from hsgon_local.types import Intrinsics, Observation, Pose
from hsgon_local.types.interfaces import Detector
from hsgon_local.types.vocabulary import COCO80_CLASSES


@pytest.fixture(scope="module")
def offline_ultralytics(tmp_path_factory):
    """Ultralytics with its settings in a temporary folder, a local font (no font download), offline."""
    try:
        import torch  # noqa: F401
        import ultralytics  # noqa: F401
    except ImportError:
        skip_or_fail("ultralytics and torch (torch==2.14.1 torchvision==0.29.1) are needed for the ultralytics detector")
    folder = tmp_path_factory.mktemp("ultralytics")
    saved = dict(os.environ)
    offline_settings(folder)
    yield folder
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture(scope="module")
def checkpoint(offline_ultralytics: Path) -> Path:
    return random_checkpoint(offline_ultralytics, "yolov8n.yaml")


@pytest.fixture(scope="module")
def detector(checkpoint: Path):
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector

    # random weights score every class near 0.0002: a threshold below it keeps boxes for NMS to sort out
    return UltralyticsDetector(checkpoint, score_threshold=0.0001, max_detections=40, input_size=320)


def photo() -> Observation:
    path = SHARED / "images" / "coco-samples" / "dog.jpg"
    if not path.is_file():
        skip_or_fail(f"real image {path} is missing")
    rgb = np.asarray(Image.open(path).convert("RGB"))
    height, width = rgb.shape[:2]
    return Observation(rgb, np.zeros((height, width), np.float32), Pose(0.0, 0.0, 0.0), Intrinsics(width, height, 90.0))


def test_is_a_detector_with_the_checkpoint_names(detector) -> None:
    assert isinstance(detector, Detector) and detector.name == "ultralytics"
    assert detector.labels == COCO80_CLASSES  # Ultralytics' COCO names are the same words
    assert detector.path.is_absolute()


def test_pillow_is_left_as_it_was(detector, tmp_path: Path) -> None:
    """Ultralytics' import-time Image.open patch (pip-install pi-heif on an unknown file) is undone."""
    from PIL import UnidentifiedImageError

    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(UnidentifiedImageError):
        Image.open(tmp_path / "text.png")


def test_random_weights_give_well_formed_deterministic_detections(detector) -> None:
    observation = photo()
    height, width = observation.rgb.shape[:2]
    found = detector.detect(observation)
    assert 0 < len(found) <= 40
    for d in found:
        x1, y1, x2, y2 = d.box
        assert all(isinstance(v, int) for v in d.box)
        assert 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height
        assert d.label in COCO80_CLASSES and 0.0001 <= d.score <= 1.0 and d.mask is None
    again = detector.detect(observation)
    assert [(d.label, d.box, d.score) for d in found] == [(d.label, d.box, d.score) for d in again]
    # what Ultralytics' own predictor gives, boxes rounded outward to whole pixels
    theirs = detector.model.predict(np.ascontiguousarray(observation.rgb[..., ::-1]), imgsz=320, conf=0.0001, iou=0.45,
                                    max_det=40, device="cpu", verbose=False)[0].boxes
    assert len(theirs) == len(found)
    assert np.abs(theirs.xyxy.numpy() - np.asarray([d.box for d in found])).max() <= 1.0


def test_a_higher_threshold_keeps_none_of_the_random_scores(checkpoint: Path) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector

    assert UltralyticsDetector(checkpoint, score_threshold=0.5, input_size=320).detect(photo()) == []


def test_a_segmentation_checkpoint_gives_masks_at_the_frame_size(offline_ultralytics: Path) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector

    segmenter = UltralyticsDetector(random_checkpoint(offline_ultralytics, "yolov8n-seg.yaml"), score_threshold=0.0001,
                                    max_detections=10, input_size=320)
    observation = photo()
    found = segmenter.detect(observation)
    assert found and any(d.mask is not None for d in found)
    for d in found:
        if d.mask is not None:
            assert d.mask.shape == observation.rgb.shape[:2] and d.mask.dtype == bool


def test_the_run_configuration_builds_it(checkpoint: Path) -> None:
    from hsgon_local.adapters.ultralytics.config import UltralyticsConfig

    from hsgon_local.config.run_config import adapter_types

    assert "ultralytics" in adapter_types("detector")
    built = UltralyticsConfig(model=str(checkpoint), input_size=320).build(BuildContext())
    assert built.name == "ultralytics" and built.input_size == 320
    with pytest.raises(ConfigError, match="--detector-model"):
        UltralyticsConfig().build(BuildContext())


# ---------------------------------------------------------------- files a hostile user could hand it


class Marker:
    """Unpickling this calls Path.touch: code a .pt pickle could run."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def test_a_pickle_that_runs_code_is_refused_and_never_run(offline_ultralytics: Path, tmp_path: Path) -> None:
    import torch
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector, UltralyticsModelError

    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"model": Marker(marker)}, path)
    with pytest.raises(UltralyticsModelError, match="allow-list"):
        UltralyticsDetector(path)
    assert not marker.exists()


def bad_files(folder: Path, checkpoint: Path) -> dict[str, Path]:
    import torch

    files = {"empty": folder / "empty.pt", "random bytes": folder / "noise.pt", "truncated": folder / "cut.pt",
             "state_dict": folder / "weights.pt", "onnx": folder / "model.onnx", "folder": folder / "dir.pt"}
    files["empty"].write_bytes(b"")
    files["random bytes"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["truncated"].write_bytes(checkpoint.read_bytes()[:100_000])
    torch.save({"conv.weight": torch.zeros(2, 2)}, files["state_dict"])
    files["onnx"].write_bytes(b"onnx")
    files["folder"].mkdir()
    return files


@pytest.mark.parametrize(("case", "named"), [("empty", "empty"), ("random bytes", "not an Ultralytics checkpoint"),
                                             ("truncated", "not an Ultralytics checkpoint"),
                                             ("state_dict", "no Ultralytics model"), ("onnx", "yolo-onnx"),
                                             ("folder", "not a file")])
def test_bad_checkpoint_files_are_refused_naming_the_file(checkpoint: Path, tmp_path: Path, case: str, named: str) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector, UltralyticsModelError

    from hsgon_local.types.errors import UserError

    path = bad_files(tmp_path, checkpoint)[case]
    with pytest.raises(UltralyticsModelError, match=named) as refused:
        UltralyticsDetector(path)
    assert isinstance(refused.value, UserError) and str(path.name) in str(refused.value)


def test_a_bare_name_is_refused_not_downloaded(offline_ultralytics: Path, tmp_path: Path, monkeypatch) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector, UltralyticsModelError

    monkeypatch.chdir(tmp_path)
    for name in ("yolov8n.pt", "yolo11n.pt", "", "   "):
        with pytest.raises(UltralyticsModelError, match="detector-model"):
            UltralyticsDetector(name)
    assert list(tmp_path.iterdir()) == []  # nothing fetched


def test_a_classifier_checkpoint_is_refused(offline_ultralytics: Path) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector, UltralyticsModelError

    with pytest.raises(UltralyticsModelError, match="'classify' model"):
        UltralyticsDetector(random_checkpoint(offline_ultralytics, "yolov8n-cls.yaml"))


def test_bad_options_and_frames_are_refused(detector, checkpoint: Path) -> None:
    from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector, UltralyticsModelError

    for options in ({"score_threshold": 1.0}, {"nms_iou": 0.0}, {"max_detections": 0}, {"input_size": 100},
                    {"input_size": 100_000}):
        with pytest.raises(UltralyticsModelError):
            UltralyticsDetector(checkpoint, **options)
    grey = Observation(np.zeros((32, 32), np.uint8), np.zeros((32, 32), np.float32), Pose(0.0, 0.0, 0.0),
                       Intrinsics(32, 32, 90.0))
    with pytest.raises(UltralyticsModelError, match="rgb"):
        detector.detect(grey)

