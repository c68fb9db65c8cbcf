"""Configs of the rankers without a model (``semantic``, ``nonhier``, ``random``, ``nearest``, ``vlfm``),
registered beside the rankers they build (``rankers.py``, ``frontier.py``). The ``oracle`` bound's config lives
with the evaluator that fills it (``hsgon_local.evaluation.oracle``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import AdapterConfig, BuildContext, bounds, flag, register_adapter


@register_adapter("semantic", "ranker")
@dataclass(frozen=True)
class SemanticConfig(AdapterConfig):
    workspace_weight: float = field(default=1.0, metadata=bounds(0.0, 1000.0))
    object_weight: float = field(default=1.0, metadata=bounds(0.0, 1000.0))
    # 1.0 weighs the room level as the other two (fixed a priori, not tuned on any episode set): rankers.py
    room_weight: float = field(default=1.0, metadata=flag(
        "--room-weight", "weight of the room term in the semantic score (default 1.0; 0 = no room layer in the score)",
        **bounds(0.0, 1000.0)))

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import SemanticRanker

        return SemanticRanker(context.text_encoder, self.workspace_weight, self.object_weight, self.room_weight)


@register_adapter("nonhier", "ranker")
@dataclass(frozen=True)
class NonHierarchicalConfig(AdapterConfig):
    radius: float = field(default=0.7, metadata=bounds(0.01, 100.0, "m"))  # the paper's ablation: objects within this many
    # metres of object j

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import NonHierarchicalRanker

        return NonHierarchicalRanker(context.text_encoder, self.radius)


@register_adapter("random", "ranker")
@dataclass(frozen=True)
class RandomConfig(AdapterConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import RandomRanker

        return RandomRanker(context.seed)


@register_adapter("nearest", "ranker")
@dataclass(frozen=True)
class NearestConfig(AdapterConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.rankers import NearestRanker

        return NearestRanker()


@register_adapter("vlfm", "ranker")
@dataclass(frozen=True)
class VLFMConfig(AdapterConfig):
    """The VLFM-style baseline: frontiers of the observed grid, valued by a semantic value map (docs/protocol.md)."""

    # degrees either side of the direction to an object that its value is painted on
    view_half_angle: float = field(default=45.0, metadata=bounds(0.0, 180.0, "degrees", open_low=True))

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.ranking.frontier import FrontierRanker

        return FrontierRanker(context.text_encoder, self.view_half_angle)
