"""The llama.cpp rankers: real SmolLM2-135M-Instruct (chat template) and gemma-3-270m (base,
plain completion) GGUF models from PyPI packages, plus faults injected with a fake Llama.

SmolLM2 tests skip when llama-cpp-python or the model package is absent, and fail under CI
(CI=true), as the real-data tests do. gemma tests skip whenever its packages are absent.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from conftest import skip_or_fail
from fakes import workspace_graph
from hsgon_local.adapters.llamacpp import likelihood, runtime
from hsgon_local.adapters.llamacpp.likelihood import ANSWER_PREFIX, LlamaCppLikelihoodRanker
from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.models.registry import ModelNotFoundError, load_registry
from hsgon_local.ranking import prompts
from hsgon_local.types.errors import MissingDependencyError
from hsgon_local.types.interfaces import Ranker, RankerError, Resettable, UsageReporting, usage_of
from hsgon_local.world.receptacles import receptacle_graph

SMOLLM2 = "smollm2-135m-instruct-q4_1"
GEMMA = "gemma3-270m-q4_k_m"
PAPER = "paper"  # the prompt style these tests write out by hand


def build_graph(spec: list[tuple[str, list[str]]]) -> HierarchicalSceneGraph:
    return workspace_graph(spec)

KITCHEN = [("countertop", ["bread", "knife"]), ("bed", ["pillow"]), ("sink", []), ("desk", ["laptop", "book"]),
           ("fridge", ["egg"])]
TWO_COUNTERS = [("countertop", ["bread"]), ("countertop", []), ("bed", ["pillow"])]


def registry_model(name: str, required: bool = True) -> str:
    """A real model's file through the registry; skip when it (or llama-cpp-python) is absent, and
    under CI=true fail instead, unless the model is optional (``required=False``)."""
    try:
        runtime.import_llama_cpp()
        return str(load_registry().get(name).resolve())
    except (MissingDependencyError, ModelNotFoundError) as exc:
        if required:
            skip_or_fail(str(exc))
        pytest.skip(f"{exc} (optional: never fails CI)")


@pytest.fixture(scope="module")
def smol_config() -> LlamaCppConfig:
    return LlamaCppConfig(registry_model(SMOLLM2), max_tokens=64, timeout_s=300.0)


@pytest.fixture(scope="module")
def smol_llm(smol_config) -> LlamaCppRanker:
    return LlamaCppRanker(smol_config, prompt_style=PAPER)


@pytest.fixture(scope="module")
def smol_likelihood(smol_config) -> LlamaCppLikelihoodRanker:
    return LlamaCppLikelihoodRanker(smol_config, prompt_style=PAPER)


@pytest.fixture(scope="module")
def gemma_config() -> LlamaCppConfig:
    return LlamaCppConfig(registry_model(GEMMA, required=False), max_tokens=64, timeout_s=300.0)


def known_unvisited(ranking, graph, visited) -> bool:
    return all(c.node_id in graph.workspaces and c.node_id not in visited for c in ranking.candidates)


# ---------------------------------------------------------------- HSG-ON-LLM on the real SmolLM2


def test_llm_ranker_real_model_answers_known_ids_deterministically(smol_llm):
    graph = build_graph(KITCHEN)
    assert isinstance(smol_llm, Ranker)
    smol_llm.pop_usage()
    first = smol_llm.rank("apple", graph, set())
    between = smol_llm.rank("pillow", build_graph(TWO_COUNTERS), set())  # leaves other tokens in the KV cache
    second = smol_llm.rank("apple", graph, set())
    assert first.ranker == "llm" and first.candidates
    assert known_unvisited(first, graph, set()) and between.candidates
    ids = [c.node_id for c in first.candidates]
    assert len(ids) == len(set(ids))
    assert ids == [c.node_id for c in second.candidates] and len(ids) == 1  # top-1, as the paper acts
    assert first.info["raw"] == second.info["raw"] == f'{{"ranking": ["{graph.workspace_key(ids[0])}"]}}'
    assert prompts.parse_ranking(first.info["raw"], list(graph.to_paper_dict())) == ids
    assert [c.score for c in first.candidates] == sorted((c.score for c in first.candidates), reverse=True)
    assert first.info["prompt_tokens"] > 100 and first.info["completion_tokens"] > 0
    assert second.info["cached_prompt_tokens"] > 50  # the fixed instruction prefix was reused
    node = graph.workspaces[ids[0]]
    assert first.best.name == node.name and first.best.position == node.position
    usage = usage_of(smol_llm)
    assert usage["requests"] == 3 and usage["prompt_tokens"] > 300 and usage["completion_tokens"] > 0
    assert usage_of(smol_llm) == {"requests": 0, "prompt_tokens": 0, "completion_tokens": 0}


def test_top1_grammar_can_only_produce_one_key_present_in_the_graph(smol_config):
    """Sampled hot (temperature 2, several seeds) so the model would wander anywhere the grammar let it: every
    answer is exactly one unvisited key of the graph, and generation stopped once the key was complete."""
    graph = build_graph(KITCHEN)
    visited = {"ws_1"}
    allowed = {graph.workspace_key(w) for w in graph.workspaces if w not in visited}
    seen = set()
    for seed in range(6):
        config = LlamaCppConfig(smol_config.model_path, temperature=2.0, seed=seed, max_tokens=64, timeout_s=300.0)
        ranking = LlamaCppRanker(config).rank("pillow", graph, visited)
        answer = json.loads(ranking.info["raw"])
        assert list(answer) == ["ranking"] and len(answer["ranking"]) == 1 and answer["ranking"][0] in allowed
        assert [c.node_id for c in ranking.candidates] == [prompts.key_id(answer["ranking"][0])]
        assert ranking.info["completion_tokens"] <= len(answer["ranking"][0])  # the key's tokens, nothing after
        seen.add(answer["ranking"][0])
    assert len(seen) >= 2  # the sampling did explore


def test_llm_ranker_real_model_skips_visited(smol_llm):
    graph = build_graph(KITCHEN)
    visited = {"ws_0", "ws_3"}
    ranking = smol_llm.rank("apple", graph, visited)
    assert ranking.candidates and known_unvisited(ranking, graph, visited)
    assert smol_llm.rank("apple", graph, set(graph.workspaces)).candidates == []


def test_llm_ranker_prompt_is_the_models_own_chat_template(smol_config):
    """Our rendered prompt + create_completion answers exactly as llama-cpp-python's create_chat_completion."""
    config = LlamaCppConfig(smol_config.model_path, max_tokens=64, prefix_cache="off", timeout_s=300.0)  # loaded CI
    ranker = LlamaCppRanker(config, max_ranked=None, prompt_style=PAPER)
    graph = build_graph(KITCHEN)
    ours = ranker.rank("apple", graph, set())
    llama = ranker.runtime.llama
    keys = list(graph.to_paper_dict())
    with ranker.runtime.lock:
        llama.reset()
        ranker.runtime.forget_prefix()
        theirs = llama.create_chat_completion(
            messages=[{"role": "system", "content": prompts.RANKING_SYSTEM},
                      {"role": "user", "content": prompts.ranking_prompt("apple", graph.to_paper_dict())}],
            grammar=runtime.make_grammar(ranker.schema(keys)), temperature=0.0, max_tokens=64, repeat_penalty=1.0,
        )
    assert ranker.runtime.prompt_mode(None) == "template"
    assert theirs["usage"]["prompt_tokens"] == ours.info["prompt_tokens"]
    assert theirs["choices"][0]["message"]["content"].startswith(ours.info["raw"])


