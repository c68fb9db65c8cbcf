"""The workspace LVLM on a vision-language GGUF plus its mmproj, through llama.cpp's multimodal (mtmd) code.

``per_object`` (the paper): one query per detection, the frame with only that box drawn in red and
``prompts.workspace_question(label)``. ``batched``: one query per frame, every box drawn and numbered,
one answer per box. With ``workspace_names`` (the default: common household workspaces) a grammar
forces every answer onto one of those names, so any model, even one with random weights, gives a
parseable answer and the batched mode names every box; ``workspace_names=None`` lets the model answer
freely (normalised), as GPT-4o does in the paper. The adapter keeps no answer cache: caching answers
per object instance is the core's job (``hsgon_local.perception.lvlm_cache``).

Families and llama-cpp-python 0.3.36 chat handlers, run for real on random-weight GGUFs built by
``hsgon_local.models.tools.vlm_builder`` (tests/adapters/test_llamacpp_vlm_real.py): ``llava`` (LLaVA-1.5,
``Llava15ChatHandler``), ``qwen2vl`` (Qwen2-VL, ``Qwen25VLChatHandler``), ``smolvlm`` / ``mtmd``
(SmolVLM and any GGUF carrying its own chat template, ``MTMDChatHandler``). The other names map to
their handlers but were never run here. What it refuses, each as a one-line ``VLMFileProblem`` naming
the file and the option: a missing or non-GGUF file, a projector given as the model or a language model
given as the projector, and a projector llama.cpp can't attach to the model (another model's mmproj).
"""

from __future__ import annotations

import ctypes
import json
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any, BinaryIO

from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig, ModelAdapter, make_gbnf_grammar
from hsgon_local.adapters.llamacpp.runtime import gbnf_literal as _literal

from hsgon_local.models.files import check_file
from hsgon_local.ranking import prompts
from hsgon_local.types import Detection, Observation
from hsgon_local.types.errors import UserError

# family -> llama-cpp-python chat handler class (0.3.36). "mtmd" is the generic handler that
# renders the GGUF's own chat template (SmolVLM, Gemma 3, newer conversions).
VLM_FAMILIES = {
    "llava": "Llava15ChatHandler",
    "llava15": "Llava15ChatHandler",
    "llava16": "Llava16ChatHandler",
    "qwen2vl": "Qwen25VLChatHandler",
    "qwen25vl": "Qwen25VLChatHandler",
    "smolvlm": "MTMDChatHandler",
    "moondream": "MoondreamChatHandler",
    "nanollava": "NanoLlavaChatHandler",
    "minicpmv26": "MiniCPMv26ChatHandler",
    "llama3vision": "Llama3VisionAlphaChatHandler",
    "obsidian": "ObsidianChatHandler",
    "mtmd": "MTMDChatHandler",
}
# the projector types (clip.projector_type) a family's handler lays out correctly; absent: any
FAMILY_PROJECTORS = {
    "llava": ("mlp", "mlp_norm", "ldp", "ldpv2"),
    "llava15": ("mlp", "mlp_norm", "ldp", "ldpv2"),
    "llava16": ("mlp", "mlp_norm", "ldp", "ldpv2"),
    "qwen2vl": ("qwen2vl_merger", "qwen2.5vl_merger"),
    "qwen25vl": ("qwen2vl_merger", "qwen2.5vl_merger"),
    "smolvlm": ("idefics3",),
}
VLM_USAGE_KEYS = ("requests", "prompt_tokens", "completion_tokens")
LVLM_MODES = ("per_object", "batched")
# "all": every view mtmd lays an image out in; "overview": only the whole-image view, as SmolVLM runs with image
# splitting off (idefics3 projectors: mtmd always adds 512 px tiles beside the overview; with a 512 px longest edge
# the one tile holds the very pixels of the overview, so the image is encoded twice for nothing)
VLM_VIEWS = ("all", "overview")
OVERVIEW_PROJECTORS = ("idefics3",)
# "full": the paper's question, a request for a short answer and the allowed names; "compact": a short question and no
# list (the grammar alone keeps the answer on an allowed name): a small model's prompt is mostly these words
VLM_PROMPTS = ("full", "compact")

