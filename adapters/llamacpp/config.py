"""Configs of the llama.cpp adapters: the LLM rankers (``llamacpp-llm``, ``-cooccurrence``, ``-lgx``,
``-likelihood``) and the VLM workspace namer (``llamacpp-vlm``). Model names resolve through the registry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from hsgon_local.config.adapter_registry import (
    LVLM_MODE_FLAG,
    ROOM_LAYER_FLAG,
    ROOM_PRIOR_FLAG,
    THREADS,
    AdapterConfig,
    BuildContext,
    ConfigError,
    OneModel,
    bounds,
    check_lvlm_mode,
    check_room_layer,
    flag,
    register_adapter,
    short_model_name,
)
from hsgon_local.models.files import resolve_model

DEFAULT_LOCAL_LLM = "smollm2-135m-instruct-q4_1"

_LLM_MODEL = flag("--llm-model", f"GGUF path or registry name for the local LLM rankers (default {DEFAULT_LOCAL_LLM})",
                  metavar="GGUF")
_THREADS = flag("--llm-threads", "CPU threads for llama.cpp models (default 2)", **THREADS)


@dataclass(frozen=True)
class _LlamaCppRankerConfig(OneModel, AdapterConfig):
    model_role: ClassVar[str] = "llm"
    model: str = field(default=DEFAULT_LOCAL_LLM, metadata=_LLM_MODEL)
    threads: int = field(default=2, metadata=_THREADS)
    # "longest": a decision reuses the KV cache of the episode's previous prompt (the graph grows at its end),
    # which cut decisions from ~3-5 s to ~1-1.8 s here; the agent resets the ranker, and so the cache, at every
    # episode start, so an answer depends only on its own episode.
    prefix_cache: str = "longest"

    def llama_config(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

        path = resolve_model(self.model, "llm", "--llm-model", "gguf")
        return LlamaCppConfig(model_path=str(path), n_threads=self.threads, seed=context.seed,
                              prefix_cache=self.prefix_cache)


@dataclass(frozen=True)
class _RoomLevelRankerConfig(_LlamaCppRankerConfig):
    """A ranker whose prompt's dictionary carries the room level (the room layer), which ``room_layer`` turns off."""

    room_layer: str = field(default="on", metadata=ROOM_LAYER_FLAG)  # off: the flat dictionary, whatever the rooms

    def ranker_class(self) -> type:
        raise NotImplementedError

    def build(self, context: BuildContext) -> Any:
        return self.ranker_class()(self.llama_config(context), room_level=check_room_layer(self.room_layer))


@register_adapter("llamacpp-llm", "ranker")
@dataclass(frozen=True)
class LlamaCppLLMConfig(_RoomLevelRankerConfig):
    # the fixed instruction evaluated on its own and kept across episodes, then "longest" within an episode:
    # an episode's first decision evaluates only the graph and the target (issue 22: ~70 of its ~240 tokens saved)
    prefix_cache: str = "static+longest"

    def ranker_class(self) -> type:
        from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker

        return LlamaCppRanker


@register_adapter("llamacpp-cooccurrence", "ranker")
@dataclass(frozen=True)
class LlamaCppCooccurrenceConfig(_LlamaCppRankerConfig):
    """How likely the model finds the target among each workspace's objects: chosen by measurement
    (hit@1 0.37 vs semantic 0.23 on 100 real graphs, benchmarks/reports/llm_quality.md)."""

    prefix_cache: str = "static"  # each decision runs the same evaluations whatever came before
    room_prior: str = field(default="off", metadata=ROOM_PRIOR_FLAG)  # on: each sentence names its workspace's room

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker

        return LlamaCppCooccurrenceRanker(self.llama_config(context),
                                          room_prior=check_room_layer(self.room_prior, "--room-prior"))


@register_adapter("llamacpp-lgx", "ranker")
@dataclass(frozen=True)
class LlamaCppLGXConfig(_LlamaCppRankerConfig):
    """The LGX-style baseline: the LLM picks the seen *object* to approach (the paper's Table 3 row)."""

    def build(self, context: BuildContext) -> Any:
        from hsgon_local.adapters.llamacpp.lgx import LlamaCppObjectRanker

        return LlamaCppObjectRanker(self.llama_config(context))


