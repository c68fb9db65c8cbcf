"""Config of the ``ultralytics`` detector: a local YOLO ``.pt`` checkpoint on PyTorch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import (
    DETECTOR_MODEL_FLAG,
    DETECTOR_THRESHOLD_FLAG,
    PERCEPTION_THREADS_FLAG,
    AdapterConfig,
    BuildContext,
    ConfigError,
    check_detector_options,
    register_adapter,
)


@register_adapter("ultralytics", "detector")
@dataclass(frozen=True)
class UltralyticsConfig(AdapterConfig):
    """An Ultralytics YOLO .pt checkpoint the user has, on PyTorch (extra torch): a local file only, never a name
    Ultralytics would download (adapters/ultralytics/detector.py)."""

    model: str = field(default="", metadata=DETECTOR_MODEL_FLAG)
    score_threshold: float = field(default=0.25, metadata=DETECTOR_THRESHOLD_FLAG)
    nms_iou: float = 0.45
    threads: int = field(default=1, metadata=PERCEPTION_THREADS_FLAG)
    max_detections: int = 300
    input_size: int = 640

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "detector")} if self.model else {}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.ultralytics.detector import UltralyticsDetector

        if not self.model:
            raise ConfigError("--detector ultralytics needs --detector-model PATH.pt (a local Ultralytics checkpoint)")
        check_detector_options(self.score_threshold, self.nms_iou, self.threads)
        return UltralyticsDetector(self.model, score_threshold=self.score_threshold, nms_iou=self.nms_iou,
                                   max_detections=self.max_detections, input_size=self.input_size,
                                   threads=self.threads)
