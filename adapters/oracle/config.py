"""Configs of the oracle perception adapters (``oracle-detector``, ``oracle-lvlm``, ``oracle-segmenter``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hsgon_local.config.adapter_registry import (
    AdapterConfig,
    BuildContext,
    ConfigError,
    check_fraction,
    register_adapter,
)


@register_adapter("oracle-detector", "detector")
@dataclass(frozen=True)
class OracleDetectorConfig(AdapterConfig):
    miss_rate: float = 0.0  # seeded noise: share of instances not detected
    min_pixels: int = 30
    jitter: int = 0  # seeded noise: box corners moved by up to this many pixels (and no mask)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleDetector

        check_fraction(self.miss_rate, "detector.miss_rate")
        if not 0 <= self.jitter <= 1000:
            raise ConfigError(f"detector.jitter must be 0..1000 pixels, got {self.jitter}")
        return OracleDetector(min_pixels=self.min_pixels, miss_rate=self.miss_rate, seed=context.seed,
                              jitter=self.jitter)


@register_adapter("oracle-lvlm", "lvlm")
@dataclass(frozen=True)
class OracleLVLMConfig(AdapterConfig):
    wrong_rate: float = 0.0  # seeded noise: share of workspace names replaced by a wrong one

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleWorkspaceLVLM

        check_fraction(self.wrong_rate, "lvlm.wrong_rate")
        return OracleWorkspaceLVLM(wrong_rate=self.wrong_rate, seed=context.seed)


@register_adapter("oracle-segmenter", "segmenter")
@dataclass(frozen=True)
class OracleSegmenterConfig(AdapterConfig):
    min_pixels: int = 30

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.oracle.perception import OracleSegmenter

        return OracleSegmenter(min_pixels=self.min_pixels)