@register_adapter("llamacpp-likelihood", "ranker")
@dataclass(frozen=True)
class LlamaCppLikelihoodConfig(_RoomLevelRankerConfig):
    prefix_cache: str = "static+longest"  # as the llm ranker's: the fixed instruction kept across episodes

    def ranker_class(self) -> type:
        from hsgon_local.adapters.llamacpp.likelihood import LlamaCppLikelihoodRanker

        return LlamaCppLikelihoodRanker


@register_adapter("llamacpp-vlm", "lvlm")
@dataclass(frozen=True)
class LlamaCppVLMConfig(AdapterConfig):
    model: str | None = field(default=None, metadata=flag(
        "--vlm-model", "local vision-language GGUF (path or registry name) for the llama.cpp LVLM", metavar="GGUF"))
    mmproj: str | None = field(default=None, metadata=flag("--mmproj", "the VLM's multimodal projector", metavar="GGUF"))
    family: str = field(default="llava", metadata=flag("--vlm-family", "chat handler family: llava, qwen2vl, smolvlm "
                                                                            "(tested); qwen25vl, llava16, moondream, ..."))
    # one query per frame naming all its boxes: a third to a half of the per-object queries (vlm_cost.md)
    mode: str = field(default="batched", metadata=LVLM_MODE_FLAG)
    threads: int = field(default=2, metadata=_THREADS)
    image_max_tokens: int | None = field(default=None, metadata=flag(
        "--vlm-image-tokens", "cap on a frame's image tokens for VLMs of dynamic resolution (Qwen2-VL: the frame is "
        "scaled down to fit; its smallest is 8); default: the model's own", **bounds(1, 16384, "tokens")))
    # both new: at their defaults they leave the config (and its digest) as it was
    views: str = field(default="all", metadata=flag(
        "--vlm-views", "which of an image's views the VLM encodes: all (default) or overview (SmolVLM without image "
        "splitting: the whole-image view alone, one encoding instead of tiles plus overview)", choices=("all", "overview"),
        omit_at_default=True))
    prompt: str = field(default="full", metadata=flag(
        "--vlm-prompt", "the question: full (default: the paper's, with the allowed names) or compact (a short "
        "question; the grammar alone keeps the answer on an allowed name)", choices=("full", "compact"),
        omit_at_default=True))

    def model_name(self) -> str:
        return short_model_name(self.model or "")

    def model_files(self) -> dict[str, tuple[str, str]]:
        return {"model": (self.model or "", "lvlm"), "mmproj": (self.mmproj or "", "mmproj")}

    def build(self, context: BuildContext) -> Any:
        if not self.model or not self.mmproj:
            raise ConfigError(
                "the local backend's workspace LVLM needs a vision-language GGUF and its projector: "
                "--vlm-model PATH --mmproj PATH (e.g. Qwen2-VL-2B-Instruct or LLaVA-1.5; `hsgon models list` "
                "says where to get them), or use --perception oracle"
            )
        check_lvlm_mode(self.mode)
        from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig
        from hsgon_local.adapters.llamacpp.vlm import (
            VLM_FAMILIES,
            VLM_PROMPTS,
            VLM_VIEWS,
            LlamaCppWorkspaceLVLM,
            check_overview_projector,
            check_vlm_files,
        )

        if self.family not in VLM_FAMILIES:
            raise ConfigError(f"--vlm-family must be one of {', '.join(sorted(VLM_FAMILIES))}, got {self.family!r}")
        if self.views not in VLM_VIEWS:
            raise ConfigError(f"--vlm-views must be one of {', '.join(VLM_VIEWS)}, got {self.views!r}")
        if self.prompt not in VLM_PROMPTS:
            raise ConfigError(f"--vlm-prompt must be one of {', '.join(VLM_PROMPTS)}, got {self.prompt!r}")
        model = resolve_model(self.model, "lvlm", "--vlm-model", "gguf")
        mmproj = resolve_model(self.mmproj, "mmproj", "--mmproj", "gguf")
        check_vlm_files(str(model), str(mmproj), self.family)  # a wrong pair fails now, not at the first query
        config = LlamaCppConfig(model_path=str(model), n_threads=self.threads, n_ctx=4096, seed=context.seed)
        if self.views != "all":
            check_overview_projector(str(mmproj))
        return LlamaCppWorkspaceLVLM(config, str(mmproj), family=self.family, mode=self.mode,
                                     image_max_tokens=self.image_max_tokens, views=self.views, prompt=self.prompt)