# What the grammar lets an answer be by default: the natural names of the AI2-THOR receptacle types
# that are workspaces in the paper's sense (surfaces and containers objects sit on or in).
DEFAULT_WORKSPACE_NAMES = (
    "countertop", "dining table", "coffee table", "side table", "desk", "shelf", "shelving unit", "cabinet",
    "drawer", "dresser", "sink", "fridge", "microwave", "stove", "toaster", "coffee machine", "sofa", "armchair",
    "chair", "bed", "tv stand", "garbage can", "ottoman", "floor",
)


class VLMFileProblem(UserError, ValueError):
    """A VLM model or projector file that can't be used; the message names it, the option and the fix."""


# ---------------------------------------------------------------- GGUF metadata (header only)

_SCALARS = {0: "<B", 1: "<b", 2: "<H", 3: "<h", 4: "<I", 5: "<i", 6: "<f", 7: "<?", 10: "<Q", 11: "<q", 12: "<d"}
_STRING, _ARRAY = 8, 9


def _read(handle: BinaryIO, fmt: str) -> Any:
    size = struct.calcsize(fmt)
    data = handle.read(size)
    if len(data) != size:
        raise EOFError("truncated GGUF header")
    return struct.unpack(fmt, data)[0]


def _string(handle: BinaryIO) -> str:
    return handle.read(_read(handle, "<Q")).decode("utf-8", errors="replace")


def _value(handle: BinaryIO, kind: int) -> Any:
    if kind == _STRING:
        return _string(handle)
    if kind == _ARRAY:  # arrays (token lists) are skipped: nothing here needs them
        item, count = _read(handle, "<I"), _read(handle, "<Q")
        for _ in range(count):
            _value(handle, item)
        return None
    return _read(handle, _SCALARS[kind])


def gguf_metadata(path: str | Path) -> dict[str, Any]:
    """A GGUF's scalar and string metadata, read from its header without loading tensors."""
    with open(path, "rb") as handle:
        if handle.read(4) != b"GGUF":
            raise ValueError("not a GGUF file")
        _read(handle, "<I")  # version
        _read(handle, "<Q")  # tensor count
        metadata: dict[str, Any] = {}
        for _ in range(_read(handle, "<Q")):
            key = _string(handle)
            value = _value(handle, _read(handle, "<I"))
            if value is not None:
                metadata[key] = value
        return metadata


def check_vlm_files(model_path: str, mmproj_path: str, family: str) -> None:
    """Refuse, before llama.cpp sees them, files that can't be a VLM and its projector."""
    check_file(Path(model_path), "lvlm", "--vlm-model", "gguf")
    if not Path(mmproj_path).exists():
        raise VLMFileProblem(f"--mmproj: vision projector {mmproj_path} does not exist; give the mmproj GGUF that "
                             "was released with --vlm-model")
    check_file(Path(mmproj_path), "mmproj", "--mmproj", "gguf")
    model_arch = gguf_metadata(model_path).get("general.architecture")
    projector = gguf_metadata(mmproj_path)
    if model_arch == "clip":
        raise VLMFileProblem(f"--vlm-model: {model_path} is a vision projector (mmproj), not a language model; give "
                             "it as --mmproj and the VLM's text GGUF as --vlm-model")
    if projector.get("general.architecture", "clip") != "clip":
        raise VLMFileProblem(f"--mmproj: {mmproj_path} is a {projector.get('general.architecture')} language model, "
                             "not a vision projector; give the VLM's mmproj GGUF")
    kind = projector.get("clip.projector_type") or projector.get("clip.vision.projector_type")
    if family in FAMILY_PROJECTORS and kind and kind not in FAMILY_PROJECTORS[family]:
        raise VLMFileProblem(f"--mmproj: {mmproj_path} is a {kind} projector, which --vlm-family {family} does not "
                             f"lay out (it takes {', '.join(FAMILY_PROJECTORS[family])}); pick the family of the model "
                             "(`hsgon models list` says which) or its own mmproj")


def check_overview_projector(mmproj_path: str) -> None:
    """``--vlm-views overview`` lays out only what an idefics3 projector (SmolVLM) gives: refuse any other."""
    projector = gguf_metadata(mmproj_path)
    kind = projector.get("clip.projector_type") or projector.get("clip.vision.projector_type")
    if kind not in OVERVIEW_PROJECTORS:
        raise VLMFileProblem(f"--vlm-views overview: {mmproj_path} is a {kind or 'untyped'} projector; only "
                             f"{', '.join(OVERVIEW_PROJECTORS)} (SmolVLM) projectors have an overview to keep alone; "
                             "use --vlm-views all")