def test_llm_ranker_real_model_on_an_ithor_scene(smol_llm, smol_likelihood, ithor_scenes):
    graph = receptacle_graph(ithor_scenes["FloorPlan1"], max_workspaces=8, exclude_types=["Apple"])
    paper = graph.to_paper_dict()
    assert len(paper) == 8 and all(key == key.lower() for key in paper)
    assert any(key.startswith("countertop(") for key in paper)
    ranking = smol_llm.rank("apple", graph, {"ws_0"})
    assert ranking.candidates and known_unvisited(ranking, graph, {"ws_0"})
    scored = smol_likelihood.rank("apple", graph, {"ws_0"})
    assert sorted(c.node_id for c in scored.candidates) == sorted(set(graph.workspaces) - {"ws_0"})


# ---------------------------------------------------------------- likelihood ranking on the real SmolLM2


def test_likelihood_ranker_real_scores(smol_likelihood):
    graph = build_graph(KITCHEN)
    smol_likelihood.pop_usage()
    first = smol_likelihood.rank("apple", graph, {"ws_1"})
    smol_likelihood.rank("tomato", build_graph(TWO_COUNTERS), set())
    again = smol_likelihood.rank("apple", graph, {"ws_1"})
    ids = [c.node_id for c in first.candidates]
    assert first.ranker == "likelihood"
    assert sorted(ids) == ["ws_0", "ws_2", "ws_3", "ws_4"]  # one per unvisited workspace
    scores = [c.score for c in first.candidates]
    assert all(math.isfinite(s) and s < 0 for s in scores)
    assert scores == sorted(scores, reverse=True)
    assert [(c.node_id, c.score) for c in again.candidates] == [(c.node_id, c.score) for c in first.candidates]
    assert math.isclose(sum(first.info["probabilities"].values()), 1.0)
    assert first.info["raw"] == "" and first.info["completion_tokens"] >= 4  # scored, not generated
    assert first.info["decoded_positions"] == 0  # distinct names: decided by their first token
    usage = usage_of(smol_likelihood)
    assert usage["requests"] == 3 and usage["prompt_tokens"] > 300


def test_likelihood_matches_token_by_token_evaluation(smol_likelihood):
    """The trie-batched scores agree with evaluating each key one token at a time."""
    handle = smol_likelihood.runtime
    llama = handle.llama
    graph = build_graph(TWO_COUNTERS)
    keys = list(graph.to_paper_dict())
    with handle.lock:
        prefix, _ = handle.render(handle.prompt_mode(None), prompts.RANKING_SYSTEM,
                                  prompts.ranking_prompt("bread", graph.to_paper_dict()), ANSWER_PREFIX)
        continuations = [llama.tokenize(k.encode(), add_bos=False, special=False) for k in keys]
        assert [llama.detokenize(c).decode() for c in continuations] == keys
        llama.reset()
        handle.forget_prefix()
        fast, cached, decoded = likelihood.score_continuations(llama, prefix, continuations)
        assert cached == 0 and decoded < sum(len(c) for c in continuations)  # shared "countertop(ws_" decoded once
        import llama_cpp

        for key, tokens, scores in zip(keys, continuations, fast, strict=True):
            llama.n_tokens = len(prefix) - 1
            llama.eval(prefix[-1:])
            slow = []
            for token in tokens:
                row = np.ctypeslib.as_array(llama_cpp.llama_get_logits_ith(llama.ctx, -1), shape=(llama.n_vocab(),))
                slow.append(likelihood.logprobs_of(row, [token])[token])
                llama.eval([token])
            # llama.cpp is not batch-invariant: agreement to rounding, far below a wrong-row error
            assert np.allclose(scores, slow, atol=0.3), (key, scores, slow)
        llama.reset()


def test_likelihood_evaluates_the_prompt_once_per_decision(smol_config, monkeypatch):
    ranker = LlamaCppLikelihoodRanker(smol_config)
    llama = ranker.runtime.llama
    calls: list[int] = []
    real_eval = llama.eval
    monkeypatch.setattr(llama, "eval", lambda tokens: (calls.append(len(tokens)), real_eval(tokens))[1])
    graph = build_graph(KITCHEN)
    ranker.rank("apple", graph, set())
    ranker.rank("cup", graph, set())
    # one eval per decision for the graph part, plus at most one for the fixed instruction prefix
    assert 2 <= len(calls) <= 3
    assert sum(calls) < 2 * 300


