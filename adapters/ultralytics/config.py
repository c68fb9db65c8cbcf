"""Config of the ``ultralytics`` detector: a local YOLO ``.pt`` checkpoint on PyTorch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import (
    DETECTOR_INPUT_SIZE,
    DETECTOR_MAX_DETECTIONS,
    DETECTOR_MODEL_FLAG,
    DETECTOR_NMS_IOU,
    DETECTOR_THRESHOLD_FLAG,
    PERCEPTION_THREADS_FLAG,
    AdapterConfig,
    BuildContext,
    ConfigError,
    register_adapter,
)


@register_adapter("ultralytics", "detector")
@dataclass(frozen=True)
class UltralyticsConfig(AdapterConfig):
    """An Ultralytics YOLO .pt checkpoint the user has, on PyTorch (extra torch): a local file only, never a name
    Ultralytics would download (adapters/ultralytics/detector.py)."""

    model: str = field(default="", metadata=DETECTOR_MODEL_FLAG)
    score_threshold: float = field(default=0.25, metadata=DETECTOR_THRESHOLD_FLAG)
    nms_iou: float = field(default=0.45, metadata=DETECTOR_NMS_IOU)
    threads: int = field(default=1, metadata=PERCEPTION_THREADS_FLAG)
    max_detections: int = field(default=300, metadata=DETECTOR_MAX_DETECTIONS)
    input_size: int = field(default=640, metadata=DETECTOR_INPUT_SIZE)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "detector")} if self.model else {}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector

        if not self.model:
            raise ConfigError("--detector ultralytics needs --detector-model PATH.pt (a local Ultralytics checkpoint)")
        return UltralyticsDetector(self.model, score_threshold=self.score_threshold, nms_iou=self.nms_iou,
                                   max_detections=self.max_detections, input_size=self.input_size,
                                   threads=self.threads)
