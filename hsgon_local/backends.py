"""Backend profiles: which adapter serves which role, built with lazy imports.

A profile is only a table (role -> adapter name); ``ADAPTERS`` says where each adapter lives.
Nothing heavy is imported until ``make_backend`` builds the role that needs it, and a missing
package surfaces as the adapter's own one-line error naming the extra to install.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hsgon_local.interfaces import Ranker, TextEncoder
from hsgon_local.navigation import Perception
from hsgon_local.selection import FallbackRanker, NearestRanker, NonHierarchicalRanker, RandomRanker, SemanticRanker

# adapter name -> "module:factory"; each factory takes keyword options and returns the adapter.
ADAPTERS: dict[str, str] = {
    "oracle-detector": "hsgon_local.adapters.oracle:OracleDetector",
    "oracle-lvlm": "hsgon_local.adapters.oracle:OracleWorkspaceLVLM",
    "oracle-segmenter": "hsgon_local.adapters.oracle:OracleSegmenter",
    "minilm": "hsgon_local.adapters.minilm:MiniLMTextEncoder",
    "openai-lvlm": "hsgon_local.backends:_openai_lvlm",
    "openai-llm": "hsgon_local.backends:_openai_ranker",
    "llamacpp-llm": "hsgon_local.backends:_llamacpp_ranker",
    "llamacpp-likelihood": "hsgon_local.backends:_llamacpp_likelihood",
    "llamacpp-vlm": "hsgon_local.backends:_llamacpp_vlm",
}

# profile -> role -> adapter. Perception roles are chosen separately (--perception).
PROFILES: dict[str, dict[str, str]] = {
    "local": {"text_encoder": "minilm", "llm": "llamacpp-llm", "likelihood": "llamacpp-likelihood",
              "lvlm": "llamacpp-vlm"},
    "openai": {"text_encoder": "minilm", "llm": "openai-llm", "lvlm": "openai-lvlm"},
}
PERCEPTION: dict[str, dict[str, str]] = {
    "oracle": {"detector": "oracle-detector", "lvlm": "oracle-lvlm", "segmenter": "oracle-segmenter"},
    # simulator boxes and masks, but the backend's own LVLM names the workspaces from the frame
    "oracle-boxes": {"detector": "oracle-detector", "lvlm": "", "segmenter": "oracle-segmenter"},
}
RANKERS = ("semantic", "nonhier", "random", "nearest", "llm", "likelihood")


def make_adapter(name: str, **options: Any) -> Any:
    if name not in ADAPTERS:
        raise LookupError(f"unknown adapter {name!r}; known: {', '.join(sorted(ADAPTERS))}")
    module_name, factory_name = ADAPTERS[name].split(":")
    factory: Callable[..., Any] = getattr(importlib.import_module(module_name), factory_name)
    return factory(**options)


@dataclass
class BackendOptions:
    """What the CLI can set; adapters get only the options they understand."""

    llm_model: str | None = None  # a GGUF path, or a registry name, for the local LLM rankers
    llm_threads: int = 2
    vlm_model: str | None = None  # a vision-language GGUF (path or registry name) for --perception oracle-boxes
    mmproj: str | None = None  # its multimodal projector
    vlm_family: str = "llava"
    lvlm_mode: str = "per_object"  # or "batched": one query per frame
    openai_model: str = "gpt-4o"
    base_url: str | None = None
    cache_dir: str | None = None
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Backend:
    profile: str
    perception: Perception
    text_encoder: TextEncoder
    ranker: Ranker

    def describe(self) -> dict[str, str]:
        return {
            "profile": self.profile,
            "detector": self.perception.detector.name,
            "lvlm": self.perception.lvlm.name,
            "segmenter": self.perception.segmenter.name,
            "text_encoder": self.text_encoder.name,
            "ranker": self.ranker.name,
        }


def make_backend(
    profile: str = "local",
    ranker: str = "semantic",
    perception: str = "oracle",
    options: BackendOptions | None = None,
    text_encoder: TextEncoder | None = None,
) -> Backend:
    """Build the role table for a profile. ``text_encoder`` may be passed in (tests, shared caches)."""
    if profile not in PROFILES:
        raise LookupError(f"unknown backend {profile!r}; choose one of: {', '.join(PROFILES)}")
    if perception not in PERCEPTION:
        raise LookupError(
            f"unknown perception {perception!r}; choose one of: {', '.join(PERCEPTION)} "
            "(the offline simulator's flat-shaded frames need oracle perception)"
        )
    if ranker not in RANKERS:
        raise LookupError(f"unknown ranker {ranker!r}; choose one of: {', '.join(RANKERS)}")
    options = options or BackendOptions()
    roles = PROFILES[profile]
    encoder = text_encoder or make_adapter(roles["text_encoder"])
    parts = {role: make_adapter(name) for role, name in PERCEPTION[perception].items() if name}
    if "lvlm" not in parts:
        if "lvlm" not in roles:
            raise LookupError(f"the {profile} backend has no workspace LVLM configured; use --perception oracle")
        parts["lvlm"] = make_adapter(roles["lvlm"], options=options)
    return Backend(profile, Perception(**parts), encoder, _make_ranker(ranker, roles, encoder, options))


def _make_ranker(name: str, roles: dict[str, str], encoder: TextEncoder, options: BackendOptions) -> Ranker:
    semantic = SemanticRanker(encoder)
    simple: dict[str, Callable[[], Ranker]] = {
        "semantic": lambda: semantic,
        "nonhier": lambda: NonHierarchicalRanker(encoder),
        "random": lambda: RandomRanker(options.seed),
        "nearest": NearestRanker,
    }
    if name in simple:
        return simple[name]()
    if name not in roles:
        raise LookupError(f"ranker {name!r} is not available with this backend; try --backend local")
    return FallbackRanker(make_adapter(roles[name], options=options), semantic)


# ---------------------------------------------------------------- adapter factories with options


def _openai_config(options: BackendOptions) -> Any:
    from hsgon_local.adapters.openai import OpenAIClientConfig

    return OpenAIClientConfig(model=options.openai_model, base_url=options.base_url, cache_dir=options.cache_dir)


def _openai_lvlm(options: BackendOptions) -> Any:
    from hsgon_local.adapters.openai import OpenAIWorkspaceLVLM

    return OpenAIWorkspaceLVLM(_openai_config(options), mode=options.lvlm_mode)


def _openai_ranker(options: BackendOptions) -> Any:
    from hsgon_local.adapters.openai import OpenAIRanker

    return OpenAIRanker(_openai_config(options))


DEFAULT_LOCAL_LLM = "smollm2-135m-instruct-q4_1"


def model_file(name_or_path: str, role: str) -> str:
    """A model file from a path, or from the model registry by name (one clear error when missing)."""
    from pathlib import Path

    from hsgon_local.registry import load_registry

    path = Path(name_or_path).expanduser()
    if path.suffix or path.exists() or "/" in name_or_path:
        if not path.is_file():
            raise FileNotFoundError(f"{role} model file {path} does not exist (give a GGUF path or a name from "
                                    "`hsgon models list`)")
        return str(path)
    return str(load_registry().get(name_or_path).resolve())


def _llamacpp_config(options: BackendOptions) -> Any:
    from hsgon_local.adapters import llamacpp

    model = model_file(options.llm_model or DEFAULT_LOCAL_LLM, "LLM")
    # "longest": a decision reuses the KV cache of the episode's previous prompt (the graph grows at its
    # end), which cut decisions from ~3-5 s to ~1-1.8 s here. Still reproducible: the agent resets the
    # ranker, and so the cache, at every episode start, so an answer depends only on its own episode.
    return llamacpp.LlamaCppConfig(model_path=model, n_threads=options.llm_threads, seed=options.seed,
                                   prefix_cache="longest")


def _llamacpp_ranker(options: BackendOptions) -> Any:
    from hsgon_local.adapters.llamacpp import LlamaCppRanker

    return LlamaCppRanker(_llamacpp_config(options))


def _llamacpp_likelihood(options: BackendOptions) -> Any:
    from hsgon_local.adapters.llamacpp import LlamaCppLikelihoodRanker

    return LlamaCppLikelihoodRanker(_llamacpp_config(options))


def _llamacpp_vlm(options: BackendOptions) -> Any:
    from hsgon_local.adapters.llamacpp import LlamaCppConfig, LlamaCppWorkspaceLVLM

    if not options.vlm_model or not options.mmproj:
        raise LookupError(
            "the local backend's workspace LVLM needs a vision-language GGUF and its projector: "
            "--vlm-model PATH --mmproj PATH (e.g. Qwen2-VL-2B-Instruct or LLaVA-1.5; `hsgon models list --role lvlm` "
            "says where to get them), or use --perception oracle"
        )
    config = LlamaCppConfig(model_path=model_file(options.vlm_model, "VLM"), n_threads=options.llm_threads,
                            n_ctx=4096, seed=options.seed)
    return LlamaCppWorkspaceLVLM(config, model_file(options.mmproj, "mmproj"), family=options.vlm_family,
                                 mode=options.lvlm_mode)
