"""Each job once per step: every detection is associated with the graph once per frame (also when a keyed LVLM
needs its graph object before naming it), and the ranker is asked once per decision, to rank (rooms are named by
the room layer's namer)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import pytest

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.ranking.rankers import SemanticRanker, TextRoomNamer

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def encoder():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("tokenizers")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    return MiniLMTextEncoder()


def _counting(monkeypatch: pytest.MonkeyPatch, calls: Counter, cls: type, name: str) -> None:
    original = getattr(cls, name)

    def counted(self, *args, **kwargs):
        calls[f"{cls.__name__}.{name}"] += 1
        if name == "associate":
            calls["objects associated"] += len(args[0])
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, name, counted)


def test_each_detection_is_associated_once_per_frame_with_a_keyed_lvlm_too(ithor_scenes, encoder, monkeypatch) -> None:
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
    from hsgon_local.perception.lvlm_cache import InstanceCachedLVLM
    from hsgon_local.perception.pipeline import Perception

    calls: Counter = Counter()
    for name in ("match_object", "associate", "merge"):
        _counting(monkeypatch, calls, HierarchicalSceneGraph, name)
    env = OfflineEnvironment(ithor_scenes)
    spec = EpisodeSpec("FloorPlan1", "Kettle")
    results = {}
    for keyed in (False, True):
        calls.clear()
        lvlm = InstanceCachedLVLM(OracleWorkspaceLVLM()) if keyed else OracleWorkspaceLVLM()
        agent = HSGONAgent(Perception(OracleDetector(), lvlm, OracleSegmenter()), SemanticRanker(encoder))
        results[keyed] = run_episode(env, agent, spec, SETTINGS["constrained"])
        frames = results[keyed].queries["frames"]
        assert calls["HierarchicalSceneGraph.merge"] == calls["HierarchicalSceneGraph.associate"] == frames
        assert calls["HierarchicalSceneGraph.match_object"] == calls["objects associated"] > frames  # once each
    assert results[True].queries["lvlm_cache_hits"] > 0  # the keys the one association gave were used
    assert results[True].queries["lvlm_objects"] == results[False].queries["lvlm_objects"]


class CountingRanker(SemanticRanker):
    """The semantic ranker, counting what it is asked; it could also name rooms (the old agent asked it to)."""

    def __init__(self, encoder) -> None:
        super().__init__(encoder)
        self.calls: Counter = Counter()

    def rank(self, target, graph, visited):
        self.calls["rank"] += 1
        return super().rank(target, graph, visited)

    def name_room(self, names: Sequence[str]) -> str:
        self.calls["name_room"] += 1
        return TextRoomNamer(self.similarity.encoder).name_room(names)


def test_the_ranker_is_asked_once_per_decision_and_rooms_are_named_by_the_room_namer(encoder, monkeypatch) -> None:
    from hsgon_local.agent.assembly import make_agent, make_backend
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.episodes import load_episodes
    from hsgon_local.evaluation.runner import SETTINGS, run_episode
    from hsgon_local.world.scenes import load_scenes

    named: Counter = Counter()
    _counting(monkeypatch, named, TextRoomNamer, "name_room")
    env = OfflineEnvironment(load_scenes(ROOT / "benchmarks" / "houses_v1.json.gz"))
    spec = next(s for s in load_episodes(ROOT / "benchmarks" / "episodes_houses_v1.json") if s.scene == "House020")
    backend = make_backend(make_run_config("local"), text_encoder=encoder)
    plain = run_episode(env, make_agent(backend), spec, SETTINGS["unconstrained"], max_steps=10)
    backend.ranker = ranker = CountingRanker(encoder)
    named.clear()
    counted = run_episode(env, make_agent(backend), spec, SETTINGS["unconstrained"], max_steps=10)
    assert ranker.calls == Counter(rank=counted.queries["rank_decisions"])  # nothing but rank, once per decision
    assert named["TextRoomNamer.name_room"] > 0  # two rooms or more were seen, and named by the room layer's namer
    assert (counted.steps, counted.graph) == (plain.steps, plain.graph)
