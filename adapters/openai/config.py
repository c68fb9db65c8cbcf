"""Configs of the OpenAI-compatible adapters (``openai-llm``, ``openai-lvlm``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hsgon_local.adapters.openai.urls import check_url

from hsgon_local.config.adapter_registry import (
    LVLM_MODE_FLAG,
    ROOM_LAYER_FLAG,
    AdapterConfig,
    BuildContext,
    bounds,
    check_lvlm_mode,
    check_room_layer,
    flag,
    register_adapter,
)

DEFAULT_OPENAI_MODEL = "gpt-4o"

_OPENAI_MODEL = flag("--openai-model", f"model name on the OpenAI-compatible server (default {DEFAULT_OPENAI_MODEL})")
_BASE_URL = flag("--base-url", "OpenAI-compatible server (default $OPENAI_BASE_URL, else api.openai.com)", metavar="URL")
_CACHE_DIR = flag("--cache-dir", "on-disk response cache for the openai backend", metavar="DIR")


@dataclass(frozen=True)
class _OpenAIConfig(AdapterConfig):
    model: str = field(default=DEFAULT_OPENAI_MODEL, metadata=_OPENAI_MODEL)
    base_url: str | None = field(default=None, metadata=_BASE_URL)
    cache_dir: str | None = field(default=None, metadata=_CACHE_DIR)
    timeout_s: float = field(default=30.0, metadata=bounds(0.0, 3600.0, "s", open_low=True))
    max_retries: int = field(default=3, metadata=bounds(0, 20, "retries"))

    def model_name(self) -> str:
        return self.model

    def client_config(self) -> Any:
        from hsgon_local.adapters.openai.client import OpenAIClientConfig

        check_url(self.base_url)
        return OpenAIClientConfig(model=self.model, base_url=self.base_url, cache_dir=self.cache_dir,
                                  timeout_s=self.timeout_s, max_retries=self.max_retries)


@register_adapter("openai-llm", "ranker")
@dataclass(frozen=True)
class OpenAILLMConfig(_OpenAIConfig):
    room_layer: str = field(default="on", metadata=ROOM_LAYER_FLAG)  # off: the flat dictionary, whatever the rooms

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openai.client import OpenAIRanker

        return OpenAIRanker(self.client_config(), room_level=check_room_layer(self.room_layer))


@register_adapter("openai-lvlm", "lvlm")
@dataclass(frozen=True)
class OpenAILVLMConfig(_OpenAIConfig):
    mode: str = field(default="per_object", metadata=LVLM_MODE_FLAG)

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.openai.client import OpenAIWorkspaceLVLM

        check_lvlm_mode(self.mode)
        return OpenAIWorkspaceLVLM(self.client_config(), mode=self.mode)