def test_distinguishing_lengths():
    keys = [[5, 6, 7, 1, 9], [5, 6, 7, 2, 9], [8, 6, 9], [5, 4], [3, 3], [3, 3, 4]]
    assert likelihood.distinguishing_lengths(keys) == [4, 4, 1, 2, 2, 3]


def test_likelihood_can_score_every_token_of_each_key(smol_config):
    graph = build_graph(TWO_COUNTERS)
    short = LlamaCppLikelihoodRanker(smol_config, prompt_style=PAPER).rank("bread", graph, set())
    full = LlamaCppLikelihoodRanker(smol_config, until_distinct=False, prompt_style=PAPER).rank("bread", graph, set())
    assert full.info["completion_tokens"] > short.info["completion_tokens"] >= 3
    assert sorted(c.node_id for c in full.candidates) == ["ws_0", "ws_1", "ws_2"]
    assert all(full.info["logprobs"][k] <= short.info["logprobs"][k] + 0.3 for k in full.info["logprobs"])


def test_likelihood_shares_a_names_probability_among_its_instances(smol_likelihood):
    graph = build_graph(TWO_COUNTERS)
    ranking = smol_likelihood.rank("bread", graph, set())
    raw = ranking.info["logprobs"]
    by_id = {c.node_id: c.score for c in ranking.candidates}
    assert math.isclose(by_id["ws_0"], raw["ws_0"] + math.log(2))
    assert math.isclose(by_id["ws_2"], raw["ws_2"])


# ---------------------------------------------------------------- the base model (plain completion)


def test_gemma_base_model_ranks_through_plain_completion(gemma_config):
    ranker = LlamaCppRanker(gemma_config)
    assert ranker.runtime.prompt_mode(None) == "completion"
    graph = build_graph(KITCHEN)
    ranking = ranker.rank("apple", graph, {"ws_2"})
    assert ranking.candidates and known_unvisited(ranking, graph, {"ws_2"})
    assert ranking.info["raw"].startswith('{"ranking": ["')
    scored = LlamaCppLikelihoodRanker(gemma_config).rank("bread", build_graph(TWO_COUNTERS), {"ws_1"})
    assert sorted(c.node_id for c in scored.candidates) == ["ws_0", "ws_2"]
    assert all(math.isfinite(c.score) for c in scored.candidates)


# ---------------------------------------------------------------- faults, with a fake Llama


class FakeContext:
    def kv_cache_seq_rm(self, seq: int, start: int, end: int) -> bool:
        return True


FAKE_PIECES = [b"", b"", b""] + [bytes([t]) for t in range(3, 256)]  # 1 = BOS, 2 = EOS: one byte a token


class FakeLlama:
    """Just enough of llama_cpp.Llama for the rankers' plain-completion paths: a byte vocabulary whose logits
    (``logits``) favour, byte by byte, the fake's ``answer`` after the prompt (as the greedy top-1 path reads
    them), or its whole ``answer`` from ``create_completion`` (the grammar path)."""

    def __init__(self, answer=None, error: Exception | None = None) -> None:
        self.metadata: dict[str, str] = {}  # no chat template: plain completion, no llama_cpp import needed
        self.answer, self.error = answer, error
        self.input_ids = np.zeros(4096, dtype=np.intc)
        self.n_tokens = 0
        self.prompts: list[list[int]] = []
        self.evals: list[int] = []
        self.generated = 0  # single tokens evaluated since the last prompt
        self._ctx = FakeContext()

    def tokenize(self, text: bytes, add_bos: bool = True, special: bool = False) -> list[int]:
        return ([1] if add_bos else []) + list(text)

    def detokenize(self, tokens, prev_tokens=None, special=False) -> bytes:
        return bytes(t for t in tokens if 1 < t < 256)

    def n_vocab(self) -> int:
        return 256

    def token_bos(self) -> int:
        return 1

    def token_eos(self) -> int:
        return 2

    def reset(self) -> None:
        self.n_tokens = 0

    def eval(self, tokens) -> None:
        if self.error is not None:
            raise self.error
        self.evals.append(len(tokens))
        self.input_ids[self.n_tokens : self.n_tokens + len(tokens)] = tokens
        self.n_tokens += len(tokens)
        if len(tokens) > 1:
            self.prompts.append([int(t) for t in self.input_ids[: self.n_tokens]])
            self.generated = 0
        else:
            self.generated += 1

    def logits(self) -> np.ndarray:
        row = np.zeros(256, dtype=np.float32)
        answer = (self.answer or "").encode()
        if self.generated < len(answer):
            row[answer[self.generated]] = 10.0
        return row

    def create_completion(self, prompt, stopping_criteria=None, **kwargs):
        self.prompts.append(list(prompt))
        if self.error is not None:
            raise self.error
        if stopping_criteria is not None and stopping_criteria(np.asarray(prompt), None):
            return {"choices": [{"text": ""}], "usage": {"prompt_tokens": len(prompt), "completion_tokens": 0}}
        return {"choices": [{"text": self.answer}], "usage": {"prompt_tokens": len(prompt), "completion_tokens": 9}}


def fake_decoding(monkeypatch) -> None:
    """The greedy top-1 path's two reads of a real Llama (token texts, logits) served by the fake."""
    monkeypatch.setattr(runtime, "token_pieces", lambda llama: list(FAKE_PIECES))
    monkeypatch.setattr(runtime, "last_logits", lambda llama: llama.logits())


@pytest.fixture
def fake(monkeypatch):
    schemas: list[dict] = []
    holder: dict[str, FakeLlama] = {}

    def install(answer=None, error=None) -> FakeLlama:
        holder["llama"] = FakeLlama(answer, error)
        return holder["llama"]

    monkeypatch.setattr(runtime, "create_llama", lambda path, **kwargs: holder["llama"])
    monkeypatch.setattr(runtime, "make_grammar", lambda schema: schemas.append(schema) or "grammar")
    monkeypatch.setattr(runtime, "make_gbnf_grammar", lambda text: schemas.append(text) or "gbnf")
    fake_decoding(monkeypatch)
    install.schemas = schemas
    return install


