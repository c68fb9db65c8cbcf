"""One GGUF model in llama.cpp, owned by one adapter: loading, prompt rendering, the KV-cache policy.

Every adapter instance (ranker, likelihood ranker, VLM) owns its own ``llama_cpp.Llama``, hence its
own context and KV cache: one ranker's ``reset()`` never clears another's cache, and two adapters on
the same file never see each other's prompts. The weights are memory-mapped (llama.cpp's default),
so two instances on one file share the file's pages; only the contexts are per instance.

Model files come from the caller as paths; this module does not look for models (names resolve
through ``hsgon_local.models.registry`` in the run configuration). ``llama_cpp`` is imported lazily; its
absence raises ``MissingDependencyError`` naming the ``llamacpp`` extra.

Prompts are rendered here, not by ``create_chat_completion``: for chat models the GGUF's own chat
template is rendered with llama-cpp-python's ``Jinja2ChatFormatter`` (what ``create_chat_completion``
does for such a model) and sent with ``create_completion``. That gives a real timeout (a stopping
criterion checked after every token), the exact prompt tokens (shared byte for byte by the two
rankers), and control over what a decision reuses of the KV cache (``LlamaCppConfig.prefix_cache``).
"""

from __future__ import annotations

import ctypes
import json
import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hsgon_local.types.errors import MissingDependencyError, import_extra
from hsgon_local.types.interfaces import RankerError

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

COMPLETION_SUFFIX = "\n\nAnswer: "  # base models: system line, user prompt, then this
PROMPT_MODES = ("template", "completion")  # besides None (auto) and llama-cpp-python format names
PREFIX_CACHE_POLICIES = ("static", "longest", "static+longest", "off")

__all__ = ["LlamaCppConfig", "LlamaRuntime", "MissingDependencyError", "create_llama", "gbnf_literal", "import_llama_cpp",
           "make_gbnf_grammar", "make_grammar"]


def import_llama_cpp() -> Any:
    # llama.cpp's OpenMP threads spin while waiting; on a 2-core robot sharing its CPU that made a handful of
    # single decisions many times slower here (observed and stopped, not benchmarked). PASSIVE waits sleep; a
    # user's own setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return import_extra("llama_cpp", "llamacpp", "the local LLM backend", package="llama-cpp-python")


@dataclass(frozen=True)
class LlamaCppConfig:
    """One GGUF model file and how to run it.

    ``chat_format``: None = auto (the GGUF's chat template when it has one, else a plain
    completion prompt); ``"template"`` / ``"completion"`` force either; any other string is a
    llama-cpp-python chat format name (``"chatml"``, ``"gemma"``, ...). ``timeout_s``: a
    decision that takes longer raises RankerError (None: no limit).

    ``prefix_cache``: what a decision reuses of the KV cache left by the one before.
    llama.cpp's arithmetic is not batch-invariant (the same tokens evaluated alone or inside a
    larger batch get log-probabilities that differ by up to ~0.1 here), so reusing "whatever
    the last prompt shared" makes an answer depend on what was asked before. ``"static"`` (default)
    reuses only the fixed instruction text before the graph, always evaluated on its own, so a
    prompt's answer is the same whatever came before; ``"longest"`` reuses the longest common
    prefix (faster within an episode when the graph grows at the end; near-ties may flip by
    rounding); ``"off"`` evaluates every prompt whole.
    """

    model_path: str
    n_threads: int = 2
    n_ctx: int = 2048
    n_batch: int = 512
    seed: int = 0
    temperature: float = 0.0
    max_tokens: int = 128
    chat_format: str | None = None
    timeout_s: float | None = 30.0
    prefix_cache: str = "static"

    def __post_init__(self) -> None:
        if self.prefix_cache not in PREFIX_CACHE_POLICIES:
            raise ValueError(f"prefix_cache must be one of {PREFIX_CACHE_POLICIES}, got {self.prefix_cache!r}")
        if self.n_threads < 1 or self.n_ctx < 64 or self.n_batch < 1:
            raise ValueError(f"n_threads >= 1, n_ctx >= 64 and n_batch >= 1 needed, got {self}")