def _mismatch(model_path: str, mmproj_path: str) -> VLMFileProblem:
    model, projector = gguf_metadata(model_path), gguf_metadata(mmproj_path)
    width = model.get(f"{model.get('general.architecture')}.embedding_length")
    out = projector.get("clip.vision.projection_dim")
    sizes = ""
    if width and out and width != out:
        sizes = f" (the model's embeddings are {width} wide, the projector's output {out})"
    return VLMFileProblem(f"--mmproj: llama.cpp could not attach projector {mmproj_path} to --vlm-model "
                          f"{model_path}{sizes}; give the mmproj released with that model")


# ---------------------------------------------------------------- the handler and the adapter


def _silence_mtmd(llama_cpp: Any) -> None:
    """Route mtmd's own log (per-image lines on stderr) through llama-cpp-python's logger, which
    prints only errors unless a Llama is verbose: a robot's log should not grow per query."""
    from llama_cpp import _logger, mtmd_cpp

    mtmd_cpp.mtmd_helper_log_set(_logger.llama_log_callback, None)


class _ImageTokenCap:
    """llama-cpp-python's ``mtmd_cpp`` module as a chat handler sees it, with mtmd's ``image_max_tokens`` set in the
    context parameters the handler asks for (0.3.36's handlers expose no option for it; they read the parameters
    through ``self._mtmd_cpp.mtmd_context_params_default()`` when they attach the projector)."""

    def __init__(self, mtmd_cpp: Any, max_tokens: int) -> None:
        self._inner, self._max_tokens = mtmd_cpp, max_tokens

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def mtmd_context_params_default(self) -> Any:
        params = self._inner.mtmd_context_params_default()
        params.image_max_tokens = self._max_tokens
        return params


class _TextChunk:
    """A text chunk of the overview-only layout: the tokens mtmd wrote, less those that frame the tiles."""

    def __init__(self, tokens: Sequence[int]) -> None:
        self.tokens = (ctypes.c_int32 * len(tokens))(*tokens)


class _OverviewOnly:
    """llama-cpp-python's ``mtmd_cpp`` as a chat handler sees it, with each tokenized prompt laid out as SmolVLM's
    processor does without image splitting: ``<fake_token_around_image><global-img>`` + the overview's embeddings +
    ``<fake_token_around_image>``; the tiles (mtmd's idefics3 layout puts them first, each after
    ``<fake_token_around_image><row_R_col_C>``, rows ended by a line break, then ``\n\n`` before the overview) are
    left out, so they are never encoded. The handler walks the chunks through ``self._mtmd_cpp`` (0.3.36's
    ``MTMDChatHandler.__call__``), which is what this wraps; a layout it does not recognise is refused."""

    def __init__(self, mtmd_cpp: Any) -> None:
        self._inner = mtmd_cpp
        self._views: dict[int, list[Any]] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    @staticmethod
    def _key(chunks: Any) -> int:
        return ctypes.cast(chunks, ctypes.c_void_p).value or 0

    def mtmd_tokenize(self, ctx: Any, chunks: Any, text: Any, bitmaps: Any, n_bitmaps: int) -> int:
        status = self._inner.mtmd_tokenize(ctx, chunks, text, bitmaps, n_bitmaps)
        if status == 0:
            self._views[self._key(chunks)] = overview_layout(self._chunk_list(chunks))
        return status

    def _chunk_list(self, chunks: Any) -> list[tuple[str, Any]]:
        inner, out = self._inner, []
        for i in range(inner.mtmd_input_chunks_size(chunks)):
            chunk = inner.mtmd_input_chunks_get(chunks, i)
            if inner.mtmd_input_chunk_get_type(chunk) == inner.MTMD_INPUT_CHUNK_TYPE_TEXT:
                count = ctypes.c_size_t()
                pointer = inner.mtmd_input_chunk_get_tokens_text(chunk, ctypes.byref(count))
                out.append(("text", [int(pointer[j]) for j in range(count.value)]))
            else:
                out.append(("media", chunk))
        return out

    def mtmd_input_chunks_size(self, chunks: Any) -> int:
        view = self._views.get(self._key(chunks))
        return len(view) if view is not None else self._inner.mtmd_input_chunks_size(chunks)

    def mtmd_input_chunks_get(self, chunks: Any, index: int) -> Any:
        view = self._views.get(self._key(chunks))
        return view[index] if view is not None else self._inner.mtmd_input_chunks_get(chunks, index)

    def mtmd_input_chunk_get_type(self, chunk: Any) -> int:
        if isinstance(chunk, _TextChunk):
            return self._inner.MTMD_INPUT_CHUNK_TYPE_TEXT
        return self._inner.mtmd_input_chunk_get_type(chunk)

    def mtmd_input_chunk_get_tokens_text(self, chunk: Any, count: Any) -> Any:
        if not isinstance(chunk, _TextChunk):
            return self._inner.mtmd_input_chunk_get_tokens_text(chunk, count)
        count._obj.value = len(chunk.tokens)  # count is ctypes.byref(c_size_t()), as the handler passes it
        return chunk.tokens

    def mtmd_input_chunks_free(self, chunks: Any) -> None:
        self._views.pop(self._key(chunks), None)
        self._inner.mtmd_input_chunks_free(chunks)


