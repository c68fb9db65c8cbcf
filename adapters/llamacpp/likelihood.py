"""The likelihood ranker (beyond the paper): each unvisited workspace scored by the model's
log-probability of naming it first, read from one prompt evaluation and a token trie; no generation.

Also the calibrated variant (``calibration="pmi"``): each workspace's score minus the model's
log-probability of naming it first when the question holds no target (pointwise mutual
information), which removes a small model's blind preference for some names or the first key.
This module scores; it does not choose models or fall back (failures raise ``RankerError``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp.batch import SequenceContext, logprobs_of
from hsgon_local.adapters.llamacpp.ranker import PromptedRanker
from hsgon_local.adapters.llamacpp.runtime import (
    PROMPT_MODES,
    LlamaCppConfig,
    LlamaRuntime,
    ModelAdapter,
    cached_prefix,
    deadline_check,
    unvisited_ids,
)

from hsgon_local.ranking import prompts
from hsgon_local.ranking.rankers import id_order, nothing_to_rank, open_room_names, sort_candidates
from hsgon_local.types import Candidate, Ranking
from hsgon_local.types.interfaces import RankerError

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

# The answer opening the likelihood ranker scores from: the ranking prompt asks for
# {"ranking": [...]}, so the first entry is what follows this.
ANSWER_PREFIX = '{"ranking": ["'
CALIBRATIONS = ("none", "pmi")
NO_TARGET = "anything"  # the target word of the calibration question (a content-free target)


def distinguishing_lengths(continuations: Sequence[Sequence[int]]) -> list[int]:
    """For each token sequence, the length of its shortest prefix no other sequence starts with
    (its whole length when it is a prefix of another, or a duplicate)."""
    lengths = []
    for i, c in enumerate(continuations):
        others = [o for k, o in enumerate(continuations) if k != i]
        length = len(c)
        for j in range(1, len(c) + 1):
            if not any(list(o[:j]) == list(c[:j]) for o in others):
                length = j
                break
        lengths.append(length)
    return lengths


def score_continuations(
    llama: Any,
    prefix: Sequence[int],
    continuations: Sequence[Sequence[int]],
    check: Callable[[], None] | None = None,
    cached: int | None = None,
) -> tuple[list[list[float]], int, int]:
    """Per-token log-probabilities of each continuation after a shared prefix; also how many
    prefix tokens were already cached and how many continuation positions were decoded.

    The prefix is evaluated once (only what follows the first ``cached`` tokens, which the KV
    cache must hold; None: the longest cached common prefix); its last logits give every
    continuation's first token. The continuations form a token trie (``cabinet(ws_`` is shared
    by all cabinets): visited in sorted order, each continuation decodes, in one batch with
    logits for every position, only its tokens (but the last) beyond the longest prefix it
    shares with the one decoded before. So a decision costs one prompt evaluation plus one
    output-layer row per trie node. Leaves the context holding exactly the prefix. Reads logits
    through llama-cpp-python's context and batch objects (``_ctx``, ``_batch``: 0.3.36, pinned).
    """
    llama_cpp = runtime.import_llama_cpp()
    prefix = [int(t) for t in prefix]
    tokens_of = [[int(t) for t in c] for c in continuations]
    if not prefix or any(not c for c in tokens_of):
        raise ValueError("the prefix and every continuation must hold at least one token")
    wanted: dict[tuple[int, ...], set[int]] = {}  # trie node -> the next tokens whose log-prob we need there
    for c in tokens_of:
        for j, token in enumerate(c):
            wanted.setdefault(tuple(c[:j]), set()).add(token)
    n_vocab = llama.n_vocab()
    if cached is None:
        cached = cached_prefix(llama, prefix)
    cached = min(cached, len(prefix) - 1)  # re-evaluate >= 1 token to get its logits
    llama.n_tokens = cached
    llama.eval(prefix[cached:])
    n_past = llama.n_tokens
    root = np.ctypeslib.as_array(llama_cpp.llama_get_logits_ith(llama.ctx, -1), shape=(n_vocab,))
    known: dict[tuple[int, ...], dict[int, float]] = {(): logprobs_of(root, wanted[()])}
    in_cache: list[int] = []  # continuation tokens held in the KV cache after the prefix
    decoded = 0
    try:
        for c in sorted(tokens_of):
            if check is not None:
                check()
            need = c[:-1]
            if any(tuple(need[: j + 1]) not in known for j in range(len(need))):
                common = 0
                while common < min(len(in_cache), len(need)) and in_cache[common] == need[common]:
                    common += 1
                todo = need[common:]
                if len(todo) > llama.n_batch:
                    raise ValueError(f"continuation of {len(c)} tokens is longer than n_batch")
                llama._ctx.kv_cache_seq_rm(-1, n_past + common, -1)
                llama._batch.set_batch(batch=todo, n_past=n_past + common, logits_all=True)
                llama._ctx.decode(llama._batch)
                rows = np.ctypeslib.as_array(llama._ctx.get_logits(), shape=(len(todo), n_vocab))
                for j in range(len(todo)):
                    node = tuple(need[: common + j + 1])
                    known[node] = logprobs_of(rows[j], wanted[node])
                in_cache = list(need)
                decoded += len(todo)
    finally:
        llama._ctx.kv_cache_seq_rm(-1, n_past, -1)
    results = [[known[tuple(c[:j])][token] for j, token in enumerate(c)] for c in tokens_of]
    return results, cached, decoded


def _common_length(a: Sequence[int], b: Sequence[int]) -> int:
    n = 0
    for x, y in zip(a, b, strict=False):
        if int(x) != int(y):
            break
        n += 1
    return n


def calibrated_scores(conditional: Sequence[float], unconditional: Sequence[float]) -> list[float]:
    """PMI: log P(key | target question) - log P(key | content-free question), per workspace."""
    return [float(c) - float(u) for c, u in zip(conditional, unconditional, strict=True)]


def instance_correction(scores: Sequence[float], names: Sequence[str]) -> list[float]:
    """Add log k to each of k same-named workspaces: they share the name's probability through their id."""
    return [s + math.log(names.count(name)) for s, name in zip(scores, names, strict=True)]