def create_llama(model_path: str, **kwargs: Any) -> Any:
    """The one place a ``llama_cpp.Llama`` is constructed (tests replace this with a fake)."""
    llama_cpp = import_llama_cpp()
    if not Path(model_path).is_file():
        raise FileNotFoundError(f"GGUF model not found: {model_path}")
    return llama_cpp.Llama(model_path=str(model_path), verbose=False, **kwargs)


def make_grammar(schema: dict[str, Any]) -> Any:
    """A llama.cpp grammar accepting exactly the JSON the schema describes (tests replace this)."""
    llama_cpp = import_llama_cpp()
    return llama_cpp.LlamaGrammar.from_json_schema(json.dumps(schema), verbose=False)


def make_gbnf_grammar(text: str) -> Any:
    """A llama.cpp grammar from GBNF text (tests replace this)."""
    llama_cpp = import_llama_cpp()
    return llama_cpp.LlamaGrammar.from_string(text, verbose=False)


def token_pieces(llama: Any) -> list[bytes]:
    """Each token's text as llama.cpp's grammar matches it (``token_to_piece`` with special tokens by their
    text, no space stripped); ``b""`` for end-of-generation tokens, which no answer contains (tests replace this)."""
    llama_cpp = import_llama_cpp()
    vocab, size = llama._model.vocab, 256
    buffer = ctypes.create_string_buffer(size)
    pieces = []
    for token in range(llama.n_vocab()):
        if llama_cpp.llama_vocab_is_eog(vocab, token):
            pieces.append(b"")
            continue
        n = llama_cpp.llama_token_to_piece(vocab, token, buffer, size, 0, True)
        if n < 0:  # longer than the buffer: -n is its length
            buffer, size = ctypes.create_string_buffer(-n), -n
            n = llama_cpp.llama_token_to_piece(vocab, token, buffer, size, 0, True)
        pieces.append(buffer.raw[:n])
    return pieces


def last_logits(llama: Any) -> np.ndarray:
    """The logits after the last evaluated token (a view into llama.cpp's buffer: read it before the next
    evaluation; tests replace this)."""
    llama_cpp = import_llama_cpp()
    return np.ctypeslib.as_array(llama_cpp.llama_get_logits_ith(llama.ctx, -1), shape=(llama.n_vocab(),))


class VocabularyPieces:
    """Which tokens spell the beginning of a given text: the model's token texts, indexed by text.

    A token counts when its text is non-empty and does not start with a NUL byte (llama.cpp's grammar rejects
    those), so the tokens offered for a text are the ones a grammar matching exactly that text would allow.
    """

    def __init__(self, pieces: Sequence[bytes]) -> None:
        self.pieces = list(pieces)
        tokens_of: dict[bytes, list[int]] = {}
        for token, piece in enumerate(self.pieces):
            if piece and piece[0] != 0:
                tokens_of.setdefault(piece, []).append(token)
        self.tokens_of = {piece: tuple(tokens) for piece, tokens in tokens_of.items()}
        self.longest = max((len(p) for p in self.tokens_of), default=0)

    def spelling(self, texts: Iterable[bytes]) -> list[int]:
        """Every token (ascending id) whose text is a prefix of one of ``texts``."""
        found: set[int] = set()
        for text in texts:
            for end in range(1, min(len(text), self.longest) + 1):
                found.update(self.tokens_of.get(text[:end], ()))
        return sorted(found)


def evaluate_prompt(llama: Any, tokens: Sequence[int]) -> int:
    """Evaluate a prompt as llama-cpp-python's ``generate`` does before sampling (0.3.36): keep the longest prefix
    the KV cache shares with it, but at least one token short of the whole, and evaluate the rest in one call; so
    the logits are the ones ``create_completion`` would sample from. Returns how many tokens were kept."""
    tokens = [int(t) for t in tokens]
    keep = min(cached_prefix(llama, tokens), len(tokens) - 1) if llama.n_tokens > 0 else 0
    if keep > 0 and llama._ctx.kv_cache_seq_rm(-1, keep, -1):
        llama.n_tokens = keep
    else:
        llama.reset()
        keep = 0
    llama.eval(tokens[keep:])
    return keep


def gbnf_literal(text: str) -> str:
    """A GBNF string literal matching exactly ``text`` (JSON's escapes are GBNF's)."""
    return json.dumps(text)