FAKE_CONFIG = LlamaCppConfig("/nonexistent/fake.gguf", timeout_s=30.0)
SAMPLED = LlamaCppConfig("/nonexistent/fake.gguf", timeout_s=30.0, temperature=0.5)  # the grammar path, also top-1


def test_fake_answer_is_parsed_and_grammar_allows_only_unvisited_keys(fake):
    fake('{"ranking": ["desk(ws_3)", "desk(ws_3)", "sink(ws_2)"]}')
    ranking = LlamaCppRanker(FAKE_CONFIG, max_ranked=None).rank("laptop", build_graph(KITCHEN), {"ws_0"})
    assert [c.node_id for c in ranking.candidates] == ["ws_3", "ws_2"]
    assert [c.score for c in ranking.candidates] == [1.0, 0.5]
    items = fake.schemas[-1]["properties"]["ranking"]
    assert items["items"]["enum"] == ["bed(ws_1)", "sink(ws_2)", "desk(ws_3)", "fridge(ws_4)"]
    assert items["minItems"] == 1 and items["maxItems"] == 4


def test_max_ranked_caps_the_list(fake):
    fake('{"ranking": ["desk(ws_3)"]}')
    LlamaCppRanker(FAKE_CONFIG, max_ranked=2).rank("laptop", build_graph(KITCHEN), set())
    assert fake.schemas[-1]["properties"]["ranking"]["maxItems"] == 2


def test_fake_exception_becomes_ranker_error(fake):
    fake(error=RuntimeError("llama_decode returned -1"))
    ranker = LlamaCppRanker(FAKE_CONFIG)
    with pytest.raises(RankerError, match="llama_decode returned -1"):
        ranker.rank("apple", build_graph(KITCHEN), set())
    assert ranker.pop_usage()["requests"] == 1


@pytest.mark.parametrize("answer", ['{"ranking": []}', '{"ranking": ["stove(ws_9)"]}', "", "I think the kitchen"])
def test_fake_empty_or_unknown_answer_becomes_ranker_error(fake, answer):
    fake(answer)
    with pytest.raises(RankerError):
        LlamaCppRanker(SAMPLED).rank("apple", build_graph(KITCHEN), set())


def test_fake_answer_naming_only_visited_workspaces_is_an_error(fake):
    fake('countertop(ws_0)"]}')  # a grammar would not allow it; the check does not rely on that
    with pytest.raises(RankerError, match="no known workspace"):
        LlamaCppRanker(SAMPLED).rank("apple", build_graph(KITCHEN), {"ws_0"})
    fake('{"ranking": ["countertop(ws_0)"]}')
    with pytest.raises(RankerError):
        LlamaCppRanker(FAKE_CONFIG, max_ranked=None).rank("apple", build_graph(KITCHEN), {"ws_0"})


def test_fake_top1_answer_is_one_key_and_the_whole_json_is_recorded(fake):
    llama = fake('desk(ws_3)"]}')
    ranking = LlamaCppRanker(SAMPLED).rank("laptop", build_graph(KITCHEN), {"ws_0"})
    assert [c.node_id for c in ranking.candidates] == ["ws_3"] and ranking.info["raw"] == '{"ranking": ["desk(ws_3)"]}'
    grammar = fake.schemas[-1]
    assert grammar == ('root ::= key "\\"]}"\nkey ::= "bed(ws_1)" | "sink(ws_2)" | "desk(ws_3)" | "fridge(ws_4)"\n')
    assert bytes(t for t in llama.prompts[-1] if t > 1).decode().endswith('Answer: {"ranking": ["')
    fake('desk(ws_')  # max_tokens ran out inside the key: never read as ws_ anything
    with pytest.raises(RankerError, match="before its key was complete"):
        LlamaCppRanker(SAMPLED).rank("laptop", build_graph(KITCHEN), set())


def test_fake_greedy_top1_decodes_until_one_key_is_left(fake):
    """At temperature 0 no grammar is built: the key is decoded over the allowed answers, and only the tokens
    that still choose between keys are evaluated (``desk`` is the only key starting with ``d``)."""
    llama = fake('desk(ws_3)"]}')
    ranking = LlamaCppRanker(FAKE_CONFIG).rank("laptop", build_graph(KITCHEN), {"ws_0"})
    assert [c.node_id for c in ranking.candidates] == ["ws_3"] and ranking.info["raw"] == '{"ranking": ["desk(ws_3)"]}'
    assert fake.schemas == [] and ranking.info["completion_tokens"] == 1 and llama.evals[-1] > 1  # no token evaluated
    assert bytes(t for t in llama.prompts[-1] if t > 1).decode().endswith('Answer: {"ranking": ["')
    llama = fake('countertop(ws_0)"]}')  # the model wants the visited workspace: it can only name an unvisited one
    ranking = LlamaCppRanker(FAKE_CONFIG).rank("apple", build_graph(TWO_COUNTERS), {"ws_0"})
    assert ranking.info["raw"] == '{"ranking": ["countertop(ws_1)"]}' and [c.node_id for c in ranking.candidates] == ["ws_1"]
    assert ranking.info["completion_tokens"] == 1  # "c": the one unvisited countertop
    llama = fake('countertop(ws_1)"]}')
    ranking = LlamaCppRanker(FAKE_CONFIG).rank("apple", build_graph(TWO_COUNTERS), set())
    assert ranking.info["raw"] == '{"ranking": ["countertop(ws_1)"]}'
    assert ranking.info["completion_tokens"] == len("countertop(ws_1") and llama.generated == len("countertop(ws_")
    fake('countertop(ws_')  # max_tokens ran out inside the key
    config = LlamaCppConfig("/nonexistent/fake.gguf", max_tokens=5)
    with pytest.raises(RankerError, match="before its key was complete"):
        LlamaCppRanker(config).rank("apple", build_graph(TWO_COUNTERS), set())


