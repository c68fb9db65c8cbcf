"""HSG-ON-LLM on a local GGUF model: the paper's ranking question, answered under a JSON grammar.

By default the ranker asks for the top-1 workspace only, as the paper acts on it (its Section 4: "we
deliberately focus on selecting the single most probable workspace"): the answer's opening
``{"ranking": ["`` is part of the prompt and the answer is exactly one unvisited key and its closing ``"]}``.
At temperature 0 (the default) the key is decoded greedily over the allowed answers (``greedy_top1``): at each
step the most likely token among those that spell the beginning of some allowed answer, which is the token
llama.cpp's grammar sampler would pick, and decoding stops as soon as only one key is left, since the rest
of the answer is then forced. That skips the grammar sampler's pass over the whole vocabulary per token and
the evaluation of the forced tokens. At a higher temperature the grammar (``top1_gbnf``) allows exactly one
unvisited key and its closing ``"]}`` and generation stops once the key is complete. With ``max_ranked`` > 1
or None the grammar (from ``prompts.ranking_schema`` over the *unvisited* keys) allows a non-empty list of
known, unvisited workspace keys. Either way every answer parses. Chat models get their GGUF chat
template, base models (no template, e.g. gemma-3-270m) a plain completion prompt with the same
grammar. This module asks and parses; it does not pick models or fall back (a failure raises
``RankerError`` and the agent falls back to the semantic ranker).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp.runtime import (
    PROMPT_MODES,
    Deadline,
    LlamaCppConfig,
    ModelAdapter,
    VocabularyPieces,
    gbnf_literal,
    unvisited_ids,
)

from hsgon_local.ranking import prompts
from hsgon_local.ranking.rankers import nothing_to_rank
from hsgon_local.types import Candidate, Ranking
from hsgon_local.types.interfaces import RankerError

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

_QUOTED = re.compile(r'"([^"]*)"')


class RankingStop(Deadline):
    """The deadline, and stop as soon as the answer repeats a workspace.

    Small models at temperature 0 often loop on one key (``"desk(ws_1)","desk(ws_1)",...``) until
    ``maxItems`` or ``max_tokens``: everything after the first repeat carries no information, so
    generation stops there and the tolerant parser reads the truncated list.
    """

    def __init__(self, timeout_s: float | None, llama: Any, n_prompt: int) -> None:
        super().__init__(timeout_s)
        self.llama, self.n_prompt = llama, n_prompt
        self.repeated = False

    def __call__(self, input_ids: Any, logits: Any) -> bool:
        if self.expired():
            return True
        completion = [int(t) for t in input_ids[self.n_prompt :]]
        text = self.llama.detokenize(completion).decode("utf-8", errors="ignore") if completion else ""
        entries = _QUOTED.findall(text.split("[", 1)[1]) if "[" in text else []
        self.repeated = len(entries) != len(set(entries))
        return self.repeated


class FirstKeyStop(Deadline):
    """The deadline, and stop as soon as the generated text closes the key it opened (the prompt ends with ``["``)."""

    def __init__(self, timeout_s: float | None, llama: Any, n_prompt: int) -> None:
        super().__init__(timeout_s)
        self.llama, self.n_prompt = llama, n_prompt

    def __call__(self, input_ids: Any, logits: Any) -> bool:
        if self.expired():
            return True
        completion = [int(t) for t in input_ids[self.n_prompt :]]
        return b'"' in self.llama.detokenize(completion) if completion else False


TOP1_PREFIX = '{"ranking": ["'  # the answer's opening, given in the prompt: the model writes only the key
TOP1_SUFFIX = '"]}'


def top1_gbnf(keys: Sequence[str]) -> str:
    """Exactly one of ``keys`` then ``"]}`` (what follows ``TOP1_PREFIX``): the top-1 answer, nothing else."""
    if not keys:
        raise ValueError("no key to choose from")
    return f"root ::= key {gbnf_literal(TOP1_SUFFIX)}\nkey ::= " + " | ".join(gbnf_literal(k) for k in keys) + "\n"


def top1_answer(key: str) -> str:
    """The answer record of a top-1 decision, ``{"ranking": ["desk(ws_3)"]}`` (valid JSON whatever the key holds)."""
    return '{"ranking": [' + json.dumps(key, ensure_ascii=False) + "]}"


def greedy_top1(
    keys: Sequence[str],
    pieces: VocabularyPieces,
    logits: np.ndarray,
    step: Callable[[int], np.ndarray],
    max_tokens: int,
    expired: Callable[[], bool] = lambda: False,
) -> tuple[int | None, list[int]]:
    """Greedy decoding of one of ``keys`` followed by ``TOP1_SUFFIX``, given the logits after the prompt.

    Each step takes the most likely token (the lowest id among equals, as llama.cpp's greedy sampler) among
    the tokens whose text continues some allowed answer, exactly the tokens a grammar matching only those
    answers allows, and ``step(token)`` evaluates it for the next logits, only when another choice is left:
    once one key is left the rest is forced, and once the text holds a key and its closing quote that key is
    the answer. Returns (the key's index or None when ``max_tokens`` or the time ran out first, the tokens
    chosen). Raises ValueError when no token of the vocabulary spells how an allowed answer goes on.
    """
    if not keys:
        raise ValueError("no key to choose from")
    answers = [(key + TOP1_SUFFIX).encode("utf-8") for key in keys]
    closed = [len(key.encode("utf-8")) + 1 for key in keys]  # the key and its closing quote
    alive, text, chosen = list(range(len(keys))), b"", []
    while True:
        alive = [i for i in alive if answers[i].startswith(text)]
        done = [i for i in alive if len(text) >= closed[i]]
        if done or len(alive) == 1:
            return (done or alive)[0], chosen
        if len(chosen) >= max_tokens or expired():
            return None, chosen
        if chosen:
            logits = step(chosen[-1])
        allowed = pieces.spelling(answers[i][len(text):] for i in alive)
        if not allowed:
            raise ValueError(f"no token of the vocabulary continues {text!r} towards an allowed key")
        token = allowed[int(np.argmax(np.asarray(logits)[allowed]))]
        chosen.append(token)
        text += pieces.pieces[token]


class PromptedRanker(ModelAdapter):
    """What both llama.cpp workspace rankers share: the question they put to the model."""

    name = "llamacpp-ranker"

    def __init__(self, config: LlamaCppConfig, prompt_style: str = prompts.DEFAULT_PROMPT_STYLE,
                 room_level: bool = True) -> None:
        if prompt_style not in prompts.PROMPT_STYLES:
            raise ValueError(f"prompt_style must be one of {prompts.PROMPT_STYLES}, got {prompt_style!r}")
        super().__init__(config)
        self.prompt_style = prompt_style
        self.room_level = room_level  # the room layer: the dictionary's room level with two rooms or more

    def _question(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> prompts.RankingQuestion:
        return prompts.ranking_question(target, graph, visited, style=self.prompt_style, room_level=self.room_level)


class LlamaCppRanker(PromptedRanker):
    """Ranker: the paper's HSG-ON-LLM query on a local GGUF model.

    ``max_ranked=1`` (default): the top-1 question of the module docstring; the answer record (``raw``)
    is the whole JSON, ``{"ranking": ["desk(ws_3)"]}``. Greedy at temperature 0, hence deterministic.
    Duplicates in the answer are kept once;
    workspaces the model does not name are not appended. Scores are 1 / (rank + 1), as the
    OpenAI ranker's. A llama.cpp failure, a timeout, or an answer with nothing usable raises
    RankerError. With no unvisited workspace it returns an empty Ranking without asking.
    """

    name = "llm"

    def __init__(
        self, config: LlamaCppConfig, max_ranked: int | None = 1, prompt_style: str = prompts.DEFAULT_PROMPT_STYLE,
        room_level: bool = True,
    ) -> None:
        if max_ranked is not None and max_ranked < 1:
            raise ValueError(f"max_ranked must be >= 1 or None, got {max_ranked}")
        super().__init__(config, prompt_style, room_level)
        self.max_ranked = max_ranked

    def schema(self, keys: Sequence[str]) -> dict[str, Any]:
        schema = prompts.ranking_schema(keys)
        schema["properties"]["ranking"]["maxItems"] = min(len(keys), self.max_ranked or len(keys))
        return schema

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        unvisited = unvisited_ids(graph, visited)
        if not unvisited:
            return nothing_to_rank(self.name)
        question = self._question(target, graph, visited)
        start = time.perf_counter()
        answer = self._generate(question)
        seconds = time.perf_counter() - start
        if answer["timed_out"] or (self.config.timeout_s is not None and seconds > self.config.timeout_s):
            raise RankerError(f"llama.cpp ranker: no answer within {self.config.timeout_s:g} s (took {seconds:.2f} s)")
        text = answer["raw"]
        try:
            ranked = question.parse(text)
        except prompts.AnswerParseError as exc:
            raise RankerError(f"llama.cpp ranker: {exc}") from None
        chosen = [ws_id for ws_id in ranked if ws_id in graph.workspaces and ws_id not in visited]
        if not chosen:
            raise RankerError(f"llama.cpp ranker: the answer names no unvisited workspace: {text[:200]!r}")
        candidates = []
        for rank, ws_id in enumerate(chosen):
            node = graph.workspaces[ws_id]
            candidates.append(Candidate(ws_id, node.name, 1.0 / (rank + 1), node.position))
        info = {
            **{k: v for k, v in answer.items() if k != "timed_out"},
            "seconds": seconds,
            "keys_allowed": len(question.keys),
            "model": self.model_name,
        }
        return Ranking(candidates, self.name, info=info)

    def _generate(self, question: prompts.RankingQuestion) -> dict[str, Any]:
        config = self.config
        model = self.runtime  # a missing model file or llama-cpp-python is fatal, not a fallback
        mode = model.prompt_mode(config.chat_format)
        top1 = self.max_ranked == 1 and mode in PROMPT_MODES
        if top1 and config.temperature == 0.0:
            return self._greedy_top1(question, mode)
        return self._grammar_answer(question, mode, top1)

    def _grammar_answer(self, question: prompts.RankingQuestion, mode: str, top1: bool) -> dict[str, Any]:
        """The answer sampled by llama.cpp under the grammar (top-1 or a ranking)."""
        config, model = self.config, self.runtime
        stop: RankingStop | FirstKeyStop | None = None
        cached = 0
        try:
            if top1:
                grammar = runtime.make_gbnf_grammar(top1_gbnf(question.keys))
            else:
                grammar = runtime.make_grammar(self.schema(question.keys))
            with model.lock:
                if mode in PROMPT_MODES:
                    tokens, text = model.render(mode, question.system, question.user, TOP1_PREFIX if top1 else "")
                    if len(tokens) + config.max_tokens > config.n_ctx:
                        raise RankerError(
                            f"llama.cpp ranker: the prompt ({len(tokens)} tokens) plus max_tokens ({config.max_tokens}) "
                            f"exceeds n_ctx ({config.n_ctx})"
                        )
                    static = model.static_length(tokens, text, mode, question.static_end)
                    _, cached = model.prepare(tokens, static, config.prefix_cache)
                    stop = (FirstKeyStop if top1 else RankingStop)(config.timeout_s, model.llama, len(tokens))
                    self._usage.count("requests")
                    out = model.llama.create_completion(
                        tokens,
                        max_tokens=config.max_tokens,
                        temperature=config.temperature,
                        seed=config.seed,
                        repeat_penalty=1.0,
                        grammar=grammar,
                        stopping_criteria=stop,
                    )
                    text = out["choices"][0]["text"]
                    if top1:  # the record is the whole answer, its opening and closing included
                        key, closed, _ = text.partition('"')
                        text = TOP1_PREFIX + key + (TOP1_SUFFIX if closed else "")
                        if not closed and not stop.hit:
                            raise RankerError(f"llama.cpp ranker: the answer stopped before its key was complete: {text!r}")
                else:
                    text, out = self._chat_format_answer(mode, question, grammar)
        except RankerError:
            raise
        except Exception as exc:  # llama.cpp errors come as ValueError/RuntimeError/OSError...: all mean "no answer"
            raise RankerError(f"llama.cpp ranker: {type(exc).__name__}: {exc}") from exc
        usage = out.get("usage") or {}
        prompt_tokens, completion_tokens = int(usage.get("prompt_tokens", 0)), int(usage.get("completion_tokens", 0))
        self._usage.count("prompt_tokens", prompt_tokens)
        self._usage.count("completion_tokens", completion_tokens)
        return {
            "raw": text,
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "cached_prompt_tokens": cached,
            "stopped_on_repeat": bool(isinstance(stop, RankingStop) and stop.repeated),
            "timed_out": bool(stop and stop.hit),
        }

    def _greedy_top1(self, question: prompts.RankingQuestion, mode: str) -> dict[str, Any]:
        """The top-1 question at temperature 0, decoded by ``greedy_top1``: the prompt is evaluated as
        ``create_completion`` would (the same KV reuse, the same batch), so the key is the one the grammar path
        picks; only the tokens after the first that still choose between keys are evaluated."""
        config, model = self.config, self.runtime
        deadline = Deadline(config.timeout_s)
        try:
            with model.lock:
                tokens, text = model.render(mode, question.system, question.user, TOP1_PREFIX)
                if len(tokens) + config.max_tokens > config.n_ctx:
                    raise RankerError(
                        f"llama.cpp ranker: the prompt ({len(tokens)} tokens) plus max_tokens ({config.max_tokens}) "
                        f"exceeds n_ctx ({config.n_ctx})"
                    )
                self._usage.count("requests")
                static = model.static_length(tokens, text, mode, question.static_end)
                _, cached = model.prepare(tokens, static, config.prefix_cache)
                pieces = model.pieces()
                llama = model.llama
                runtime.evaluate_prompt(llama, tokens)

                def step(token: int) -> np.ndarray:
                    llama.eval([token])
                    return runtime.last_logits(llama)

                chosen, generated = greedy_top1(question.keys, pieces, runtime.last_logits(llama), step,
                                                config.max_tokens, deadline.expired)
        except RankerError:
            raise
        except Exception as exc:  # llama.cpp errors come as ValueError/RuntimeError/OSError...: all mean "no answer"
            raise RankerError(f"llama.cpp ranker: {type(exc).__name__}: {exc}") from exc
        partial = b"".join(pieces.pieces[t] for t in generated).decode("utf-8", errors="replace")
        if chosen is None and not deadline.hit:
            raise RankerError(f"llama.cpp ranker: the answer stopped before its key was complete: "
                              f"{TOP1_PREFIX + partial!r}")
        self._usage.count("prompt_tokens", len(tokens))
        self._usage.count("completion_tokens", len(generated))
        return {
            "raw": top1_answer(question.keys[chosen]) if chosen is not None else TOP1_PREFIX + partial,
            "prompt_tokens": len(tokens),
            "completion_tokens": len(generated),
            "cached_prompt_tokens": cached,
            "stopped_on_repeat": False,
            "timed_out": deadline.hit,
        }

    def _chat_format_answer(self, mode: str, question: prompts.RankingQuestion, grammar: Any) -> tuple[str, dict]:
        """A llama-cpp-python chat format by name: its own handler renders (the timeout is checked after)."""
        from llama_cpp import llama_chat_format

        config, model = self.config, self.runtime
        chat = llama_chat_format.get_chat_completion_handler(mode)
        model.forget_prefix()
        self._usage.count("requests")
        out = chat(
            llama=model.llama,
            messages=[{"role": "system", "content": question.system}, {"role": "user", "content": question.user}],
            max_tokens=config.max_tokens,
            temperature=config.temperature,
            seed=config.seed,
            repeat_penalty=1.0,
            grammar=grammar,
        )
        return out["choices"][0]["message"]["content"] or "", out