def load_llama(config: LlamaCppConfig, **extra: Any) -> Any:
    """A new Llama for one adapter. ``logits_all`` stays False: the likelihood ranker reads the logits
    it needs straight from the context; logits_all=True would copy vocabulary-sized rows for every
    prompt token (2 GiB for gemma's 262k vocabulary at n_ctx 2048)."""
    return create_llama(
        config.model_path,
        n_ctx=config.n_ctx,
        n_batch=config.n_batch,
        n_threads=config.n_threads,
        n_threads_batch=config.n_threads,  # llama-cpp-python's default is every core
        seed=config.seed,
        **extra,
    )


def cached_prefix(llama: Any, tokens: Sequence[int]) -> int:
    """How many leading prompt tokens are already in the context's KV cache."""
    input_ids, n_tokens = getattr(llama, "input_ids", None), getattr(llama, "n_tokens", None)
    if input_ids is None or not isinstance(n_tokens, int):
        return 0
    done = 0
    for have, want in zip(list(input_ids[:n_tokens]), tokens, strict=False):
        if int(have) != int(want):
            break
        done += 1
    return done


class LlamaRuntime:
    """One adapter's Llama, the lock that serialises its use, and the prompt rendering for it."""

    def __init__(self, llama: Any) -> None:
        self.llama = llama
        self.lock = threading.RLock()
        self._formatter: Any = None
        self._static: tuple[int, ...] | None = None  # the static prefix, when the KV cache holds it evaluated alone
        self._pieces: VocabularyPieces | None = None

    def pieces(self) -> VocabularyPieces:
        """The model's token texts (read once: ~0.1 CPU-s for a 49k vocabulary)."""
        if self._pieces is None:
            self._pieces = VocabularyPieces(token_pieces(self.llama))
        return self._pieces

    def static_length(self, tokens: Sequence[int], text: str, mode: str, static_end: str) -> int:
        """How many leading tokens of a rendered prompt belong to its fixed part (up to ``static_end``)."""
        end = text.find(static_end) if static_end else -1
        if end < 0:
            return 0
        head = text[: end + len(static_end)].encode("utf-8")
        head_tokens = self.llama.tokenize(head, add_bos=mode == "completion", special=mode == "template")
        n = 0
        for a, b in zip(head_tokens, tokens, strict=False):
            if int(a) != int(b):
                break
            n += 1
        return max(0, min(n - 1, len(tokens) - 1))  # the boundary token may merge with what follows

    def prepare(self, tokens: Sequence[int], static: int, policy: str) -> tuple[int, int]:
        """Set the KV cache up for evaluating ``tokens`` under a prefix-cache policy.

        Returns (kept, reused): how many leading tokens the KV cache now holds, and how many of
        those were there already. The caller (or create_completion, whose own longest-prefix
        match then finds exactly the kept ones) evaluates the rest in one go.
        """
        llama = self.llama
        tokens = [int(t) for t in tokens]
        if policy == "longest":
            self._static = None
            kept = min(cached_prefix(llama, tokens), len(tokens) - 1)
            return kept, kept
        if policy == "off" or static <= 0:
            self._static = None
            llama.reset()
            return 0, 0
        head = tuple(tokens[:static])
        reused = static
        if self._static != head or cached_prefix(llama, head) < static:
            llama.reset()
            llama.eval(list(head))
            self._static = head
            reused = 0
        if policy == "static+longest" and reused:
            kept = max(static, min(cached_prefix(llama, tokens), len(tokens) - 1))
            return kept, kept
        llama.n_tokens = static
        return static, reused

    def forget_prefix(self) -> None:
        """Something else used the context: the static prefix can no longer be trusted."""
        self._static = None

    def reset(self) -> None:
        """Forget what the KV cache holds, but for a static prefix evaluated on its own (``prepare``): the same
        tokens evaluated alone again would give the same entries, so they are kept."""
        with self.lock:
            if self._static is not None and cached_prefix(self.llama, self._static) == len(self._static):
                self.llama.n_tokens = len(self._static)  # what follows is dropped by the next evaluation
            else:
                self.llama.reset()
                self._static = None

    def prompt_mode(self, chat_format: str | None) -> str:
        if chat_format in (None, "auto"):
            return "template" if self.chat_template() else "completion"
        if chat_format == "template" and not self.chat_template():
            raise ValueError("chat_format='template' but the GGUF has no tokenizer.chat_template")
        return chat_format

    def chat_template(self) -> str | None:
        """The GGUF's own chat template (``tokenizer.chat_template`` metadata), or None."""
        template = (getattr(self.llama, "metadata", None) or {}).get("tokenizer.chat_template")
        return template if isinstance(template, str) and template.strip() else None

    def _token_text(self, token: int) -> str:
        if token is None or token < 0:
            return ""
        return self.llama.detokenize([token], special=True).decode("utf-8", errors="ignore")

    def render(self, mode: str, system: str, user: str, answer_prefix: str = "") -> tuple[list[int], str]:
        """Prompt tokens and text for ``template`` or ``completion`` mode, ending with ``answer_prefix``."""
        if mode == "template":
            if self._formatter is None:
                from llama_cpp.llama_chat_format import Jinja2ChatFormatter

                self._formatter = Jinja2ChatFormatter(
                    template=self.chat_template() or "",
                    eos_token=self._token_text(self.llama.token_eos()),
                    bos_token=self._token_text(self.llama.token_bos()),
                )
            messages = [{"role": "system", "content": system}, {"role": "user", "content": user}]
            text = self._formatter(messages=messages).prompt + answer_prefix
            # as llama-cpp-python's chat handler does: the template writes any BOS itself
            return self.llama.tokenize(text.encode("utf-8"), add_bos=False, special=True), text
        if mode == "completion":
            text = f"{system}\n\n{user}{COMPLETION_SUFFIX}{answer_prefix}"
            return self.llama.tokenize(text.encode("utf-8"), add_bos=True, special=False), text
        raise ValueError(f"not a rendered prompt mode: {mode!r}")