# the tokens that open an idefics3 overview in mtmd's layout ("\n\n" <fake_token_around_image> <global-img>) and a
# tile (<fake_token_around_image> <row_R_col_C>): the overview keeps its last two, a tile's two go
_OVERVIEW_OPENING, _TILE_OPENING = 3, 2


def overview_layout(chunks: Sequence[tuple[str, Any]]) -> list[Any]:
    """The chunks of one prompt with its image's tiles left out (see ``_OverviewOnly``): ``chunks`` are
    ``("text", tokens)`` and ``("media", chunk)`` in mtmd's order; text comes back as ``_TextChunk``. A prompt with no
    tiles comes back as it was; anything but one image of tiles followed by its overview is refused."""
    media = [i for i, (kind, _) in enumerate(chunks) if kind == "media"]
    if len(media) <= 1:
        return [_TextChunk(v) if kind == "text" else v for kind, v in chunks]
    first, overview = media[0], media[-1]
    before, opening = chunks[first - 1], chunks[overview - 1]
    if (first == 0 or before[0] != "text" or len(before[1]) < _TILE_OPENING or opening[0] != "text"
            or len(opening[1]) < _OVERVIEW_OPENING or opening[1][-2] != before[1][-_TILE_OPENING]):
        raise VLMFileProblem("--vlm-views overview: the projector's image layout is not SmolVLM's tiles followed by "
                             "an overview; use --vlm-views all")
    head = [_TextChunk(v) if kind == "text" else v for kind, v in chunks[: first - 1]]
    tail = [_TextChunk(v) if kind == "text" else v for kind, v in chunks[overview + 1:]]
    joined = list(before[1][:-_TILE_OPENING]) + list(opening[1][-2:])
    return [*head, _TextChunk(joined), chunks[overview][1], *tail]


def make_chat_handler(family: str, mmproj_path: str, image_max_tokens: int | None = None,
                      views: str = "all") -> Any:
    """The multimodal chat handler for a model family (tests replace this with a fake); ``image_max_tokens`` caps the
    image tokens of models with a dynamic resolution (Qwen2-VL: the image is scaled down to fit; None: the model's
    own limit)."""
    if family not in VLM_FAMILIES:
        raise ValueError(f"unknown VLM family {family!r}; known: {', '.join(sorted(VLM_FAMILIES))}")
    llama_cpp = runtime.import_llama_cpp()
    from llama_cpp import llama_chat_format

    handler_class = getattr(llama_chat_format, VLM_FAMILIES[family], None)
    if handler_class is None:
        raise ValueError(f"this llama-cpp-python has no {VLM_FAMILIES[family]} (family {family!r})")
    if not Path(mmproj_path).is_file():
        raise VLMFileProblem(f"--mmproj: vision projector {mmproj_path} does not exist; give the mmproj GGUF that "
                             "was released with --vlm-model")
    _silence_mtmd(llama_cpp)
    handler = handler_class(clip_model_path=str(mmproj_path), verbose=False)
    if image_max_tokens is not None:
        handler._mtmd_cpp = _ImageTokenCap(handler._mtmd_cpp, image_max_tokens)
    if views == "overview":
        handler._mtmd_cpp = _OverviewOnly(handler._mtmd_cpp)
    return handler