def test_timeout_becomes_ranker_error(fake):
    fake('desk(ws_3)"]}')
    with pytest.raises(RankerError, match="no answer within"):
        LlamaCppRanker(LlamaCppConfig("/nonexistent/fake.gguf", timeout_s=0.0)).rank("apple", build_graph(KITCHEN), set())


def test_prompt_longer_than_the_context_is_an_error(fake):
    fake('desk(ws_3)"]}')
    with pytest.raises(RankerError, match="exceeds n_ctx"):
        LlamaCppRanker(LlamaCppConfig("/nonexistent/fake.gguf", n_ctx=256)).rank("apple", build_graph(KITCHEN), set())


def test_nothing_to_rank_asks_nothing(fake):
    llama = fake('desk(ws_3)"]}')
    graph = build_graph(KITCHEN)
    for ranker in (LlamaCppRanker(FAKE_CONFIG), LlamaCppLikelihoodRanker(FAKE_CONFIG)):
        assert ranker.rank("apple", graph, set(graph.workspaces)).candidates == []
    assert llama.prompts == []


def test_plain_completion_prompt_for_base_models(fake):
    llama = fake('desk(ws_3)"]}')
    graph = build_graph(KITCHEN)
    LlamaCppRanker(FAKE_CONFIG, prompt_style=PAPER).rank("laptop", graph, set())
    text = bytes(t for t in llama.prompts[-1] if t > 1).decode()
    assert llama.prompts[-1][0] == 1  # BOS
    assert text == (f"{prompts.RANKING_SYSTEM}\n\n{prompts.ranking_prompt('laptop', graph.to_paper_dict())}\n\nAnswer: "
                    '{"ranking": ["')


def test_static_prefix_is_reused_and_evaluated_alone(fake):
    llama = fake('countertop(ws_0)"]}')
    ranker = LlamaCppRanker(SAMPLED, prompt_style=PAPER)
    first = ranker.rank("laptop", build_graph(KITCHEN), set())
    second = ranker.rank("cup", build_graph(TWO_COUNTERS), set())
    head = f"{prompts.RANKING_SYSTEM}\n\n{prompts.RANKING_FORMAT_EXPLANATION}\n\n"
    assert first.info["cached_prompt_tokens"] == 0  # evaluated (alone) for the first decision
    assert second.info["cached_prompt_tokens"] >= len(head)
    assert llama.n_tokens == second.info["cached_prompt_tokens"]
    assert llama.evals == [second.info["cached_prompt_tokens"]]  # the fixed head, once, on its own


def test_reset_forgets_the_kv_cache(fake):
    llama = fake('countertop(ws_0)"]}')
    ranker = LlamaCppRanker(LlamaCppConfig("/nonexistent/fake.gguf", prefix_cache="longest"))
    ranker.reset()  # before any use: nothing to forget, nothing loaded
    ranker.rank("laptop", build_graph(KITCHEN), set())
    llama.eval([5, 6, 7])
    ranker.reset()
    assert llama.n_tokens == 0


def test_each_ranker_owns_its_kv_cache(monkeypatch):
    """One ranker's reset() leaves another's KV cache alone: each instance loads its own Llama."""
    made: list[FakeLlama] = []
    monkeypatch.setattr(runtime, "create_llama", lambda path, **kwargs: made.append(FakeLlama('bed(ws_1)"]}'))
                        or made[-1])
    monkeypatch.setattr(runtime, "make_grammar", lambda schema: "grammar")
    fake_decoding(monkeypatch)
    config = LlamaCppConfig("/nonexistent/fake.gguf", prefix_cache="longest")
    first, second = LlamaCppRanker(config), LlamaCppLikelihoodRanker(config)
    first.rank("laptop", build_graph(KITCHEN), set())
    second.runtime.llama.eval([5, 6, 7])
    assert len(made) == 2 and first.runtime.llama is not second.runtime.llama
    first.reset(0)
    assert first.runtime.llama.n_tokens == 0 and second.runtime.llama.n_tokens == 3


def test_rankers_declare_their_capabilities():
    for ranker in (LlamaCppRanker(FAKE_CONFIG), LlamaCppLikelihoodRanker(FAKE_CONFIG)):
        assert isinstance(ranker, Ranker) and isinstance(ranker, Resettable) and isinstance(ranker, UsageReporting)


def test_missing_model_file_is_fatal_not_a_fallback():
    pytest.importorskip("llama_cpp")
    with pytest.raises(FileNotFoundError, match="GGUF model not found"):
        LlamaCppRanker(LlamaCppConfig("/nonexistent/model.gguf")).rank("apple", build_graph(KITCHEN), set())


def test_missing_llama_cpp_gives_the_install_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "llama_cpp", None)  # makes `import llama_cpp` raise ImportError
    with pytest.raises(MissingDependencyError) as info:
        runtime.import_llama_cpp()
    message = str(info.value)
    assert "\n" not in message and "llama-cpp-python" in message
    assert "pip install 'hsgon-local[llamacpp]'" in message


def test_config_validation():
    with pytest.raises(ValueError):
        LlamaCppConfig("x.gguf", prefix_cache="sometimes")
    with pytest.raises(ValueError):
        LlamaCppLikelihoodRanker(LlamaCppConfig("x.gguf", chat_format="chatml"))
    with pytest.raises(ValueError):
        LlamaCppLikelihoodRanker(LlamaCppConfig("x.gguf"), reduction="max")
    with pytest.raises(ValueError):
        LlamaCppRanker(LlamaCppConfig("x.gguf"), max_ranked=0)


# ---------------------------------------------------------------- calibrated likelihood (PMI), co-occurrence, LGX


def first_token_logprobs(llama, tokens, candidates) -> dict[int, float]:
    """By hand: evaluate the whole prompt from an empty context and log-softmax its last logits."""
    import llama_cpp

    llama.reset()
    llama.eval(list(tokens))
    row = np.ctypeslib.as_array(llama_cpp.llama_get_logits_ith(llama.ctx, -1), shape=(llama.n_vocab(),)).astype(float)
    log_total = row.max() + math.log(np.exp(row - row.max()).sum())
    return {t: float(row[t] - log_total) for t in candidates}


