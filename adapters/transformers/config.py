"""Configs of the transformers adapters: the ``langsam`` segmenter and the ``blip-text`` encoder and the ``blip-image``
image encoder (the optional image_encoder role). A model is a registry name (its folder found by the registry) or a folder
path; the folder format "hf" lets ``resolve_model`` accept a directory."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from hsgon_local.config.adapter_registry import (
    FRACTION,
    TORCH_THREADS_FLAG,
    AdapterConfig,
    BuildContext,
    OneModel,
    bounds,
    flag,
    register_adapter,
    short_model_name,
)
from hsgon_local.models.files import resolve_model

_BLIP_MODEL = flag("--blip-model", "BLIP model folder (path or registry name; default blip-itm-base-coco)", metavar="DIR")


@register_adapter("langsam", "segmenter")
@dataclass(frozen=True)
class LangSamConfig(AdapterConfig):
    grounding_model: str = field(default="grounding-dino-tiny", metadata=flag(
        "--grounding-model", "GroundingDINO folder for the langsam segmenter (path or registry name)", metavar="DIR"))
    sam_model: str = field(default="sam2-hiera-tiny", metadata=flag(
        "--sam-model", "SAM or SAM2 folder for the langsam segmenter (path or registry name)", metavar="DIR"))
    box_threshold: float = field(default=0.3, metadata=FRACTION)  # LangSAM's default box threshold
    nms_iou: float = field(default=0.5, metadata=FRACTION)
    # boxes sent to SAM per frame, best first: bounds the mask decoder's cost
    max_instances: int = field(default=16, metadata=bounds(1, 1000, "boxes"))
    threads: int = field(default=1, metadata=TORCH_THREADS_FLAG)

    def model_name(self) -> str:
        return " + ".join(short_model_name(m) for m in (self.grounding_model, self.sam_model))

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"grounding_model": (self.grounding_model, "grounding"), "sam_model": (self.sam_model, "segmenter")}

    def label(self) -> str:
        return f"langsam ({self.model_name()})"

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers.models import LangSamSegmenter

        grounding = resolve_model(self.grounding_model, "grounding", "--grounding-model", "hf")
        sam = resolve_model(self.sam_model, "segmenter", "--sam-model", "hf")
        return LangSamSegmenter(grounding, sam, box_threshold=self.box_threshold, nms_iou=self.nms_iou,
                                max_instances=self.max_instances, threads=self.threads)


@dataclass(frozen=True)
class _BlipConfig(OneModel, AdapterConfig):
    model_role: ClassVar[str] = "text_encoder"
    model: str = field(default="blip-itm-base-coco", metadata=_BLIP_MODEL)
    threads: int = field(default=1, metadata=TORCH_THREADS_FLAG)

    def model_folder(self) -> Path:
        return resolve_model(self.model, self.model_role, "--blip-model", "hf")


@register_adapter("blip-text", "text_encoder")
@dataclass(frozen=True)
class BlipTextConfig(_BlipConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers.models import BlipTextEncoder

        return BlipTextEncoder(self.model_folder(), threads=self.threads)


# Image encoders: the optional ``image_encoder`` role (``--image-encoder``, off by default): an embedding of each
# detection's box, which object association compares (graph.OBJECT_MATCH_COSINE, docs/protocol.md).


@register_adapter("blip-image", "image_encoder")
@dataclass(frozen=True)
class BlipImageConfig(_BlipConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.transformers.models import BlipImageEncoder

        return BlipImageEncoder(self.model_folder(), threads=self.threads)