class Deadline:
    """A stopping criterion: stop generating once the decision's time is up."""

    def __init__(self, timeout_s: float | None) -> None:
        self.deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self.hit = False

    def expired(self) -> bool:
        self.hit = self.hit or (self.deadline is not None and time.monotonic() > self.deadline)
        return self.hit

    def __call__(self, input_ids: Any, logits: Any) -> bool:
        return self.expired()


def deadline_check(timeout_s: float | None, who: str) -> Callable[[], None]:
    """A check to call between evaluations: raises ``RankerError`` ("WHO: no answer within T s") once the
    decision's ``timeout_s``, counted from this call, is up."""
    deadline = Deadline(timeout_s)

    def check() -> None:
        if deadline.expired():
            raise RankerError(f"{who}: no answer within {timeout_s:g} s")

    return check


USAGE_KEYS = ("requests", "prompt_tokens", "completion_tokens")


class Usage:
    """Counters an adapter reports through ``pop_usage``."""

    def __init__(self, keys: Sequence[str] = USAGE_KEYS) -> None:
        self._keys = tuple(keys)
        self._usage = dict.fromkeys(self._keys, 0.0)

    def count(self, key: str, amount: float = 1.0) -> None:
        self._usage[key] = self._usage.get(key, 0.0) + amount

    def pop(self) -> dict[str, float]:
        usage, self._usage = self._usage, dict.fromkeys(self._keys, 0.0)
        return usage


class ModelAdapter:
    """What every llama.cpp adapter shares: its config, its own Llama (loaded on first use), usage."""

    def __init__(self, config: LlamaCppConfig, usage_keys: Sequence[str] = USAGE_KEYS) -> None:
        self.config = config
        self._usage = Usage(usage_keys)
        self._runtime: LlamaRuntime | None = None

    def _load(self) -> Any:
        return load_llama(self.config)

    @property
    def runtime(self) -> LlamaRuntime:
        """This adapter's model; a missing file or llama-cpp-python raises here (fatal, not a fallback)."""
        if self._runtime is None:
            self._runtime = LlamaRuntime(self._load())
        return self._runtime

    @property
    def model_name(self) -> str:
        return Path(self.config.model_path).name

    def pop_usage(self) -> dict[str, float]:
        return self._usage.pop()

    def reset(self, seed: int = 0) -> None:
        """Forget this adapter's KV cache (the agent calls this at an episode's start, so that with
        ``prefix_cache="longest"`` an episode's answers do not depend on the episodes before it)."""
        if self._runtime is not None:
            self._runtime.reset()


def unvisited_ids(graph: HierarchicalSceneGraph, visited: set[str]) -> list[str]:
    return [ws_id for ws_id in graph.workspaces if ws_id not in visited]
