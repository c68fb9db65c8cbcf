"""Configs of the oracle perception adapters (``oracle-detector``, ``oracle-lvlm``, ``oracle-segmenter``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import (
    FRACTION,
    PIXELS,
    AdapterConfig,
    BuildContext,
    bounds,
    register_adapter,
)


@register_adapter("oracle-detector", "detector")
@dataclass(frozen=True)
class OracleDetectorConfig(AdapterConfig):
    miss_rate: float = field(default=0.0, metadata=FRACTION)  # seeded noise: share of instances not detected
    min_pixels: int = field(default=30, metadata=PIXELS)
    # seeded noise: box corners moved by up to this many pixels (and no mask)
    jitter: int = field(default=0, metadata=bounds(0, 1000, "pixels"))

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleDetector

        return OracleDetector(min_pixels=self.min_pixels, miss_rate=self.miss_rate, seed=context.seed,
                              jitter=self.jitter)


@register_adapter("oracle-lvlm", "lvlm")
@dataclass(frozen=True)
class OracleLVLMConfig(AdapterConfig):
    # seeded noise: share of workspace names replaced by a wrong one
    wrong_rate: float = field(default=0.0, metadata=FRACTION)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleWorkspaceLVLM

        return OracleWorkspaceLVLM(wrong_rate=self.wrong_rate, seed=context.seed)


@register_adapter("oracle-segmenter", "segmenter")
@dataclass(frozen=True)
class OracleSegmenterConfig(AdapterConfig):
    min_pixels: int = field(default=30, metadata=PIXELS)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleSegmenter

        return OracleSegmenter(min_pixels=self.min_pixels)