def attach_projector(handler: Any, llama: Any, model_path: str, mmproj_path: str) -> None:
    """Load the projector against the model now, so a wrong one fails at load with a one-line error
    rather than inside the first query (the handlers otherwise load it lazily, on first use)."""
    init = getattr(handler, "_init_mtmd_context", None)
    if init is None:
        return
    try:
        init(llama)
    except ValueError:
        raise _mismatch(model_path, mmproj_path) from None


# The choice grammars are written in GBNF rather than derived from a JSON schema: llama.cpp's schema
# grammars allow up to ~20 whitespace characters at every separator, which a weak (or random) model
# fills until max_tokens cuts the JSON off; these accept exactly one JSON text and nothing else.


def workspace_choice_gbnf(names: Sequence[str]) -> str:
    """Exactly one JSON string out of ``names``: ``"countertop"``."""
    return "root ::= name\nname ::= " + " | ".join(_literal(json.dumps(n)) for n in names) + "\n"


def batched_choice_gbnf(count: int, names: Sequence[str]) -> str:
    """Exactly ``{"1": "<name>", ..., "<count>": "<name>"}``: every box named, in order."""
    pairs = ' ", " '.join(f"{_literal(json.dumps(str(i + 1)) + ': ')} name" for i in range(count))
    return f'root ::= "{{" {pairs} "}}"\n' + workspace_choice_gbnf(names).split("\n", 1)[1]


def choices_sentence(names: Sequence[str]) -> str:
    return " Choose from: " + ", ".join(names) + "."


def compact_question(label: str) -> str:
    """The per-object question of ``prompt="compact"`` (the grammar gives the answer its form and its names)."""
    return f"Workspace of the {label} in the red box?"


def compact_batched_question(labels: Sequence[str]) -> str:
    numbered = ", ".join(f"{i + 1}: {label}" for i, label in enumerate(labels))
    return f"Workspace of each object in the numbered red boxes ({numbered})?"