def test_calibrated_likelihood_matches_a_hand_computation(smol_config):
    """Two workspaces with distinct names: each key is decided by its first token, so PMI is
    log P(first token | question about bread) - log P(first token | question about "anything")."""
    graph = build_graph([("countertop", ["toaster"]), ("bed", ["pillow"])])
    ranker = LlamaCppLikelihoodRanker(smol_config, calibration="pmi", prompt_style="compact")
    ranking = ranker.rank("bread", graph, set())
    model = ranker.runtime
    mode = model.prompt_mode(None)
    keys = ["countertop(ws_0)", "bed(ws_1)"]
    first = [model.llama.tokenize(k.encode(), add_bos=False, special=False)[0] for k in keys]
    by_hand = {}
    with model.lock:
        for target in ("bread", likelihood.NO_TARGET):
            question = prompts.ranking_question(target, graph, set(), style="compact")
            tokens, _ = model.render(mode, question.system, question.user, ANSWER_PREFIX)
            by_hand[target] = first_token_logprobs(model.llama, tokens, first)
        model.reset()
    for ws_id, token in zip(("ws_0", "ws_1"), first, strict=True):
        expected = by_hand["bread"][token] - by_hand[likelihood.NO_TARGET][token]
        score = next(c.score for c in ranking.candidates if c.node_id == ws_id)
        assert math.isclose(score, ranking.info["logprobs"][ws_id] - ranking.info["unconditional"][ws_id])
        assert abs(score - expected) < 0.3, (ws_id, score, expected)  # batch-split rounding only
        assert abs(ranking.info["logprobs"][ws_id] - by_hand["bread"][token]) < 0.3
    again = ranker.rank("bread", graph, set())
    assert [(c.node_id, c.score) for c in again.candidates] == [(c.node_id, c.score) for c in ranking.candidates]
    assert ranking.info["calibration"] == "pmi"
    assert ranking.info["cached_prompt_tokens"] > 0  # the blank question's graph part was reused


def test_calibration_arithmetic():
    assert likelihood.calibrated_scores([-2.0, -5.0], [-1.0, -6.5]) == [-1.0, 1.5]
    assert likelihood.instance_correction([-2.0, -2.0, -3.0], ["cabinet", "cabinet", "bed"]) == [
        -2.0 + math.log(2), -2.0 + math.log(2), -3.0]
    with pytest.raises(ValueError, match="calibration"):
        LlamaCppLikelihoodRanker(FAKE_CONFIG, calibration="softmax")


def test_cooccurrence_ranker_scores_the_target_after_each_workspace(smol_config):
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker

    graph = build_graph(KITCHEN)
    ranker = LlamaCppCooccurrenceRanker(smol_config)
    first = ranker.rank("egg", graph, {"ws_1"})
    assert sorted(c.node_id for c in first.candidates) == ["ws_0", "ws_2", "ws_3", "ws_4"]
    assert all(math.isfinite(c.score) and c.score < 0 for c in first.candidates)
    ranker.rank("book", build_graph(TWO_COUNTERS), set())
    again = ranker.rank("egg", graph, {"ws_1"})
    assert [(c.node_id, c.score) for c in again.candidates] == [(c.node_id, c.score) for c in first.candidates]
    assert likelihood.workspace_sentence(graph, "ws_0") == "Items on or in the countertop: bread, knife,"
    assert ranker.pop_usage()["requests"] == 3  # one batched decode a decision
    one_by_one = LlamaCppCooccurrenceRanker(smol_config, batched=False)
    one_by_one.rank("egg", graph, {"ws_1"})
    assert one_by_one.pop_usage()["requests"] == 4  # one evaluation a workspace


def built_decisions(scenes, count: int) -> list[tuple[str, HierarchicalSceneGraph]]:
    """Real iTHOR receptacle graphs (4 to 22 workspaces) and a target left out of each."""
    decisions = []
    for index, name in enumerate(sorted(scenes)[:count]):
        scene = scenes[name]
        target = sorted({o.type for o in scene.objects if o.pickupable})[index % 3]
        graph = receptacle_graph(scene, max_workspaces=4 + 2 * (index % 10), exclude_types=[target])
        decisions.append((target.lower(), graph))
    return decisions


def test_batched_cooccurrence_agrees_with_one_by_one_on_built_decisions(smol_config, ithor_scenes):
    """One batched decode against one evaluation per workspace, on 12 real graphs: the same best workspace and
    the same ranking wherever one-by-one scores are apart by more than llama.cpp's batch-shape noise, every score
    within that noise (most are bit-identical; see adapters/llamacpp/batch.py for why some move by ~0.1)."""
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker

    noise = 0.35
    batched, one_by_one = LlamaCppCooccurrenceRanker(smol_config), LlamaCppCooccurrenceRanker(smol_config, batched=False)
    identical = total = 0
    for target, graph in built_decisions(ithor_scenes, 12):
        fast, slow = batched.rank(target, graph, set()), one_by_one.rank(target, graph, set())
        assert fast.info["batched"] and not slow.info["batched"]
        assert fast.info["evaluated_tokens"] <= slow.info["evaluated_tokens"]  # the trie shares at least as much
        reference = {c.node_id: c.score for c in slow.candidates}
        assert {c.node_id for c in fast.candidates} == set(reference) == set(graph.workspaces)
        assert fast.best.node_id == slow.best.node_id or reference[fast.best.node_id] > slow.best.score - noise
        for better, worse in zip(fast.candidates, fast.candidates[1:], strict=False):
            assert reference[better.node_id] > reference[worse.node_id] - noise, (target, better, worse)
        for candidate in fast.candidates:
            assert abs(candidate.score - reference[candidate.node_id]) < noise
            identical += candidate.score == reference[candidate.node_id]
            total += 1
        again = batched.rank(target, graph, set())  # the same batch again: the same scores, bit for bit
        assert [(c.node_id, c.score) for c in again.candidates] == [(c.node_id, c.score) for c in fast.candidates]
    assert identical >= total // 2


