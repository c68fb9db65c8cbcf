"""Profiles, perception presets and ranker tables as data: which adapter type serves each role.

Only names here (the ``type`` of an adapter's TOML table); ``run_config`` turns a name into that adapter's
default config through the registry, so a profile loads the configs it names and no other. Every entry is
an adapter's default config: a flag, a ``--config`` file or ``with_options`` changes a field afterwards.
"""

from __future__ import annotations

BACKENDS = ("local", "openai")

# The default run of each profile: oracle perception, MiniLM and the semantic ranker on both.
PROFILES: dict[str, dict[str, str]] = {
    "local": {"perception": "oracle", "text_encoder": "minilm", "ranker_choice": "semantic"},
    "openai": {"perception": "oracle", "text_encoder": "minilm", "ranker_choice": "semantic"},
}

# The model LVLM a backend names workspaces with (``--perception oracle-boxes``).
PROFILE_LVLM: dict[str, str] = {"local": "llamacpp-vlm", "openai": "openai-lvlm"}

_ORACLE = {"detector": "oracle-detector", "lvlm": "oracle-lvlm", "segmenter": "oracle-segmenter"}

# preset -> backend -> role -> adapter type; an lvlm of None is the backend's own (PROFILE_LVLM)
PERCEPTION_PRESETS: dict[str, dict[str, dict[str, str | None]]] = {
    "oracle": {"local": _ORACLE, "openai": _ORACLE},
    # simulator boxes and masks, but the backend's own LVLM names the workspaces from the frame
    "oracle-boxes": {backend: {**_ORACLE, "lvlm": None} for backend in BACKENDS},
    # real pixels: an open stack for 2 cores, or the paper's cloud stack (YOLO + GPT-4o + LangSAM)
    "models": {
        "local": {"detector": "centernet-onnx", "lvlm": "support", "segmenter": "depth-plane"},
        "openai": {"detector": "yolo-onnx", "lvlm": "openai-lvlm", "segmenter": "langsam", "text_encoder": "blip-text"},
    },
}

# Which adapter serves each ranker choice on a backend (``llm`` is SmolLM2 locally, GPT-4o on openai).
_COMMON_RANKERS = {"semantic": "semantic", "nonhier": "nonhier", "random": "random", "nearest": "nearest",
                   "oracle": "oracle", "vlfm": "vlfm"}
RANKERS: dict[str, dict[str, str]] = {
    "local": {**_COMMON_RANKERS, "llm": "llamacpp-llm", "likelihood": "llamacpp-likelihood",
              "cooccurrence": "llamacpp-cooccurrence", "lgx": "llamacpp-lgx"},
    "openai": {**_COMMON_RANKERS, "llm": "openai-llm"},
}