class LlamaCppWorkspaceLVLM(ModelAdapter):
    """WorkspaceLVLM: ``infer(observation, detections) -> {detection index: workspace name}``.

    ``mode="batched"`` (default): one query per frame names all its boxes (numbered in the image, answered as
    one JSON object under the grammar); ``"per_object"``: the paper's one query per box, each encoding the
    image again (N boxes cost N queries: benchmarks/reports/vlm_cost.md).

    Answers that are empty after normalisation are left out. Images need room in the context
    (LLaVA-1.5: 576 tokens per image; Qwen-VL: by size; SmolVLM: 64 per 512 px tile plus a global
    view): give the config an ``n_ctx`` of 4096 or more.
    """

    name = "llamacpp-vlm"

    def __init__(
        self,
        config: LlamaCppConfig,
        mmproj_path: str,
        family: str = "llava",
        mode: str = "batched",
        max_answer_tokens: int = 16,
        workspace_names: Sequence[str] | None = DEFAULT_WORKSPACE_NAMES,
        image_max_tokens: int | None = None,
        views: str = "all",
        prompt: str = "full",
    ) -> None:
        if prompt not in VLM_PROMPTS:
            raise ValueError(f"prompt must be one of {', '.join(VLM_PROMPTS)}, got {prompt!r}")
        if prompt == "compact" and workspace_names is None:
            raise ValueError("prompt='compact' needs workspace_names: only the grammar says what an answer may be")
        if views not in VLM_VIEWS:
            raise ValueError(f"views must be one of {', '.join(VLM_VIEWS)}, got {views!r}")
        if image_max_tokens is not None and image_max_tokens < 1:
            raise ValueError(f"image_max_tokens must be >= 1 or None, got {image_max_tokens}")
        if mode not in LVLM_MODES:
            raise ValueError(f"mode must be 'per_object' or 'batched', got {mode!r}")
        if family not in VLM_FAMILIES:
            raise ValueError(f"unknown VLM family {family!r}; known: {', '.join(sorted(VLM_FAMILIES))}")
        # names as the answers are normalised ("The Countertop" -> "countertop"), so a parsed answer matches one
        names = None if workspace_names is None else [prompts.normalise_workspace_name(n) for n in workspace_names]
        if names is not None and (not names or any(not n for n in names) or len(set(names)) != len(names)):
            raise ValueError(f"workspace_names must be distinct non-empty names, got {workspace_names!r}")
        super().__init__(config, VLM_USAGE_KEYS)
        self.mmproj_path = str(mmproj_path)
        self.family = family
        self.mode = mode
        self.max_answer_tokens = max_answer_tokens
        self.workspace_names = tuple(names) if names is not None else None
        self.image_max_tokens = image_max_tokens
        self.views = views
        self.prompt = prompt

    def _load(self) -> Any:
        check_vlm_files(self.config.model_path, self.mmproj_path, self.family)
        if self.views != "all":
            check_overview_projector(self.mmproj_path)
        if self.image_max_tokens is None and self.views == "all":  # tests' fakes take the two arguments real ones need
            handler = make_chat_handler(self.family, self.mmproj_path)
        else:
            handler = make_chat_handler(self.family, self.mmproj_path, self.image_max_tokens, self.views)
        llama = runtime.load_llama(self.config, chat_handler=handler)
        attach_projector(handler, llama, self.config.model_path, self.mmproj_path)
        return llama

    def close(self) -> None:
        """Free the model, its context and the projector now (a robot switching models should not wait for GC)."""
        if self._runtime is not None:
            close = getattr(self._runtime.llama, "close", None)
            if close is not None:
                close()
            self._runtime = None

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
            model.forget_prefix()  # the handler cleared and refilled the KV cache itself
        usage = out.get("usage") or {}
        self._usage.count("prompt_tokens", int(usage.get("prompt_tokens", 0)))
        self._usage.count("completion_tokens", int(usage.get("completion_tokens", 0)))
        return out["choices"][0]["message"].get("content") or ""

    def _ask_one(self, observation: Observation, detection: Detection) -> str:
        image = prompts.draw_boxes(observation.rgb, [detection.box])
        question = prompts.workspace_question(detection.label)
        if self.workspace_names is None:
            return prompts.normalise_workspace_name(self._chat(question, image))
        grammar = make_gbnf_grammar(workspace_choice_gbnf(self.workspace_names))
        if self.prompt == "compact":
            question = compact_question(detection.label)
        else:
            question += choices_sentence(self.workspace_names)
        text = self._chat(question, image, grammar=grammar, max_tokens=self._choice_tokens())
        return self._parse_choice(text)

    def _ask_batched(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        image = prompts.draw_boxes(observation.rgb, [d.box for d in detections], numbered=True)
        question = prompts.batched_workspace_question([d.label for d in detections])
        if self.workspace_names is None:
            grammar = runtime.make_grammar(prompts.batched_workspace_schema(len(detections)))
            per_box = self.max_answer_tokens
        else:
            grammar = make_gbnf_grammar(batched_choice_gbnf(len(detections), self.workspace_names))
            per_box = self._choice_tokens()
            if self.prompt == "compact":
                question = compact_batched_question([d.label for d in detections])
            else:
                question += choices_sentence(self.workspace_names)
        # per box: the name, its key, quotes and separators, a byte per token at worst
        text = self._chat(question, image, grammar=grammar, max_tokens=(per_box + 8) * len(detections) + 8)
        try:
            answers = prompts.parse_batched_answer(text, len(detections))
        except prompts.AnswerParseError:
            return {}
        if self.workspace_names is not None:
            answers = {i: name for i, name in answers.items() if name in self.workspace_names}
        return answers

    def _choice_tokens(self) -> int:
        """Room for the longest name under the grammar (a byte per token at worst) plus its quotes."""
        return max(self.max_answer_tokens, max(len(n.encode()) for n in self.workspace_names or ("",)) + 4)

    def _parse_choice(self, text: str) -> str:
        try:
            answer = json.loads(text)
        except ValueError:  # cut off by max_tokens or the timeout, or a handler that ignored the grammar
            answer = text
        name = prompts.normalise_workspace_name(answer) if isinstance(answer, str) else ""
        return name if name in (self.workspace_names or ()) else ""