class LlamaCppLikelihoodRanker(PromptedRanker):
    """Ranker by the model's likelihood of naming each unvisited workspace first (no generation).

    The prompt is the generating ranker's (same style, same template) followed by the opening of
    its JSON answer, ``{"ranking": ["``; the continuation scored for a workspace is its key, e.g.
    ``countertop(ws_0)``.

    Reduction: ``"sum"`` (default) of the token log-probs, a log-probability of the answer,
    comparable across candidates (a long name's later tokens are near-certain, log-prob ~ 0);
    ``"mean"`` dilutes the informative tokens, so long names win for no semantic reason.
    ``until_distinct=True`` (default) scores each key up to its first token no other key shares
    (past that point an answer restricted to the keys is decided; most keys then need no decoding).
    ``per_name=True`` (with ``"sum"``) adds log k to each of k same-named workspaces.
    ``calibration="pmi"`` subtracts each key's log-probability under the same question with a
    content-free target (``NO_TARGET``): one more prompt evaluation per decision.

    ``Candidate.score`` is the final score; ``info["logprobs"]`` holds the raw per-key sums,
    ``info["unconditional"]`` the calibration's, ``info["probabilities"]`` the scores
    renormalised over the candidates. Ties are broken by workspace id.
    """

    name = "likelihood"

    def __init__(
        self,
        config: LlamaCppConfig,
        reduction: str = "sum",
        per_name: bool = True,
        until_distinct: bool = True,
        calibration: str = "none",
        prompt_style: str = prompts.DEFAULT_PROMPT_STYLE,
        room_level: bool = True,
    ) -> None:
        if reduction not in ("sum", "mean"):
            raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
        if calibration not in CALIBRATIONS:
            raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
        if config.chat_format not in (None, "auto", *PROMPT_MODES):
            raise ValueError(
                f"the likelihood ranker renders its own prompt: chat_format must be None, 'template' or 'completion', "
                f"got {config.chat_format!r}"
            )
        super().__init__(config, prompt_style, room_level)
        self.reduction = reduction
        self.per_name = per_name and reduction == "sum"
        self.until_distinct = until_distinct
        self.calibration = calibration

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        unvisited = unvisited_ids(graph, visited)
        if not unvisited:
            return nothing_to_rank(self.name)
        check = deadline_check(self.config.timeout_s, "likelihood ranker")

        start = time.perf_counter()
        model = self.runtime  # a missing model file or llama-cpp-python is fatal, not a fallback
        question = self._question(target, graph, visited)
        if self.calibration == "pmi":
            blank = self._question(NO_TARGET, graph, visited)
            unconditional, conditional = self._score(model, [blank, question], check)
        else:
            (conditional,), unconditional = self._score(model, [question], check), None
        check()
        seconds = time.perf_counter() - start
        names = [graph.workspaces[ws_id].name for ws_id in unvisited]
        scores = self._final(conditional["token_logprobs"], unconditional, names)
        return self._ranking(graph, unvisited, scores, conditional, unconditional, seconds)

    def _final(self, token_logprobs: list[list[float]], unconditional: dict | None, names: list[str]) -> list[float]:
        reduce = (lambda lp: float(np.mean(lp))) if self.reduction == "mean" else (lambda lp: float(sum(lp)))
        scores = [reduce(lp) for lp in token_logprobs]
        if unconditional is not None:
            scores = calibrated_scores(scores, [reduce(lp) for lp in unconditional["token_logprobs"]])
        elif self.per_name:  # PMI already cancels the shared-name term: k instances share it in both
            scores = instance_correction(scores, names)
        if not all(math.isfinite(s) for s in scores):
            raise RankerError(f"likelihood ranker: non-finite scores {scores}")
        return scores

    def _score(
        self, model: LlamaRuntime, questions: Sequence[prompts.RankingQuestion], check: Callable[[], None]
    ) -> list[dict]:
        """Score the keys after each question, in order. Questions after the first reuse the KV entries
        of the tokens they share with the one before (the calibration question differs from the real
        one only in its target, near the end), so the sequence of evaluations, and hence the scores,
        is the same whatever the context held before."""
        mode = model.prompt_mode(self.config.chat_format)
        results: list[dict] = []
        previous: list[int] | None = None
        try:
            with model.lock:
                for question in questions:
                    prefix, text = model.render(mode, question.system, question.user, ANSWER_PREFIX)
                    continuations = self._continuations(model, question.keys)
                    longest = max(len(c) for c in continuations)
                    if len(prefix) + longest > self.config.n_ctx:
                        raise RankerError(
                            f"likelihood ranker: the prompt ({len(prefix)} tokens) plus a key ({longest}) exceeds n_ctx "
                            f"({self.config.n_ctx})"
                        )
                    if previous is None:
                        static = model.static_length(prefix, text, mode, question.static_end)
                        keep, cached = model.prepare(prefix, static, self.config.prefix_cache)
                    else:
                        keep = cached = max(0, _common_length(previous, prefix) - 1)
                    self._usage.count("requests")
                    token_logprobs, _, decoded = score_continuations(model.llama, prefix, continuations, check, keep)
                    scored = sum(len(c) for c in continuations)
                    self._usage.count("prompt_tokens", len(prefix))
                    self._usage.count("completion_tokens", scored)
                    results.append({"token_logprobs": token_logprobs, "prompt_tokens": len(prefix), "cached": cached,
                                    "decoded": decoded, "scored": scored})
                    previous = [int(t) for t in prefix]
        except RankerError:
            raise
        except Exception as exc:
            raise RankerError(f"likelihood ranker: {type(exc).__name__}: {exc}") from exc
        return results

    def _continuations(self, model: LlamaRuntime, keys: Sequence[str]) -> list[list[int]]:
        tokenize = model.llama.tokenize
        continuations = [tokenize(k.encode("utf-8"), add_bos=False, special=False) for k in keys]
        if self.until_distinct:
            cuts = distinguishing_lengths(continuations)
            continuations = [c[:n] for c, n in zip(continuations, cuts, strict=True)]
        return continuations

    def _ranking(
        self,
        graph: HierarchicalSceneGraph,
        unvisited: list[str],
        scores: list[float],
        conditional: dict,
        unconditional: dict | None,
        seconds: float,
    ) -> Ranking:
        candidates = sort_candidates([
            Candidate(ws_id, graph.workspaces[ws_id].name, score, graph.workspaces[ws_id].position)
            for ws_id, score in zip(unvisited, scores, strict=True)
        ])
        top = max(scores)
        weights = {c.node_id: math.exp(c.score - top) for c in candidates}
        total = sum(weights.values())
        parts = [conditional] + ([unconditional] if unconditional else [])
        info = {
            "raw": "",  # nothing is generated
            "prompt_tokens": sum(p["prompt_tokens"] for p in parts),
            "completion_tokens": sum(p["scored"] for p in parts),  # tokens scored, not generated
            "cached_prompt_tokens": sum(p["cached"] for p in parts),
            "decoded_positions": sum(p["decoded"] for p in parts),
            "seconds": seconds,
            "reduction": self.reduction,
            "per_name": self.per_name,
            "until_distinct": self.until_distinct,
            "calibration": self.calibration,
            "logprobs": {ws_id: float(sum(lp)) for ws_id, lp in zip(unvisited, conditional["token_logprobs"], strict=True)},
            "probabilities": {ws_id: w / total for ws_id, w in weights.items()},
            "model": self.model_name,
        }
        if unconditional is not None:
            info["unconditional"] = {
                ws_id: float(sum(lp)) for ws_id, lp in zip(unvisited, unconditional["token_logprobs"], strict=True)
            }
        return Ranking(candidates, self.name, info=info)


