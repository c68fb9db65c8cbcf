"""Many short continuations of one model scored in one llama.cpp decode: a token trie, one sequence per branch.

The co-occurrence ranker scores the same target after each workspace's sentence. The sentences share their
openings (``Items on or in the``; whole sentences for same-named empty workspaces), so they are laid out as a
token trie: each trie node is one token at its depth, decoded once, and belongs to every llama.cpp sequence
whose tokens pass through it (a KV entry with several sequence ids: the shared prefix is computed and stored
once). One ``llama_decode`` then evaluates the whole trie, with logits only at the rows that predict a scored
token, instead of one decode call per workspace with logits for every row.

llama.cpp allows that only in a context with a unified KV cache (``kv_unified``) and room for the sequences
(``n_seq_max``), which ``llama_cpp.Llama`` does not let a caller set: ``SequenceContext`` makes its own context
on the Llama's loaded weights (llama-cpp-python 0.3.36 internals, pinned; ``_internals.LlamaContext`` and
``LlamaBatch``). Its arithmetic is not batch-invariant: where a sequence's KV entries sit in the cache and what
else is in the batch change the float rounding, and the 8-bit quantisation of activations in front of every
quantised matmul turns some of those last-bit differences into whole quantisation steps. Measured with
SmolLM2-135M Q4_1 on 30 built decisions: most scores are bit-identical to the one-at-a-time evaluation, but
in nearly every decision one workspace moves by up to ~0.1-0.3 nats (the same 10-token sequence scored
-6.48 alone and -6.39 beside one unrelated 9-token sequence, -6.48 again beside 7- or 11-token ones).
The same decision always builds the same batch, so its scores do not depend on what came before.

What this refuses: an empty sequence or tail, a tail as long as its sequence, a sequence longer than the batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hsgon_local.adapters.llamacpp import runtime

__all__ = ["MAX_SEQUENCES", "SequenceContext", "logprobs_of"]

MAX_SEQUENCES = 64  # llama.cpp allows 256 (LLAMA_MAX_SEQ); more distinct branches go into further decodes


def logprobs_of(row: np.ndarray, tokens: Sequence[int]) -> dict[int, float]:
    """log softmax(row)[t] for the given tokens only (no vocabulary-sized log table)."""
    row = np.asarray(row, dtype=np.float64)
    top = float(row.max())
    log_total = top + math.log(float(np.exp(row - top).sum()))
    return {int(t): float(row[t]) - log_total for t in tokens}


@dataclass
class _Node:
    token: int
    depth: int
    sequences: list[int] = field(default_factory=list)  # the group's sequence ids passing through this node
    wanted: bool = False  # its logits predict a scored token


@dataclass
class _Group:
    """Sequences decoded together: their trie (nodes in creation order: every branch's nodes by increasing
    depth, as llama.cpp wants a sequence's positions) and, per sequence, the node of each of its positions."""

    nodes: list[_Node] = field(default_factory=list)
    children: dict[tuple[int, int], int] = field(default_factory=dict)  # (parent node or -1, token) -> node
    paths: list[list[int]] = field(default_factory=list)

    def cost(self, inputs: Sequence[int]) -> int:
        """How many nodes adding this branch would create."""
        parent, shared = -1, 0
        for token in inputs:
            child = self.children.get((parent, token))
            if child is None:
                break
            parent, shared = child, shared + 1
        return len(inputs) - shared

    def add(self, inputs: Sequence[int], scored_from: int) -> int:
        """A new sequence through the trie; nodes at depth >= ``scored_from`` give logits. Returns its id."""
        sequence, parent, path = len(self.paths), -1, []
        for depth, token in enumerate(inputs):
            node = self.children.get((parent, token))
            if node is None:
                node = self.children[(parent, token)] = len(self.nodes)
                self.nodes.append(_Node(token, depth))
            self.nodes[node].sequences.append(sequence)
            self.nodes[node].wanted |= depth >= scored_from
            path.append(node)
            parent = node
        self.paths.append(path)
        return sequence


class SequenceContext:
    """A llama.cpp context on a loaded Llama's weights with a unified KV cache for several sequences."""

    def __init__(self, llama: Any, n_ctx: int, n_batch: int, n_threads: int, max_sequences: int = MAX_SEQUENCES) -> None:
        llama_cpp = runtime.import_llama_cpp()
        from llama_cpp import _internals

        params = llama_cpp.llama_context_params.from_buffer_copy(llama.context_params)
        params.n_ctx, params.n_batch, params.n_ubatch = n_ctx, n_batch, n_batch
        params.n_seq_max, params.kv_unified = max_sequences, True
        params.n_threads = params.n_threads_batch = n_threads
        self.llama_cpp = llama_cpp
        self.context = _internals.LlamaContext(model=llama._model, params=params, verbose=False)
        self.batch = _internals.LlamaBatch(n_tokens=n_batch, embd=0, n_seq_max=max_sequences, verbose=False)
        self.n_batch, self.max_sequences, self.n_vocab = n_batch, max_sequences, llama.n_vocab()

    def close(self) -> None:
        self.batch.close()
        self.context.close()

    def decode(self, group: _Group) -> dict[int, np.ndarray]:
        """Evaluate a group's trie from an empty KV cache; the logits rows of its wanted nodes, by node."""
        self.context.kv_cache_clear()
        raw = self.batch.batch
        raw.n_tokens = len(group.nodes)
        for i, node in enumerate(group.nodes):
            raw.token[i], raw.pos[i], raw.logits[i] = node.token, node.depth, node.wanted
            raw.n_seq_id[i] = len(node.sequences)
            for k, sequence in enumerate(node.sequences):
                raw.seq_id[i][k] = sequence
        self.context.decode(self.batch)
        rows = {}
        for i, node in enumerate(group.nodes):
            if node.wanted:
                pointer = self.llama_cpp.llama_get_logits_ith(self.context.ctx, i)
                rows[i] = np.ctypeslib.as_array(pointer, shape=(self.n_vocab,))
        return rows

    def tail_logprobs(
        self, sequences: Sequence[Sequence[int]], n_tail: int, check: Callable[[], None] | None = None
    ) -> tuple[list[float], int]:
        """log P(the last ``n_tail`` tokens of each sequence | the tokens before them), and how many token
        positions were decoded. Distinct sequences go into as few decodes as the batch and ``max_sequences``
        allow, in sorted order (so branches that share the most are decoded together)."""
        tokens = [tuple(int(t) for t in s) for s in sequences]
        if n_tail < 1 or any(len(s) <= n_tail for s in tokens):
            raise ValueError("every sequence needs at least one token before a tail of at least one token")
        if any(len(s) - 1 > self.n_batch for s in tokens):
            raise ValueError(f"a sequence of more than n_batch ({self.n_batch}) tokens")
        groups: list[_Group] = []
        where: dict[tuple[int, ...], tuple[int, int]] = {}  # sequence -> (group, sequence id in it)
        for seq in sorted(set(tokens)):
            inputs = seq[:-1]
            if not groups or len(groups[-1].paths) == self.max_sequences or \
                    len(groups[-1].nodes) + groups[-1].cost(inputs) > self.n_batch:
                groups.append(_Group())
            where[seq] = (len(groups) - 1, groups[-1].add(inputs, len(seq) - n_tail - 1))
        scores: dict[tuple[int, ...], float] = {}
        decoded = 0
        for number, group in enumerate(groups):
            if check is not None:
                check()
            rows = self.decode(group)
            decoded += len(group.nodes)
            for seq, (in_group, sequence) in where.items():
                if in_group != number:
                    continue
                path, total = group.paths[sequence], 0.0
                for position in range(len(seq) - n_tail - 1, len(seq) - 1):
                    token = seq[position + 1]
                    total += logprobs_of(rows[path[position]], [token])[token]
                scores[seq] = total
        self.context.kv_cache_clear()
        return [scores[s] for s in tokens], decoded
