"""Configs of the ONNX adapters: ``minilm`` (text encoder) and the ``centernet-onnx``, ``nanodet-onnx`` and
``yolo-onnx`` detectors. Model names resolve through the registry (``hsgon_local.models.files.resolve_model``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from hsgon_local.adapters.onnx import SPIN_CHOICES

from hsgon_local.config.adapter_registry import (
    DETECTOR_INPUT_SIZE,
    DETECTOR_MAX_DETECTIONS,
    DETECTOR_MODEL_FLAG,
    DETECTOR_NMS_IOU,
    DETECTOR_THRESHOLD_FLAG,
    PERCEPTION_THREADS_FLAG,
    THREADS,
    AdapterConfig,
    BuildContext,
    flag,
    register_adapter,
)
from hsgon_local.models.files import resolve_model

# omitted from the digest at its default, so configurations from before the field keep theirs
SPIN_FLAG = flag("--perception-spin", "how the detector's worker threads wait between operators: off (sleep at once) "
                 "or run (spin while a frame's run lasts, sleep when it ends)", choices=SPIN_CHOICES, omit_at_default=True)


@register_adapter("minilm", "text_encoder")
@dataclass(frozen=True)
class MiniLMConfig(AdapterConfig):
    threads: int = field(default=1, metadata=THREADS)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": ("minilm-l6-v2-int8", "text_encoder"), "tokenizer": ("minilm-l6-v2-tokenizer", "tokenizer")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

        return MiniLMTextEncoder(threads=self.threads)


@dataclass(frozen=True)
class _OnnxDetectorConfig(AdapterConfig):
    detector_class: ClassVar[str] = ""  # the adapter class in hsgon_local.adapters.onnx.detectors
    model: str = ""
    score_threshold: float = field(default=0.25, metadata=DETECTOR_THRESHOLD_FLAG)
    nms_iou: float = field(default=0.45, metadata=DETECTOR_NMS_IOU)
    # Both cores of the 2-core robot: the detector runs between frames, when nothing else does (on a quiet machine
    # the full-perception episode took 2.96 s with 2 threads against 3.5 s with 1; perception_speed.md).
    threads: int = field(default=2, metadata=PERCEPTION_THREADS_FLAG)
    max_detections: int = field(default=100, metadata=DETECTOR_MAX_DETECTIONS)
    spin: str = field(default="off", metadata=SPIN_FLAG)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "detector")}

    def options(self) -> dict[str, Any]:
        path = resolve_model(self.model, "detector", "--detector-model", "onnx")
        return {"model_path": path, "score_threshold": self.score_threshold, "nms_iou": self.nms_iou,
                "threads": self.threads, "max_detections": self.max_detections, "spin": self.spin}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.onnx import detectors

        return getattr(detectors, self.detector_class)(**self.options())


@register_adapter("centernet-onnx", "detector")
@dataclass(frozen=True)
class CenterNetConfig(_OnnxDetectorConfig):
    model: str = field(default="centernet-coco80", metadata=DETECTOR_MODEL_FLAG)
    detector_class: ClassVar[str] = "CenterNetDetector"


@register_adapter("nanodet-onnx", "detector")
@dataclass(frozen=True)
class NanoDetConfig(_OnnxDetectorConfig):
    model: str = field(default="nanodet-coco80", metadata=DETECTOR_MODEL_FLAG)
    detector_class: ClassVar[str] = "NanoDetDetector"


@register_adapter("yolo-onnx", "detector")
@dataclass(frozen=True)
class YoloOnnxConfig(_OnnxDetectorConfig):
    """The paper's detector: an Ultralytics YOLOv8/YOLO11 ONNX export the user brings (no trained weights ship)."""

    model: str = field(default="yolov8n", metadata=DETECTOR_MODEL_FLAG)
    max_detections: int = field(default=300, metadata=DETECTOR_MAX_DETECTIONS)
    input_size: int = field(default=640, metadata=DETECTOR_INPUT_SIZE)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.onnx.detectors import YoloOnnxDetector

        return YoloOnnxDetector(**self.options(), input_size=self.input_size)
