"""An LGX-style baseline (the paper's Table 3 row): the LLM chooses the seen *object* to approach.

LGX reasons at the object level: no workspaces, no hierarchy. The candidates are the graph's object
nodes (as ``ranking.rankers.NonHierarchicalRanker``'s), the question lists every unvisited one as
``name(id)`` and the answer is constrained by a grammar to exactly one of them. The named object
comes first (score 1); the others follow with score 0 in id order, so the agent still has somewhere
to go when the named object can't be reached. This is a baseline to compare against, not a method
we tune; it never falls back by itself (failures raise ``RankerError``).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp.runtime import PROMPT_MODES, Deadline, LlamaCppConfig, ModelAdapter

from hsgon_local.ranking import prompts
from hsgon_local.ranking.rankers import id_order
from hsgon_local.types import Candidate, Ranking
from hsgon_local.types.interfaces import RankerError

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph


class LlamaCppObjectRanker(ModelAdapter):
    """Ranker over object nodes: the object the model names to approach for the target, then the rest."""

    name = "lgx"

    def __init__(self, config: LlamaCppConfig) -> None:
        if config.chat_format not in (None, "auto", *PROMPT_MODES):
            raise ValueError(f"the LGX-style ranker renders its own prompt: chat_format must be None, 'template' or "
                             f"'completion', got {config.chat_format!r}")
        super().__init__(config)

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        objects = [o for o in graph.objects.values() if o.id not in visited]
        if not objects:
            return Ranking([], self.name, info={"reason": "no unvisited object", "requests": 0})
        keys = [o.key for o in objects]
        start = time.perf_counter()
        answer = self._ask(prompts.object_question(target, keys), keys)
        try:
            chosen = prompts.parse_object(answer["raw"], keys)
        except prompts.AnswerParseError as exc:
            raise RankerError(f"LGX-style ranker: {exc}") from None
        ordered = sorted(objects, key=lambda o: (o.id != chosen, id_order(o.id)))
        candidates = [Candidate(o.id, o.name, 1.0 if o.id == chosen else 0.0, o.position) for o in ordered]
        info = {**answer, "seconds": time.perf_counter() - start, "keys_allowed": len(keys), "model": self.model_name}
        return Ranking(candidates, self.name, info=info)

    def _ask(self, user: str, keys: list[str]) -> dict[str, Any]:
        config, model = self.config, self.runtime
        mode = model.prompt_mode(config.chat_format)
        try:
            grammar = runtime.make_grammar(prompts.object_schema(keys))
            with model.lock:
                tokens, text = model.render(mode, prompts.RANKING_SYSTEM, user)
                if len(tokens) + config.max_tokens > config.n_ctx:
                    raise RankerError(f"LGX-style ranker: the prompt ({len(tokens)} tokens) plus max_tokens "
                                      f"({config.max_tokens}) exceeds n_ctx ({config.n_ctx})")
                static = model.static_length(tokens, text, mode, prompts.OBJECT_STATIC_END)
                _, cached = model.prepare(tokens, static, config.prefix_cache)
                deadline = Deadline(config.timeout_s)
                self._usage.count("requests")
                out = model.llama.create_completion(tokens, max_tokens=config.max_tokens, temperature=config.temperature,
                                                    seed=config.seed, repeat_penalty=1.0, grammar=grammar,
                                                    stopping_criteria=deadline)
        except RankerError:
            raise
        except Exception as exc:  # llama.cpp errors: no answer
            raise RankerError(f"LGX-style ranker: {type(exc).__name__}: {exc}") from exc
        if deadline.hit:
            raise RankerError(f"LGX-style ranker: no answer within {config.timeout_s:g} s")
        usage = out.get("usage") or {}
        self._usage.count("prompt_tokens", int(usage.get("prompt_tokens", 0)))
        self._usage.count("completion_tokens", int(usage.get("completion_tokens", 0)))
        return {"raw": out["choices"][0]["text"], "prompt_tokens": int(usage.get("prompt_tokens", 0)),
                "completion_tokens": int(usage.get("completion_tokens", 0)), "cached_prompt_tokens": cached}
