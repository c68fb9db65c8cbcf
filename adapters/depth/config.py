"""Configs of the depth-geometry adapters: the ``support`` namer and the ``depth-plane`` segmenter."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import PIXELS, AdapterConfig, BuildContext, bounds, register_adapter


@register_adapter("support", "lvlm")
@dataclass(frozen=True)
class SupportNamerConfig(AdapterConfig):
    """Workspace names from 3-D support in depth, no VLM (2 cores); the depth range comes from the setting."""

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.depth.support import SupportWorkspaceNamer

        return SupportWorkspaceNamer()


@register_adapter("depth-plane", "segmenter")
@dataclass(frozen=True)
class DepthPlaneConfig(AdapterConfig):
    """The named furniture's detection box cut down to its dominant horizontal plane in depth, and (with
    ``fitted_surfaces``) a segment for each surface the support namer fits under the frame's detections:
    COCO boxes no countertop, shelf or desk, the names the support namer gives most."""

    plane_tolerance: float = field(default=0.03, metadata=bounds(0.001, 1.0, "m"))
    min_pixels: int = field(default=20, metadata=PIXELS)
    fitted_surfaces: bool = True

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.depth.depth_plane import DepthPlaneSegmenter
        from hsgon_local.adapters.depth.support import SupportWorkspaceNamer

        # Its own namer (the same constants as the ``support`` LVLM, so the same surfaces and names): the
        # roles are built one by one, so fitting a frame would cost twice (~15 ms at 224 x 224); a run whose
        # LVLM is the support namer hands it that namer instead (``SurfaceConsumer.use_surfaces_of``).
        surfaces = SupportWorkspaceNamer() if self.fitted_surfaces else None
        return DepthPlaneSegmenter(plane_tolerance=self.plane_tolerance, min_pixels=self.min_pixels, surfaces=surfaces)