class LlamaCppCooccurrenceRanker(ModelAdapter):
    """Ranker by how likely the model finds the target among each workspace's objects (beyond the paper).

    For each unvisited workspace the model reads a plain sentence, ``Items on or in the countertop:
    bowl x2, toaster,`` and the score is the log-probability of the target's name coming next
    (`` bread``). A language model's co-occurrence knowledge is what a small model has most of; it
    needs no instruction following, no JSON and no ids, so there is no first-key or format bias to
    calibrate away (the target is the same continuation for every workspace).

    ``batched=True`` (default): every workspace's sentence and target go through llama.cpp in one decode,
    as branches of a token trie sharing their common openings in the KV cache (``batch.SequenceContext``),
    logits only where a target token is predicted. ``batched=False``: one short evaluation per workspace,
    each reusing the KV entries of the words it shares with the one before (the reference the batched
    scores are tested against: the same best workspace, scores within llama.cpp's batch-shape noise, see
    ``batch``). Either way the same decision
    always runs the same evaluations, so its scores do not depend on what came before.

    The room prior (``room_prior=True``; the room layer, docs/protocol.md): when the open workspaces lie in
    two rooms or more, each sentence names its workspace's room first, ``Items in the kitchen, on or in the
    countertop: ...``, so the room's name conditions the continuation (room -> workspace -> objects, in one
    sentence). With one room, or ``room_prior=False`` (the default: the ranker as it was before the prior, whose
    committed results include living rooms that segment into two rooms), the sentences are the room-less ones
    above, token for token.
    """

    name = "cooccurrence"

    def __init__(self, config: LlamaCppConfig, batched: bool = True, room_prior: bool = False) -> None:
        super().__init__(config)
        self.batched, self.room_prior = batched, room_prior
        self._sequences: SequenceContext | None = None

    def _load(self) -> Any:
        # batched: the Llama only tokenises and holds the weights; decoding runs in the SequenceContext
        return runtime.load_llama(replace(self.config, n_ctx=64, n_batch=64) if self.batched else self.config)

    def sequences(self) -> SequenceContext:
        if self._sequences is None:
            self._sequences = SequenceContext(self.runtime.llama, self.config.n_ctx, self.config.n_batch,
                                              self.config.n_threads)
        return self._sequences

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        unvisited = unvisited_ids(graph, visited)
        if not unvisited:
            return nothing_to_rank(self.name)
        check = deadline_check(self.config.timeout_s, "co-occurrence ranker")

        start = time.perf_counter()
        model = self.runtime
        score = self._batched_scores if self.batched else self._scores
        scores, prompt_tokens, evaluated = score(model, target, graph, unvisited, check)
        seconds = time.perf_counter() - start
        candidates = sort_candidates([
            Candidate(ws_id, graph.workspaces[ws_id].name, score, graph.workspaces[ws_id].position)
            for ws_id, score in zip(unvisited, scores, strict=True)
        ])
        info = {"raw": "", "prompt_tokens": prompt_tokens, "evaluated_tokens": evaluated, "completion_tokens": 0,
                "cached_prompt_tokens": prompt_tokens - evaluated, "seconds": seconds, "model": self.model_name,
                "batched": self.batched}
        return Ranking(candidates, self.name, info=info)

    def _sentences(self, model: LlamaRuntime, target: str, graph: HierarchicalSceneGraph,
                   unvisited: list[str]) -> tuple[list[int], dict[str, list[int]]]:
        tokenize = model.llama.tokenize
        continuation = tokenize(f" {target}".encode(), add_bos=False, special=False)
        rooms = open_room_names(graph, unvisited) if self.room_prior else {}
        sentences = {ws_id: tokenize(workspace_sentence(graph, ws_id, rooms.get(ws_id)).encode(), add_bos=True,
                                     special=False)
                     for ws_id in unvisited}
        return continuation, sentences

    def _batched_scores(
        self,
        model: LlamaRuntime,
        target: str,
        graph: HierarchicalSceneGraph,
        unvisited: list[str],
        check: Callable[[], None],
    ) -> tuple[list[float], int, int]:
        try:
            with model.lock:
                continuation, sentences = self._sentences(model, target, graph, unvisited)
                longest = max(len(s) for s in sentences.values()) + len(continuation)
                if longest > min(self.config.n_ctx, self.config.n_batch):
                    raise RankerError(f"co-occurrence ranker: a workspace needs {longest} tokens, more than n_batch")
                self._usage.count("requests")
                scores, evaluated = self.sequences().tail_logprobs(
                    [sentences[ws_id] + continuation for ws_id in unvisited], len(continuation), check)
        except RankerError:
            raise
        except Exception as exc:
            raise RankerError(f"co-occurrence ranker: {type(exc).__name__}: {exc}") from exc
        self._usage.count("prompt_tokens", evaluated)
        return scores, sum(len(s) for s in sentences.values()), evaluated

    def _scores(
        self,
        model: LlamaRuntime,
        target: str,
        graph: HierarchicalSceneGraph,
        unvisited: list[str],
        check: Callable[[], None],
    ) -> tuple[list[float], int, int]:
        prompt_tokens = evaluated = 0
        by_id: dict[str, float] = {}
        previous: list[int] = []
        try:
            with model.lock:
                model.reset()
                continuation, sentences = self._sentences(model, target, graph, unvisited)
                # sorted by tokens: workspaces with the same name share their KV entries ("... the cabinet:")
                for ws_id in sorted(unvisited, key=lambda w: (sentences[w], id_order(w))):
                    check()
                    tokens = sentences[ws_id] + continuation
                    if len(tokens) > min(self.config.n_ctx, self.config.n_batch):
                        raise RankerError(f"co-occurrence ranker: workspace {ws_id} needs more than n_batch tokens")
                    keep = min(_common_length(previous, tokens), len(sentences[ws_id]) - 1)
                    self._usage.count("requests")
                    by_id[ws_id] = score_tail(model.llama, tokens, len(continuation), keep)
                    prompt_tokens += len(sentences[ws_id])
                    evaluated += len(tokens) - 1 - keep
                    previous = [int(t) for t in tokens[:-1]]
                model.reset()  # the next user of this context finds it empty, as after any reset
        except RankerError:
            raise
        except Exception as exc:
            raise RankerError(f"co-occurrence ranker: {type(exc).__name__}: {exc}") from exc
        self._usage.count("prompt_tokens", evaluated)
        return [by_id[ws_id] for ws_id in unvisited], prompt_tokens, evaluated


