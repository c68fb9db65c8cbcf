"""The workspace LVLM on a LLaVA / Qwen-VL style GGUF plus its mmproj, through llama.cpp.

``per_object`` (the paper): one query per detection, the frame with only that box drawn in red and
``prompts.workspace_question(label)``; the free answer is normalised. ``batched``: one query per
frame, every box drawn and numbered, the answer constrained by a grammar from
``prompts.batched_workspace_schema``. The adapter keeps no answer cache: caching answers per
object instance is the core's job (it serves every LVLM alike).

Tested only with a FAKE at the ``llama_cpp.Llama`` / chat-handler boundary: no vision-language GGUF
with its mmproj can be had offline here. Whether a given VLM answers well, or a given handler
class loads a given mmproj, is not tested.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig, ModelAdapter

from hsgon_local import prompts
from hsgon_local.types import Detection, Observation

# family -> llama-cpp-python chat handler class (0.3.36). "mtmd" is the generic handler that
# renders the GGUF's own chat template (SmolVLM, Gemma 3, newer Qwen-VL conversions).
VLM_FAMILIES = {
    "llava": "Llava15ChatHandler",
    "llava15": "Llava15ChatHandler",
    "llava16": "Llava16ChatHandler",
    "qwen2vl": "Qwen25VLChatHandler",
    "qwen25vl": "Qwen25VLChatHandler",
    "moondream": "MoondreamChatHandler",
    "nanollava": "NanoLlavaChatHandler",
    "minicpmv26": "MiniCPMv26ChatHandler",
    "llama3vision": "Llama3VisionAlphaChatHandler",
    "obsidian": "ObsidianChatHandler",
    "mtmd": "MTMDChatHandler",
}
VLM_USAGE_KEYS = ("requests", "prompt_tokens", "completion_tokens")
LVLM_MODES = ("per_object", "batched")


def make_chat_handler(family: str, mmproj_path: str) -> Any:
    """The multimodal chat handler for a model family (tests replace this with a fake)."""
    if family not in VLM_FAMILIES:
        raise ValueError(f"unknown VLM family {family!r}; known: {', '.join(sorted(VLM_FAMILIES))}")
    runtime.import_llama_cpp()
    from llama_cpp import llama_chat_format

    handler_class = getattr(llama_chat_format, VLM_FAMILIES[family], None)
    if handler_class is None:
        raise ValueError(f"this llama-cpp-python has no {VLM_FAMILIES[family]} (family {family!r})")
    if not Path(mmproj_path).is_file():
        raise FileNotFoundError(f"mmproj (vision projector) GGUF not found: {mmproj_path}")
    return handler_class(clip_model_path=str(mmproj_path), verbose=False)


class LlamaCppWorkspaceLVLM(ModelAdapter):
    """WorkspaceLVLM: ``infer(observation, detections) -> {detection index: workspace name}``.

    Answers that are empty after normalisation are left out. Images need room in the context
    (LLaVA-1.5: 576 tokens per image; Qwen-VL: by size): give the config an ``n_ctx`` of 4096 or more.
    """

    name = "llamacpp-vlm"

    def __init__(
        self,
        config: LlamaCppConfig,
        mmproj_path: str,
        family: str = "llava",
        mode: str = "per_object",
        max_answer_tokens: int = 16,
    ) -> None:
        if mode not in LVLM_MODES:
            raise ValueError(f"mode must be 'per_object' or 'batched', got {mode!r}")
        if family not in VLM_FAMILIES:
            raise ValueError(f"unknown VLM family {family!r}; known: {', '.join(sorted(VLM_FAMILIES))}")
        super().__init__(config, VLM_USAGE_KEYS)
        self.mmproj_path = str(mmproj_path)
        self.family = family
        self.mode = mode
        self.max_answer_tokens = max_answer_tokens

    def _load(self) -> Any:
        return runtime.load_llama(self.config, chat_handler=make_chat_handler(self.family, self.mmproj_path))

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        if not detections:
            return {}
        if self.mode == "batched":
            return self._ask_batched(observation, detections)
        answers = {index: self._ask_one(observation, detection) for index, detection in enumerate(detections)}
        return {index: name for index, name in answers.items() if name}

    def _chat(self, text: str, image: Any, grammar: Any = None, max_tokens: int | None = None) -> str:
        messages = [
            {
                "role": "user",
                "content": [
                    {"type": "image_url", "image_url": {"url": prompts.png_data_url(image)}},
                    {"type": "text", "text": text},
                ],
            }
        ]
        model = self.runtime
        with model.lock:
            self._usage.count("requests")
            out = model.llama.create_chat_completion(
                messages=messages,
                temperature=self.config.temperature,
                seed=self.config.seed,
                max_tokens=max_tokens or self.max_answer_tokens,
                repeat_penalty=1.0,
                grammar=grammar,
            )
        usage = out.get("usage") or {}
        self._usage.count("prompt_tokens", int(usage.get("prompt_tokens", 0)))
        self._usage.count("completion_tokens", int(usage.get("completion_tokens", 0)))
        return out["choices"][0]["message"].get("content") or ""

    def _ask_one(self, observation: Observation, detection: Detection) -> str:
        image = prompts.draw_boxes(observation.rgb, [detection.box])
        return prompts.normalise_workspace_name(self._chat(prompts.workspace_question(detection.label), image))

    def _ask_batched(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        image = prompts.draw_boxes(observation.rgb, [d.box for d in detections], numbered=True)
        grammar = runtime.make_grammar(prompts.batched_workspace_schema(len(detections)))
        text = self._chat(
            prompts.batched_workspace_question([d.label for d in detections]),
            image,
            grammar=grammar,
            max_tokens=self.max_answer_tokens * len(detections) + 8,
        )
        try:
            return prompts.parse_batched_answer(text, len(detections))
        except prompts.AnswerParseError:
            return {}