def test_sequence_trie_shares_prefixes_and_splits_groups():
    from hsgon_local.adapters.llamacpp.batch import _Group

    group = _Group()
    assert group.add([1, 2, 3], scored_from=2) == 0 and group.add([1, 2, 4, 5], scored_from=3) == 1
    assert group.add([1, 2, 3], scored_from=2) == 2  # a duplicate branch: a sequence of its own, no new node
    assert [n.token for n in group.nodes] == [1, 2, 3, 4, 5]
    assert [n.sequences for n in group.nodes] == [[0, 1, 2], [0, 1, 2], [0, 2], [1], [1]]
    assert [n.wanted for n in group.nodes] == [False, False, True, False, True]
    assert group.paths == [[0, 1, 2], [0, 1, 3, 4], [0, 1, 2]] and group.cost([1, 2, 9, 9]) == 2


def test_lgx_baseline_approaches_the_object_the_model_names(fake):
    from hsgon_local.adapters.llamacpp.lgx import LlamaCppObjectRanker

    llama = fake('{"object": "laptop(obj_3)"}')
    graph = build_graph(KITCHEN)
    ranking = LlamaCppObjectRanker(FAKE_CONFIG).rank("mouse", graph, {"obj_0"})
    assert ranking.ranker == "lgx" and ranking.best.node_id == "obj_3" and ranking.best.name == "laptop"
    assert ranking.best.position == graph.objects["obj_3"].position and ranking.best.score == 1.0
    assert [c.node_id for c in ranking.candidates] == ["obj_3", "obj_1", "obj_2", "obj_4", "obj_5"]
    allowed = fake.schemas[-1]["properties"]["object"]["enum"]
    assert "bread(obj_0)" not in allowed and "laptop(obj_3)" in allowed and len(allowed) == 5
    text = bytes(t for t in llama.prompts[-1] if t > 1).decode()
    assert "Object to find: mouse" in text and "ws_" not in text  # object level: no workspaces
    fake('{"object": "sofa(obj_99)"}')
    with pytest.raises(RankerError, match="no known object"):
        LlamaCppObjectRanker(FAKE_CONFIG).rank("mouse", graph, set())
    assert LlamaCppObjectRanker(FAKE_CONFIG).rank("mouse", graph, set(graph.objects)).candidates == []


def test_lgx_baseline_on_the_real_model_names_a_seen_object(smol_config):
    from hsgon_local.adapters.llamacpp.lgx import LlamaCppObjectRanker

    graph = build_graph(KITCHEN)
    ranking = LlamaCppObjectRanker(smol_config).rank("mouse", graph, set())
    assert ranking.best.node_id in graph.objects and ranking.best.score == 1.0
    assert prompts.parse_object(ranking.info["raw"], [o.key for o in graph.objects.values()]) == ranking.best.node_id


# ---------------------------------------------------------------- greedy top-1 decoding (issue 22)

# A vocabulary a hostile user could face: every byte, pieces that span words, ids and the closing quote, a whole
# key as one token, a NUL-led piece and end-of-generation tokens (b"": never offered), multi-byte characters.
HOSTILE_PIECES = [b"", b"", b"\x00x"] + [bytes([b]) for b in range(256)] + [
    b"cab", b"cabinet", b"inet", b"(ws_", b"(ws_1", b"1)", b')"', b'"]}', b'"]', b"sink(ws_2)", "é".encode(),
    "ère".encode(), b' "hi', b'hi"', "🪴".encode()[:2], b"z", b"]}"]
HOSTILE_KEYS = ["cabinet(ws_1)", "cabinet(ws_10)", "cabinet(ws_11)", "sink(ws_2)", 'say "hi"(ws_5)', "étagère(ws_6)",
                "🪴 pot(ws_7)", "c(ws_8)", 'q"(ws_9)', 'q"x(ws_12)']


def reference_top1(keys, pieces, logits_at, max_tokens=64):
    """What a grammar matching exactly ``key + '"]}'`` allows, found by trying every token, greedy over it, stopped
    at the first closed key or when one key is left: the oracle ``greedy_top1`` is checked against."""
    answers = [(k + '"]}').encode() for k in keys]
    text, chosen = b"", []
    while True:
        alive = [i for i, a in enumerate(answers) if a.startswith(text)]
        done = [i for i in alive if len(text) > len(keys[i].encode())]
        if done or len(alive) == 1:
            return (done or alive)[0], chosen
        if len(chosen) >= max_tokens:
            return None, chosen
        row = logits_at(len(chosen))
        allowed = [t for t, p in enumerate(pieces) if p and p[0] != 0 and any(answers[i][len(text):].startswith(p)
                                                                             for i in alive)]
        token = max(allowed, key=lambda t: (row[t], -t))
        chosen.append(token)
        text += pieces[token]


def test_greedy_top1_can_only_produce_one_allowed_key_whatever_the_logits():
    """Hostile logits (random, the largest on tokens no key allows) over keys sharing prefixes, a one-token key,
    multi-token keys, keys holding quotes, unicode and a split emoji: every answer is one of the keys, decoded
    as the brute-force grammar oracle decodes it, token for token."""
    from hsgon_local.adapters.llamacpp.ranker import greedy_top1
    from hsgon_local.adapters.llamacpp.runtime import VocabularyPieces

    pieces = VocabularyPieces(HOSTILE_PIECES)
    assert pieces.spelling([b"cabinet(ws_1)"]) == sorted(
        [HOSTILE_PIECES.index(p) for p in (b"c", b"cab", b"cabinet")])
    forbidden = [0, 1, 2, HOSTILE_PIECES.index(b"z"), HOSTILE_PIECES.index(b"]}"), 3 + ord("x"), 3 + ord("]")]
    seen = set()
    for seed in range(150):
        rng = np.random.default_rng(seed)
        rows = rng.normal(0.0, 3.0, size=(64, len(HOSTILE_PIECES))).astype(np.float32)
        rows[:, forbidden] = 1e4
        rows[:, rng.integers(len(HOSTILE_PIECES), size=5)] = 7.0  # ties: the lowest id wins, as llama.cpp's greedy
        keys = [HOSTILE_KEYS[i] for i in sorted(rng.choice(len(HOSTILE_KEYS), size=rng.integers(1, 8), replace=False))]
        steps: list[int] = []

        def step(token: int, rows=rows, steps=steps) -> np.ndarray:
            steps.append(token)
            return rows[len(steps)]

        chosen, tokens = greedy_top1(keys, pieces, rows[0], step, 64)
        assert chosen is not None and (chosen, tokens) == reference_top1(keys, HOSTILE_PIECES, rows.__getitem__)
        assert (keys[chosen] + '"]}').encode().startswith(b"".join(HOSTILE_PIECES[t] for t in tokens))
        assert steps == tokens[:-1]  # each chosen token evaluated only when another choice followed
        seen.add(keys[chosen])
    assert len(seen) == len(HOSTILE_KEYS)  # every kind of key was produced