def score_tail(llama: Any, tokens: Sequence[int], n_tail: int, keep: int) -> float:
    """log P(the last ``n_tail`` tokens | what precedes them), evaluating ``tokens[keep:-1]`` in one batch
    on top of the first ``keep`` tokens already in the KV cache (llama-cpp-python 0.3.36 internals)."""
    todo = [int(t) for t in tokens[keep:-1]]
    n_vocab = llama.n_vocab()
    llama._ctx.kv_cache_seq_rm(-1, keep, -1)
    llama._batch.set_batch(batch=todo, n_past=keep, logits_all=True)
    llama._ctx.decode(llama._batch)
    rows = np.ctypeslib.as_array(llama._ctx.get_logits(), shape=(len(todo), n_vocab))
    first = len(todo) - n_tail  # the row predicting the first tail token
    total = 0.0
    for j in range(n_tail):
        token = int(tokens[len(tokens) - n_tail + j])
        total += logprobs_of(rows[first + j], [token])[token]
    return total


def workspace_sentence(graph: HierarchicalSceneGraph, ws_id: str, room: str | None = None) -> str:
    """``Items on or in the countertop: bowl x2, toaster,`` (the target's name is scored after it); with the room
    prior, the room's name first: ``Items in the kitchen, on or in the countertop: bowl x2, toaster,``."""
    objects = prompts.grouped_objects(o.name for o in graph.objects_in(ws_id))
    listed = "".join(f" {name}," for name in objects)
    where = f"in the {room}, on or in the" if room is not None else "on or in the"
    return f"Items {where} {graph.workspaces[ws_id].name}:{listed}"
