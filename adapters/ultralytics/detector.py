"""An Ultralytics YOLO ``.pt`` checkpoint the user has, as a ``Detector`` (``name = "ultralytics"``), on PyTorch.

For users who trained or downloaded YOLOv8 / YOLO11 weights and have no ONNX export
(``adapters/onnx/detectors.py`` runs those). ``UltralyticsDetector(model_path)`` loads the file with
``ultralytics.YOLO(path)`` and runs its own predictor on the CPU (its letterbox, NMS and scaling
back to the frame): boxes in frame pixels, rounded outward to whole pixels (x2/y2 exclusive),
labels from the checkpoint's ``names``. A segmentation checkpoint (task ``segment``) also gives
each detection its mask at the frame's size (``retina_masks``).

What it refuses to do:

- download anything. Only an existing local ``.pt`` file is accepted, and it is passed to
  Ultralytics as an absolute path: a bare name (``yolov8n.pt``) that is not a file here is
  refused, because Ultralytics would fetch it. ``YOLO_OFFLINE=1`` and ``YOLO_AUTOINSTALL=0`` are
  set before Ultralytics is imported (no settings sync, no pip installs of missing modules).
- run a pickle it can't vet. A ``.pt`` file is a pickle, and unpickling runs what it names; the
  file is first read with ``torch.load(weights_only=True)`` against Ultralytics' allow-list of
  model classes (``torch_safe_load(safe_only=True)``) and refused (``UltralyticsModelError``, a
  ``UserError`` naming the file) when it references anything else, or is empty, truncated or not a
  checkpoint; then Ultralytics loads those same bytes.
- serve tasks other than ``detect`` and ``segment`` (classify, pose, obb: no boxes a workspace
  namer can use).

It leaves Pillow as it was: importing Ultralytics replaces ``PIL.Image.open`` process-wide (a HEIF
plugin pip-installed on the first file Pillow can't identify); the detector puts Pillow's own back.

torch, torchvision and ultralytics are imported only when a detector is built (extra ``torch``);
``threads`` sets torch's CPU threads for the process (torch has one pool).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.types import Detection, Observation
from hsgon_local.types.errors import UserError, missing_extra

TASKS = ("detect", "segment")


class UltralyticsModelError(UserError, ValueError):
    """The Ultralytics checkpoint is missing, not a local .pt file, not loadable, or not a detector."""


def _import_ultralytics() -> Any:
    # before the first import: Ultralytics reads these once, at import time
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "0"
    try:
        import torch  # noqa: F401
        import ultralytics
    except ImportError:
        raise missing_extra("ultralytics (with torch and torchvision)", "torch", "the ultralytics detector") from None
    # Importing Ultralytics replaces PIL.Image.open, process-wide, with a wrapper that answers a file Pillow can't
    # identify by pip-installing pi-heif (refused offline: ModuleNotFoundError instead of UnidentifiedImageError);
    # frames reach this detector as arrays, so Pillow's own open goes back for the rest of the process.
    _restore_pillow_open()
    return ultralytics


def _restore_pillow_open() -> None:
    from PIL import Image

    try:
        from ultralytics.utils import patches
    except ImportError:
        return
    original = getattr(patches, "_image_open", None)  # the Image.open Ultralytics saved before patching it
    if original is not None and getattr(Image.open, "__module__", "") == patches.__name__:
        Image.open = original


def checkpoint_path(model_path: str | Path) -> Path:
    """The absolute path of an existing local .pt file; never a name Ultralytics would download."""
    text = str(model_path).strip()
    if not text:
        raise UltralyticsModelError("the ultralytics detector needs --detector-model PATH.pt (a local checkpoint)")
    path = Path(text).expanduser()
    if path.suffix.lower() != ".pt":
        raise UltralyticsModelError(f"--detector-model {path}: the ultralytics detector takes a .pt checkpoint "
                                    "(an .onnx export runs with --detector yolo-onnx)")
    if not path.is_file():
        raise UltralyticsModelError(f"--detector-model {path} is not a file here; give the path of a local .pt "
                                    "(a bare name is never downloaded)")
    if path.stat().st_size == 0:
        raise UltralyticsModelError(f"--detector-model {path} is empty")
    return path.resolve()


class UltralyticsDetector:
    """Detector: an Ultralytics YOLO checkpoint run by its own predictor on the CPU."""

    name = "ultralytics"

    def __init__(
        self,
        model_path: str | Path,
        score_threshold: float = 0.25,
        nms_iou: float = 0.45,
        max_detections: int = 300,
        input_size: int = 640,
        threads: int = 1,
    ) -> None:
        if not 0.0 <= score_threshold < 1.0 or not 0.0 < nms_iou <= 1.0 or max_detections < 1:
            raise UltralyticsModelError("ultralytics detector: score_threshold in [0, 1), nms_iou in (0, 1], "
                                        "max_detections >= 1")
        if not 32 <= input_size <= 4096 or input_size % 32:
            raise UltralyticsModelError(f"ultralytics detector: input_size must be a multiple of 32 in 32..4096, "
                                        f"got {input_size}")
        self.path = checkpoint_path(model_path)
        ultralytics = _import_ultralytics()
        import torch

        torch.set_num_threads(threads)
        self._vet(self.path)
        try:
            self.model = ultralytics.YOLO(str(self.path))
        except (TypeError, ValueError, RuntimeError, KeyError, AttributeError) as exc:
            raise UltralyticsModelError(f"--detector-model {self.path} is not a loadable Ultralytics checkpoint: "
                                        f"{_first_line(exc)}") from None
        if self.model.task not in TASKS:
            raise UltralyticsModelError(f"--detector-model {self.path} is a {self.model.task!r} model; the ultralytics "
                                        f"detector takes {' or '.join(TASKS)} checkpoints")
        self.labels = tuple(str(self.model.names[i]) for i in sorted(self.model.names))
        self.score_threshold, self.nms_iou = score_threshold, nms_iou
        self.max_detections, self.input_size = max_detections, input_size

    @staticmethod
    def _vet(path: Path) -> None:
        """Read the pickle with weights_only against Ultralytics' allow-list before anything unpickles it fully."""
        from ultralytics.nn.tasks import torch_safe_load

        try:
            checkpoint, _ = torch_safe_load(str(path), safe_only=True)
        except Exception as exc:  # noqa: BLE001 - torch and Ultralytics raise many types for a bad file
            raise UltralyticsModelError(f"--detector-model {path} is not an Ultralytics checkpoint it can load safely "
                                        f"(empty, truncated, or naming types outside its allow-list): "
                                        f"{_first_line(exc)}") from None
        if not isinstance(checkpoint, dict) or checkpoint.get("model", checkpoint.get("ema")) is None:
            raise UltralyticsModelError(f"--detector-model {path} holds no Ultralytics model (a bare state_dict?); "
                                        "save it with YOLO(...).save(path)")

    def detect(self, observation: Observation) -> list[Detection]:
        rgb = np.asarray(observation.rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 2:
            raise UltralyticsModelError(f"observation.rgb must be an (H, W, 3) uint8 RGB image, got shape {rgb.shape} "
                                        f"dtype {rgb.dtype}")
        bgr = np.ascontiguousarray(rgb[..., ::-1])  # Ultralytics reads numpy frames as OpenCV does, BGR
        result = self.model.predict(bgr, imgsz=self.input_size, conf=self.score_threshold, iou=self.nms_iou,
                                    max_det=self.max_detections, device="cpu", retina_masks=True, verbose=False)[0]
        return self._detections(result, rgb.shape[:2])

    def _detections(self, result: Any, shape: tuple[int, int]) -> list[Detection]:
        height, width = shape
        boxes = result.boxes
        xyxy, scores, classes = boxes.xyxy.cpu().numpy(), boxes.conf.cpu().numpy(), boxes.cls.cpu().numpy()
        masks = result.masks.data.cpu().numpy() > 0.5 if result.masks is not None else None
        detections = []
        for k, (x1, y1, x2, y2) in enumerate(xyxy):
            box = (max(0, math.floor(x1)), max(0, math.floor(y1)), min(width, math.ceil(x2)), min(height, math.ceil(y2)))
            if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                continue
            mask = masks[k] if masks is not None and masks[k].shape == shape and masks[k].any() else None
            label = self.labels[int(classes[k])] if 0 <= int(classes[k]) < len(self.labels) else str(int(classes[k]))
            detections.append(Detection(label, box, float(scores[k]), mask))
        return detections


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