def test_greedy_top1_stops_on_max_tokens_the_deadline_or_a_vocabulary_that_cannot_spell_a_key():
    from hsgon_local.adapters.llamacpp.ranker import greedy_top1
    from hsgon_local.adapters.llamacpp.runtime import VocabularyPieces

    pieces = VocabularyPieces(HOSTILE_PIECES)
    row = np.zeros(len(HOSTILE_PIECES), dtype=np.float32)
    keys = ["cabinet(ws_10)", "cabinet(ws_11)"]
    assert greedy_top1(keys, pieces, row, lambda t: row, max_tokens=3)[0] is None
    assert greedy_top1(keys, pieces, row, lambda t: row, 64, expired=lambda: True) == (None, [])
    assert greedy_top1(["sink(ws_2)"], pieces, row, lambda t: row, 64) == (0, [])  # one key: nothing to choose
    with pytest.raises(ValueError, match="no key"):
        greedy_top1([], pieces, row, lambda t: row, 64)
    with pytest.raises(ValueError, match="no token of the vocabulary"):
        greedy_top1(["ab(ws_1)", "ac(ws_2)"], VocabularyPieces([b"a", b"x"]), np.zeros(2), lambda t: np.zeros(2), 64)


def test_fake_greedy_top1_records_valid_json_for_a_key_holding_a_quote(fake):
    from hsgon_local.adapters.llamacpp.ranker import top1_answer

    assert top1_answer("desk(ws_3)") == '{"ranking": ["desk(ws_3)"]}'
    assert json.loads(top1_answer('say "hi"(ws_5)')) == {"ranking": ['say "hi"(ws_5)']}
    fake('say "hi"(ws_0)"]}')
    graph = build_graph([('say "hi"', ["cup"]), ("say", [])])
    ranking = LlamaCppRanker(FAKE_CONFIG).rank("cup", graph, set())
    assert [c.node_id for c in ranking.candidates] == ["ws_0"]
    assert json.loads(ranking.info["raw"]) == {"ranking": ['say "hi"(ws_0)']}


def test_reset_keeps_only_a_static_prefix_evaluated_alone(fake):
    """``static`` and ``static+longest`` keep the fixed head across reset() (the same tokens evaluated alone again
    would give the same entries); ``static+longest`` also reuses the episode's longest common prefix."""
    llama = fake('countertop(ws_0)"]}')
    ranker = LlamaCppRanker(FAKE_CONFIG)
    first = ranker.rank("laptop", build_graph(KITCHEN), set())
    static = len(llama.prompts[0])  # the head, the first evaluation, on its own
    ranker.reset()
    assert llama.n_tokens == static and first.info["cached_prompt_tokens"] == 0
    again = ranker.rank("laptop", build_graph(KITCHEN), set())
    assert again.info["cached_prompt_tokens"] == static and again.info["raw"] == first.info["raw"]
    assert llama.prompts[-1] == llama.prompts[1]  # the same prompt, its rest evaluated on the same head

    llama = fake('countertop(ws_0)"]}')
    ranker = LlamaCppRanker(LlamaCppConfig("/nonexistent/fake.gguf", prefix_cache="static+longest"))
    ranker.rank("laptop", build_graph(KITCHEN), set())
    static = len(llama.prompts[0])
    follow = ranker.rank("laptop", build_graph(KITCHEN), {"ws_4"})  # the last line goes: all before it is kept
    assert follow.info["cached_prompt_tokens"] > static
    assert llama.evals[-1] == follow.info["prompt_tokens"] - follow.info["cached_prompt_tokens"]
    ranker.reset()
    assert llama.n_tokens == static
    LlamaCppRanker(LlamaCppConfig("/nonexistent/fake.gguf", prefix_cache="longest")).reset()  # nothing loaded: fine


def test_greedy_top1_chooses_as_the_grammar_does_on_built_decisions(smol_config, ithor_scenes):
    """The real SmolLM2 on 6 real iTHOR graphs, each decision then its follow-up (the first choice visited),
    under the ranker's default cache policy: the greedy decoding names the key the grammar path names, every time;
    it evaluates fewer tokens."""
    from dataclasses import replace

    config = replace(smol_config, prefix_cache="static+longest")
    greedy, grammar = LlamaCppRanker(config), LlamaCppRanker(config)
    grammar._greedy_top1 = lambda question, mode: grammar._grammar_answer(question, mode, True)
    for target, graph in built_decisions(ithor_scenes, 6):
        greedy.reset()
        grammar.reset()
        fast, slow = greedy.rank(target, graph, set()), grammar.rank(target, graph, set())
        assert fast.info["raw"] == slow.info["raw"] and fast.info["prompt_tokens"] == slow.info["prompt_tokens"]
        assert fast.info["completion_tokens"] <= slow.info["completion_tokens"]
        visited = {fast.best.node_id}
        assert greedy.rank(target, graph, visited).info["raw"] == grammar.rank(target, graph, visited).info["raw"]
