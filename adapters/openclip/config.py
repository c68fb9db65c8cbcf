"""Configs of the OpenCLIP adapters: the ``openclip-text`` encoder and the ``openclip-image``
image encoder (the optional image_encoder role)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.config.adapter_registry import (
    TORCH_THREADS_FLAG,
    AdapterConfig,
    BuildContext,
    check_threads,
    flag,
    register_adapter,
    short_model_name,
)
from hsgon_local.models.files import resolve_model

_CLIP_MODEL = flag("--clip-model", "OpenCLIP model folder or checkpoint (path or registry name; default "
                   "openclip-vit-b-32)", metavar="PATH")
_CLIP_ARCH = flag("--clip-architecture", "OpenCLIP architecture of a bare checkpoint file (e.g. ViT-B-32); a "
                  "folder with open_clip_config.json needs none", metavar="NAME")


@register_adapter("openclip-text", "text_encoder")
@dataclass(frozen=True)
class OpenClipTextConfig(AdapterConfig):
    model: str = field(default="openclip-vit-b-32", metadata=_CLIP_MODEL)
    architecture: str | None = field(default=None, metadata=_CLIP_ARCH)
    threads: int = field(default=1, metadata=TORCH_THREADS_FLAG)

    def model_name(self) -> str:
        return short_model_name(self.model)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip.encoders import OpenClipTextEncoder

        check_threads(self.threads, "--torch-threads")
        path = resolve_model(self.model, "text_encoder", "--clip-model", "hf")
        return OpenClipTextEncoder(path, architecture=self.architecture, threads=self.threads)


@register_adapter("openclip-image", "image_encoder")
@dataclass(frozen=True)
class OpenClipImageConfig(AdapterConfig):
    model: str = field(default="openclip-vit-b-32", metadata=_CLIP_MODEL)
    architecture: str | None = field(default=None, metadata=_CLIP_ARCH)
    threads: int = field(default=1, metadata=TORCH_THREADS_FLAG)

    def model_name(self) -> str:
        return short_model_name(self.model)

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model, "text_encoder")}

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder

        check_threads(self.threads, "--torch-threads")
        path = resolve_model(self.model, "text_encoder", "--clip-model", "hf")
        return OpenClipImageEncoder(path, architecture=self.architecture, threads=self.threads)
