"""Configs of the OpenCLIP adapters: the ``openclip-text`` encoder and the ``openclip-image``
image encoder (the optional image_encoder role)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from hsgon_local.config.adapter_registry import (
    TORCH_THREADS_FLAG,
    AdapterConfig,
    BuildContext,
    OneModel,
    flag,
    register_adapter,
)
from hsgon_local.models.files import resolve_model

_CLIP_MODEL = flag("--clip-model", "OpenCLIP model folder or checkpoint (path or registry name; default "
                   "openclip-vit-b-32)", metavar="PATH")
_CLIP_ARCH = flag("--clip-architecture", "OpenCLIP architecture of a bare checkpoint file (e.g. ViT-B-32); a "
                  "folder with open_clip_config.json needs none", metavar="NAME")


@dataclass(frozen=True)
class _OpenClipConfig(OneModel, AdapterConfig):
    model_role: ClassVar[str] = "text_encoder"
    model: str = field(default="openclip-vit-b-32", metadata=_CLIP_MODEL)
    architecture: str | None = field(default=None, metadata=_CLIP_ARCH)
    threads: int = field(default=1, metadata=TORCH_THREADS_FLAG)

    def model_folder(self) -> Path:
        return resolve_model(self.model, self.model_role, "--clip-model", "hf")


@register_adapter("openclip-text", "text_encoder")
@dataclass(frozen=True)
class OpenClipTextConfig(_OpenClipConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip.encoders import OpenClipTextEncoder

        return OpenClipTextEncoder(self.model_folder(), architecture=self.architecture, threads=self.threads)


@register_adapter("openclip-image", "image_encoder")
@dataclass(frozen=True)
class OpenClipImageConfig(_OpenClipConfig):
    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder

        return OpenClipImageEncoder(self.model_folder(), architecture=self.architecture, threads=self.threads)
