"""Rankers: the semantic score on hand-computed cases, the non-hierarchical 0.7 m ablation,
the random and nearest baselines, and the fallback from a failing model ranker."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from fakes import add_object, add_workspace

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.ranking.rankers import (
    FallbackRanker,
    NearestRanker,
    NonHierarchicalRanker,
    RandomRanker,
    SemanticRanker,
)
from hsgon_local.types import Pose, Ranking
from hsgon_local.types.interfaces import Ranker, RankerError, TextEncoder

# Similarity to the target "bread" (= e1) is the first coordinate of each unit vector.
VECTORS = {
    "bread": [1.0, 0.0, 0.0],
    "countertop": [0.6, 0.8, 0.0],  # s = 0.6
    "toaster": [0.8, 0.6, 0.0],  # s = 0.8
    "fork": [0.0, 1.0, 0.0],  # s = 0.0
    "bed": [0.0, 0.0, 1.0],  # s = 0.0
    "dining table": [1.0, 1.0, 0.0],  # s = 1/sqrt(2) after normalising
    "pillow": [0.0, 0.6, 0.8],  # s = 0.0
    "plate": [0.5, 0.0, 0.0],  # s = 1.0 after normalising
}
INV_SQRT2 = 1.0 / math.sqrt(2.0)


class FakeEncoder:
    name = "fake"

    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        self.calls.append(list(texts))
        rows = np.array([VECTORS[t] for t in texts], dtype=float)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


@pytest.fixture
def kitchen() -> HierarchicalSceneGraph:
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (1.0, 0.9, 0.0),
                  [("obj_0", "toaster", (1.0, 1.0, 0.0)), ("obj_1", "fork", (1.1, 1.0, 0.0))])
    add_workspace(graph, "ws_1", "dining table", (-2.0, 0.7, 1.0))
    add_workspace(graph, "ws_2", "bed", (3.0, 0.5, 3.0), [("obj_2", "toaster", (3.0, 0.6, 3.0))])
    return graph


def scores(ranking: Ranking) -> dict[str, float]:
    return {c.node_id: c.score for c in ranking.candidates}


@pytest.fixture(scope="module")
def minilm():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    return MiniLMTextEncoder()


# ---------------------------------------------------------------- semantic


def test_fake_encoder_is_a_text_encoder_and_rankers_are_rankers():
    assert isinstance(FakeEncoder(), TextEncoder)
    for ranker in (SemanticRanker(FakeEncoder()), NonHierarchicalRanker(FakeEncoder()), RandomRanker(), NearestRanker()):
        assert isinstance(ranker, Ranker)


def test_semantic_score_hand_computed(kitchen):
    ranking = SemanticRanker(FakeEncoder()).rank("bread", kitchen, set())
    assert ranking.ranker == "semantic" and ranking.fallback is None
    s = scores(ranking)
    assert s["ws_0"] == pytest.approx(0.6 + (0.8 + 0.0) / 2)  # 1.0
    assert s["ws_1"] == pytest.approx(INV_SQRT2)  # empty workspace: its own similarity only
    assert s["ws_2"] == pytest.approx(0.0 + 0.8)
    assert [c.node_id for c in ranking.candidates] == ["ws_0", "ws_2", "ws_1"]
    assert ranking.best.name == "countertop"
    assert ranking.best.position == kitchen.workspaces["ws_0"].position


def test_semantic_weights_are_configurable(kitchen):
    ranking = SemanticRanker(FakeEncoder(), workspace_weight=2.0, object_weight=0.5).rank("bread", kitchen, set())
    s = scores(ranking)
    assert s["ws_0"] == pytest.approx(2.0 * 0.6 + 0.5 * 0.4)  # 1.4
    assert s["ws_1"] == pytest.approx(2.0 * INV_SQRT2)  # 1.414: no object term for an empty workspace
    assert s["ws_2"] == pytest.approx(0.5 * 0.8)
    assert [c.node_id for c in ranking.candidates] == ["ws_1", "ws_0", "ws_2"]
    only_objects = SemanticRanker(FakeEncoder(), workspace_weight=0.0).rank("bread", kitchen, set())
    assert scores(only_objects) == pytest.approx({"ws_0": 0.4, "ws_1": 0.0, "ws_2": 0.8})


def test_semantic_skips_visited(kitchen):
    ranking = SemanticRanker(FakeEncoder()).rank("bread", kitchen, {"ws_0", "ws_2"})
    assert [c.node_id for c in ranking.candidates] == ["ws_1"]
    assert SemanticRanker(FakeEncoder()).rank("bread", kitchen, {"ws_0", "ws_1", "ws_2"}).candidates == []


def test_semantic_encodes_once_per_ranking(kitchen):
    encoder = FakeEncoder()
    SemanticRanker(encoder).rank("bread", kitchen, set())
    assert encoder.calls == [["bread", "bed", "countertop", "dining table", "fork", "toaster"]]


def test_semantic_empty_graph():
    ranking = SemanticRanker(FakeEncoder()).rank("bread", HierarchicalSceneGraph(), set())
    assert ranking.candidates == [] and ranking.best is None


def test_ties_broken_by_numeric_id():
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_10", "countertop", (0, 0, 0))
    add_workspace(graph, "ws_2", "countertop", (1, 0, 0))
    add_workspace(graph, "ws_9", "countertop", (2, 0, 0))
    ranking = SemanticRanker(FakeEncoder()).rank("bread", graph, set())
    assert [c.node_id for c in ranking.candidates] == ["ws_2", "ws_9", "ws_10"]
    assert len({c.score for c in ranking.candidates}) == 1


def test_semantic_with_minilm_matches_the_formula(minilm, kitchen):
    ranking = SemanticRanker(minilm).rank("bread", kitchen, set())
    vectors = dict(zip(["bread", "countertop", "toaster", "fork", "dining table", "bed"],
                       minilm.encode(["bread", "countertop", "toaster", "fork", "dining table", "bed"]), strict=True))

    def s(name: str) -> float:
        return float(np.dot(vectors["bread"], vectors[name]))

    expected = {"ws_0": s("countertop") + (s("toaster") + s("fork")) / 2, "ws_1": s("dining table"),
                "ws_2": s("bed") + s("toaster")}
    assert scores(ranking) == pytest.approx(expected, abs=1e-5)
    # a kitchen counter with a toaster is a better guess for bread than a bed with a pillow
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "bed", (0, 0, 0), [("obj_0", "pillow", (0, 0, 0))])
    add_workspace(graph, "ws_1", "countertop", (1, 0, 0), [("obj_1", "toaster", (1, 0, 0))])
    assert SemanticRanker(minilm).rank("bread", graph, set()).best.node_id == "ws_1"


# ---------------------------------------------------------------- non-hierarchical


def nonhier_graph() -> HierarchicalSceneGraph:
    graph = HierarchicalSceneGraph()
    add_object(graph, "obj_0", "toaster", (0.0, 1.0, 0.0))  # s = 0.8
    add_object(graph, "obj_1", "fork", (0.69, 1.0, 0.0))  # s = 0.0, 0.69 m from obj_0: a neighbour
    add_object(graph, "obj_2", "toaster", (-0.71, 1.0, 0.0))  # s = 0.8, 0.71 m from obj_0: not a neighbour
    return graph


def test_nonhier_radius_07m():
    ranking = NonHierarchicalRanker(FakeEncoder()).rank("bread", nonhier_graph(), set())
    assert ranking.ranker == "nonhier"
    s = scores(ranking)
    assert s["obj_0"] == pytest.approx((0.8 + 0.0) / 2)  # itself and obj_1 (0.69 m); obj_2 (0.71 m) left out
    assert s["obj_1"] == pytest.approx((0.8 + 0.0) / 2)  # itself and obj_0; obj_2 is 1.4 m away
    assert s["obj_2"] == pytest.approx(0.8)  # alone
    assert [c.node_id for c in ranking.candidates] == ["obj_2", "obj_0", "obj_1"]  # obj_0/obj_1 tie: by id


def test_nonhier_radius_configurable_and_3d():
    s = scores(NonHierarchicalRanker(FakeEncoder(), radius=0.72).rank("bread", nonhier_graph(), set()))
    assert s["obj_0"] == pytest.approx((0.8 + 0.0 + 0.8) / 3)
    graph = HierarchicalSceneGraph()
    add_object(graph, "obj_0", "toaster", (0.0, 0.0, 0.0))
    add_object(graph, "obj_1", "fork", (0.5, 0.5, 0.0))  # 0.707 m in 3D: out of a 0.7 m radius
    assert scores(NonHierarchicalRanker(FakeEncoder()).rank("bread", graph, set()))["obj_0"] == pytest.approx(0.8)


def test_nonhier_visited_objects_are_skipped_but_still_count_as_neighbours():
    ranking = NonHierarchicalRanker(FakeEncoder()).rank("bread", nonhier_graph(), {"obj_2", "obj_1"})
    assert [c.node_id for c in ranking.candidates] == ["obj_0"]
    assert ranking.candidates[0].score == pytest.approx(0.4)


def test_nonhier_empty_graph():
    assert NonHierarchicalRanker(FakeEncoder()).rank("bread", HierarchicalSceneGraph(), set()).candidates == []


# ---------------------------------------------------------------- random and nearest


def many_workspaces(n: int = 8) -> HierarchicalSceneGraph:
    graph = HierarchicalSceneGraph()
    for k in range(n):
        add_workspace(graph, f"ws_{k}", "countertop", (float(k), 0.9, 0.0))
    return graph


def order(ranking: Ranking) -> list[str]:
    return [c.node_id for c in ranking.candidates]


def test_random_ranker_is_seeded_and_reproducible():
    graph = many_workspaces()
    a, b = RandomRanker(seed=5), RandomRanker(seed=5)
    first = [order(a.rank("bread", graph, set())) for _ in range(3)]
    assert first == [order(b.rank("bread", graph, set())) for _ in range(3)]
    a.reset(5)
    assert [order(a.rank("bread", graph, set())) for _ in range(3)] == first
    assert sorted(first[0]) == sorted(graph.workspaces)
    # different seeds give different orders (8! orders: a collision over 3 draws is vanishingly unlikely)
    c = RandomRanker(seed=6)
    assert [order(c.rank("bread", graph, set())) for _ in range(3)] != first


def test_random_ranker_scores_and_visited():
    graph = many_workspaces(4)
    ranking = RandomRanker(seed=1).rank("bread", graph, {"ws_0", "ws_3"})
    assert ranking.ranker == "random"
    assert sorted(order(ranking)) == ["ws_1", "ws_2"]
    assert [c.score for c in ranking.candidates] == [1.0, 0.5]


def test_nearest_ranker_uses_set_pose():
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (2.0, 0.9, 0.0))
    add_workspace(graph, "ws_1", "bed", (0.0, 5.0, 1.0))  # high up, but near on the floor
    add_workspace(graph, "ws_2", "desk", (-3.0, 0.9, -3.0))
    ranker = NearestRanker()
    ranker.set_pose(Pose(0.0, 0.9, 0.0))
    ranking = ranker.rank("bread", graph, set())
    assert order(ranking) == ["ws_1", "ws_0", "ws_2"]
    assert [c.score for c in ranking.candidates] == pytest.approx([-1.0, -2.0, -math.hypot(3, 3)])
    ranker.set_pose(Pose(-2.5, 0.9, -2.5))
    assert order(ranker.rank("bread", graph, set())) == ["ws_2", "ws_1", "ws_0"]
    assert order(ranker.rank("bread", graph, {"ws_2"})) == ["ws_1", "ws_0"]


# ---------------------------------------------------------------- fallback


class FailingRanker:
    name = "llm"

    def __init__(self, error: Exception) -> None:
        self.error, self.calls, self.seeds = error, 0, []

    def rank(self, target, graph, visited) -> Ranking:
        self.calls += 1
        raise self.error

    def reset(self, seed: int) -> None:
        self.seeds.append(seed)

    def pop_usage(self) -> dict[str, float]:
        return {"requests": 1.0}


class ReversingRanker:
    name = "llm"

    def rank(self, target, graph, visited) -> Ranking:
        from hsgon_local.types import Candidate

        ids = sorted((w for w in graph.workspaces if w not in visited), reverse=True)
        return Ranking([Candidate(i, graph.workspaces[i].name, 0.0, graph.workspaces[i].position) for i in ids], "llm")


def test_fallback_on_ranker_error_uses_semantic_and_says_why(kitchen):
    primary = FailingRanker(RankerError("timed out after 30 s"))
    ranker = FallbackRanker(primary, SemanticRanker(FakeEncoder()))
    assert ranker.name == "llm"
    ranking = ranker.rank("bread", kitchen, {"ws_1"})
    assert primary.calls == 1
    assert order(ranking) == ["ws_0", "ws_2"]
    assert scores(ranking) == pytest.approx({"ws_0": 1.0, "ws_2": 0.8})
    assert ranking.fallback is not None
    assert "llm" in ranking.fallback and "timed out after 30 s" in ranking.fallback and "semantic" in ranking.fallback


def test_fallback_passes_a_good_answer_through(kitchen):
    ranking = FallbackRanker(ReversingRanker(), SemanticRanker(FakeEncoder())).rank("bread", kitchen, set())
    assert order(ranking) == ["ws_2", "ws_1", "ws_0"]
    assert ranking.fallback is None and ranking.ranker == "llm"


def test_fallback_other_errors_propagate(kitchen):
    ranker = FallbackRanker(FailingRanker(KeyError("bug")), SemanticRanker(FakeEncoder()))
    with pytest.raises(KeyError):
        ranker.rank("bread", kitchen, set())


def test_fallback_does_not_ask_the_model_when_nothing_is_left(kitchen):
    primary = FailingRanker(RankerError("unused"))
    ranker = FallbackRanker(primary, SemanticRanker(FakeEncoder()))
    ranking = ranker.rank("bread", kitchen, {"ws_0", "ws_1", "ws_2"})
    assert ranking.candidates == [] and primary.calls == 0
    assert ranker.rank("bread", HierarchicalSceneGraph(), set()).candidates == []


def test_fallback_forwards_reset_and_usage_to_the_primary():
    primary = FailingRanker(RankerError("x"))
    ranker = FallbackRanker(primary, SemanticRanker(FakeEncoder()))
    ranker.reset(7)
    assert primary.seeds == [7]
    assert ranker.pop_usage() == {"requests": 1.0}
    plain = FallbackRanker(ReversingRanker(), SemanticRanker(FakeEncoder()))
    plain.reset(3)  # declared on every FallbackRanker; a primary without state is simply not reset
    assert plain.pop_usage() == {}
    assert not hasattr(plain, "__getattr__")
