"""The room layer (issue 11, item 5): rooms from the observed floor, one room per workspace, room names, the
semantic room term and the LLM dictionary's room level."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from conftest import skip_or_fail
from fakes import add_object, add_workspace

from hsgon_local.agent.hsgon_agent import build_rooms, ray_mask, sight_mask
from hsgon_local.config.run_config import ConfigError
from hsgon_local.graph.nodes import RoomNode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.ranking.prompts import ROOM_LEVEL_EXPLANATION, compact_graph_dict, ranking_prompt, ranking_question
from hsgon_local.ranking.rankers import UNNAMED_ROOM, RoomNamer, SemanticRanker, TextRoomNamer
from hsgon_local.types import Intrinsics, Observation, Pose

GRID = 0.25
ROOT = Path(__file__).resolve().parents[2]


class TableEncoder:
    """A TextEncoder with hand-set cosines: each listed text is ``a * e0 + b * e_k`` (unit norm, its own axis
    k), so its cosine with the target (``e0``) is ``a``; unlisted texts get their own axis (cosine 0)."""

    name = "table"

    def __init__(self, target: str, to_target: dict[str, float]) -> None:
        self.target, self.to_target = target, to_target
        self.calls: list[list[str]] = []

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        self.calls.append(list(texts))
        names = sorted({*self.to_target, *texts, self.target})
        out = np.zeros((len(texts), len(names) + 1))
        for row, text in enumerate(texts):
            a = 1.0 if text == self.target else self.to_target.get(text, 0.0)
            out[row, 0] = a
            out[row, 1 + names.index(text)] = math.sqrt(max(0.0, 1.0 - a * a))
        return out


COSINES = {"desk": 0.5, "countertop": 0.4, "bed": 0.1, "sink": 0.3, "kitchen": 0.9, "bedroom": 0.1}


def _two_room_graph() -> HierarchicalSceneGraph:
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (0.0, 0.9, 0.0))
    add_workspace(graph, "ws_1", "desk", (4.0, 0.7, 0.0))
    add_workspace(graph, "ws_2", "bed", (4.5, 0.5, 1.0))
    return graph


# ---------------------------------------------------------------- the semantic room term


def test_in_a_single_room_the_room_term_changes_nothing() -> None:
    graph = _two_room_graph()
    without = SemanticRanker(TableEncoder("bread", COSINES), room_weight=0.0).rank("bread", graph, set())
    graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0", "ws_1", "ws_2"], 20.0)])
    for weight in (0.0, 1.0, 25.0):
        ranking = SemanticRanker(TableEncoder("bread", COSINES), room_weight=weight).rank("bread", graph, set())
        assert ranking.candidates == without.candidates  # the same order and the very same floats
    # the term is skipped, not added as zeros: the encoder is asked exactly what it was asked without rooms
    plain, roomy = TableEncoder("bread", COSINES), TableEncoder("bread", COSINES)
    SemanticRanker(plain, room_weight=0.0).rank("bread", _two_room_graph(), set())
    SemanticRanker(roomy, room_weight=1.0).rank("bread", graph, set())
    assert plain.calls == roomy.calls


def test_in_two_rooms_the_room_term_moves_the_ranking_to_the_room_that_matches_the_target() -> None:
    graph = _two_room_graph()
    graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0"], 10.0), RoomNode("room_1", "bedroom", ["ws_1", "ws_2"], 12.0)])
    without = SemanticRanker(TableEncoder("bread", COSINES), room_weight=0.0).rank("bread", graph, set())
    assert [c.node_id for c in without.candidates] == ["ws_1", "ws_0", "ws_2"]  # the desk (0.5) beats the countertop
    ranking = SemanticRanker(TableEncoder("bread", COSINES), room_weight=1.0).rank("bread", graph, set())
    assert [c.node_id for c in ranking.candidates] == ["ws_0", "ws_1", "ws_2"]
    scores = {c.node_id: c.score for c in ranking.candidates}
    assert scores["ws_0"] == pytest.approx(0.4)  # the best room's workspaces keep S_i
    assert scores["ws_1"] == pytest.approx(0.5 + (0.1 - 0.9))  # the others lose w_room * (s(best) - s(their room))
    # once the kitchen is searched, only the bedroom is open: one room left, no term
    rest = SemanticRanker(TableEncoder("bread", COSINES), room_weight=1.0).rank("bread", graph, {"ws_0"})
    assert [(c.node_id, c.score) for c in rest.candidates] == [(c.node_id, c.score) for c in without.candidates
                                                               if c.node_id != "ws_0"]


def test_a_room_weight_that_is_negative_or_not_a_number_is_refused() -> None:
    for weight in (-0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="room_weight"):
            SemanticRanker(TableEncoder("bread", COSINES), room_weight=weight)
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.ranking.config import SemanticConfig

    with pytest.raises(ConfigError, match=r"SemanticConfig.room_weight must be in \[0, 1000\]"):
        SemanticConfig(room_weight=-1.0)
    with pytest.raises(ConfigError, match="--room-weight"):
        make_run_config(room_weight=-1.0)
    assert SemanticConfig().room_weight == 1.0  # the documented a-priori default


def test_the_room_weight_flag_reaches_the_semantic_ranker() -> None:
    from hsgon_local.config.run_config import apply_field_flag, field_flags, make_run_config

    spec = {f.flag: f for f in field_flags()}["--room-weight"]
    assert spec.targets == (("semantic", "room_weight"),) and "0 = no room layer" in spec.help
    config, applied = apply_field_flag(make_run_config("local", "semantic"), spec, 0.0)
    assert applied and config.ranker.room_weight == 0.0


# ---------------------------------------------------------------- names


def test_a_room_is_named_by_its_contents() -> None:
    cosines = {("kitchen", "countertop"): 0.8, ("kitchen", "sink"): 0.7, ("bedroom", "bed"): 0.9}

    class PairEncoder:  # cosines between named pairs, 0 otherwise
        name = "pairs"

        def encode(self, texts: Sequence[str]) -> np.ndarray:
            rooms = ["kitchen", "bedroom", "living room", "bathroom"]
            things = sorted({t for pair in cosines for t in pair} - set(rooms) | set(texts) - set(rooms))
            out = np.zeros((len(texts), len(rooms) + len(things)))
            for row, text in enumerate(texts):
                if text in rooms:
                    out[row, rooms.index(text)] = 1.0
                    continue
                for k, room in enumerate(rooms):
                    out[row, k] = cosines.get((room, text), 0.0)
                out[row, len(rooms) + things.index(text)] = math.sqrt(1.0 - float(out[row, :4] @ out[row, :4]))
            return out

    namer = TextRoomNamer(PairEncoder(), room_prompt="{}", item_prompt="{}")  # the bare names: the pairs' texts
    assert namer.name_room(["countertop", "sink", "sink"]) == "kitchen"
    assert namer.name_room(["bed", "lamp"]) == "bedroom"
    assert namer.name_room([]) == UNNAMED_ROOM
    assert namer.name_room(["lamp"]) == "kitchen"  # all cosines 0: the first listed name
    with pytest.raises(ValueError, match="room names"):
        TextRoomNamer(PairEncoder(), room_names=())


# ---------------------------------------------------------------- rooms from the observed floor


def _rows(rows: list[str]) -> ReachableGrid:
    """'#' = reachable; row k is z = k, column i is x = i (grid units)."""
    return ReachableGrid(np.array([(i * GRID, k * GRID) for k, row in enumerate(rows) for i, ch in enumerate(row)
                                   if ch == "#"]))


# Two 8 x 8 rooms, 2 cells of wall between them, a one-point-wide doorway 2 cells deep in row 3.
TWO_ROOMS = _rows(["########  ########"] * 3 + ["##################"] + ["########  ########"] * 4)


class FixedNamer:
    def __init__(self, rules: dict[str, str]) -> None:
        self.rules, self.calls = rules, 0

    def name_room(self, names: Sequence[str]) -> str:
        self.calls += 1
        return next((room for thing, room in self.rules.items() if thing in names), "kitchen")


def test_a_room_never_seen_has_no_node_and_its_workspaces_go_to_the_room_seen() -> None:
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (0.5, 0.9, 1.8))
    add_workspace(graph, "ws_1", "bed", (3.5, 0.5, 1.0))  # in the right-hand room
    corner = (0.25, 1.75)  # the left room's far corner: 1.2 m reaches neither the doorway nor the other room
    observed = sight_mask(TWO_ROOMS, corner, 1.2)
    assert observed.any() and not (TWO_ROOMS.points[observed][:, 0] > 2.0).any()
    namer = FixedNamer({"bed": "bedroom"})
    rooms = build_rooms(graph, TWO_ROOMS, observed, namer)
    assert [(r.id, r.workspace_ids) for r in rooms] == [("room_0", ["ws_0", "ws_1"])]
    assert rooms[0].name == UNNAMED_ROOM and namer.calls == 0  # one room: its name is never used, never asked
    # a scan in the right-hand room observes it: now there are two rooms
    observed |= sight_mask(TWO_ROOMS, (3.75, 1.0), 1.2)
    rooms = build_rooms(graph, TWO_ROOMS, observed, namer)
    assert [(r.key, r.workspace_ids) for r in rooms] == [("kitchen(room_0)", ["ws_0"]), ("bedroom(room_1)", ["ws_1"])]
    graph.set_rooms(rooms)
    assert graph.room_of("ws_1").name == "bedroom"


class RecordingNamer:
    def __init__(self) -> None:
        self.asked: list[list[str]] = []

    def name_room(self, names: Sequence[str]) -> str:
        self.asked.append(sorted(names))
        return "kitchen"


def test_an_object_on_no_workspace_names_the_room_it_stands_in_and_joins_no_room() -> None:
    """A toilet or a bed stands on the floor (no workspace holds it): its name joins the names of the room of the
    observed point nearest it, never another room's, and no room's workspaces."""
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "countertop", (0.5, 0.9, 1.8), [("obj_0", "bowl", (0.5, 1.0, 1.8))])
    add_workspace(graph, "ws_1", "shelf", (3.5, 0.5, 1.0))
    add_object(graph, "obj_1", "toilet", (4.0, 0.4, 0.5))  # on the floor of the right-hand room
    namer = RecordingNamer()
    rooms = build_rooms(graph, TWO_ROOMS, np.ones(len(TWO_ROOMS.points), dtype=bool), namer)
    assert namer.asked == [["bowl", "countertop"], ["shelf", "toilet"]]
    assert [r.workspace_ids for r in rooms] == [["ws_0"], ["ws_1"]]
    graph.workspaces.clear()  # a room that holds only a standing object is still named from it
    namer.asked.clear()
    build_rooms(graph, TWO_ROOMS, np.ones(len(TWO_ROOMS.points), dtype=bool), namer)
    assert namer.asked == [["toilet"]]


def test_the_floor_behind_a_wall_is_not_in_sight_however_near() -> None:
    beside_wall = (1.75, 1.75)  # the left room's last column, 0.75 m from the right room's first
    observed = sight_mask(TWO_ROOMS, beside_wall, 1.2)
    across = [i for i, (x, z) in enumerate(TWO_ROOMS.points) if x == 2.5 and z == 1.75]
    assert across and not observed[across].any()
    assert observed[[i for i, (x, z) in enumerate(TWO_ROOMS.points) if x == 1.0 and z == 1.75]].all()
    assert sight_mask(TWO_ROOMS, beside_wall, None).sum() >= observed.sum()  # no range: only walls limit it


def test_depth_rays_observe_the_floor_they_pass_over_and_nothing_past_what_they_hit() -> None:
    grid = ReachableGrid(np.array([(x * GRID, z * GRID) for x in range(-8, 9) for z in range(-8, 9)]))
    from hsgon_local.agent.hsgon_agent import FloorLookup

    lookup = FloorLookup(grid)
    intrinsics = Intrinsics(32, 32, 90.0)

    def frame(depth: float) -> Observation:
        return Observation(np.zeros((32, 32, 3), np.uint8), np.full((32, 32), depth, np.float32),
                           Pose(0.0, 0.0, 0.0, yaw=0.0, horizon=0.0), intrinsics)

    seen = ray_mask(frame(1.0), lookup, len(grid.points), 1.2)
    at = {(round(x / GRID), round(z / GRID)): i for i, (x, z) in enumerate(grid.points)}
    seen_cells = {cell for cell, i in at.items() if seen[i]}
    assert {(0, 0), (0, 2), (1, 4), (-1, 4)} <= seen_cells  # from the camera to the wall 1 m ahead
    assert all(0 <= j <= 4 for _, j in seen_cells)  # nothing past the wall or behind the camera
    assert all(abs(i) <= j + 1 for i, j in seen_cells)  # nothing outside the 90-degree view
    assert not ray_mask(frame(2.0), lookup, len(grid.points), 1.2).any()  # beyond the range: not perceived
    assert not ray_mask(frame(0.0), lookup, len(grid.points), None).any()  # no reading says nothing


def test_each_workspace_is_in_exactly_one_room() -> None:
    rng = np.random.default_rng(3)
    graph = HierarchicalSceneGraph()
    for k in range(25):  # scattered over both rooms, the wall and beyond the grid
        add_workspace(graph, f"ws_{k}", "shelf", (float(rng.uniform(-1, 5.5)), 0.5, float(rng.uniform(-1, 3))))
    observed = sight_mask(TWO_ROOMS, (0.25, 0.25), None) | sight_mask(TWO_ROOMS, (4.25, 1.5), None)
    rooms = build_rooms(graph, TWO_ROOMS, observed, FixedNamer({}))
    assert len(rooms) == 2
    held = [ws for room in rooms for ws in room.workspace_ids]
    assert sorted(held) == sorted(graph.workspaces) and len(held) == len(set(held))
    graph.set_rooms(rooms)
    assert all(graph.room_of(ws_id) is not None for ws_id in graph.workspaces)


def test_set_rooms_refuses_a_workspace_in_two_rooms_or_in_none() -> None:
    graph = _two_room_graph()
    with pytest.raises(ValueError, match="ws_0 is in two rooms"):
        graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0", "ws_1", "ws_2"], 1.0),
                         RoomNode("room_1", "bedroom", ["ws_0"], 1.0)])
    with pytest.raises(ValueError, match="in no room"):
        graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0"], 1.0)])
    with pytest.raises(ValueError, match="not a workspace"):
        graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0", "ws_1", "ws_2", "ws_9"], 1.0)])
    graph.set_rooms([])  # no rooms is fine: the layer is not built yet
    assert graph.rooms == {} and graph.room_of("ws_0") is None


def test_no_observed_floor_gives_no_room() -> None:
    graph = _two_room_graph()
    assert build_rooms(graph, TWO_ROOMS, np.zeros(len(TWO_ROOMS.points), dtype=bool), None) == []


# ---------------------------------------------------------------- the LLM dictionary


def test_the_llm_dictionary_has_the_room_level_with_two_rooms_and_not_with_one() -> None:
    graph = _two_room_graph()
    flat_paper = ranking_question("bread", graph, style="paper")
    flat_compact = ranking_question("bread", graph, style="compact")
    graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0", "ws_1", "ws_2"], 20.0)])
    assert graph.room_keys() is None and graph.to_room_dict() == graph.to_paper_dict()
    assert ranking_question("bread", graph, style="paper") == flat_paper  # one room: the paper's prompt, unchanged
    assert ranking_question("bread", graph, style="compact") == flat_compact
    assert flat_paper.user == ranking_prompt("bread", graph.to_paper_dict())

    graph.set_rooms([RoomNode("room_0", "kitchen", ["ws_0"], 10.0), RoomNode("room_1", "bedroom", ["ws_1", "ws_2"], 12.0)])
    assert graph.to_room_dict() == {"kitchen(room_0)": {"countertop(ws_0)": []},
                                    "bedroom(room_1)": {"desk(ws_1)": [], "bed(ws_2)": []}}
    paper = ranking_question("bread", graph, style="paper")
    assert json.dumps(graph.to_room_dict()) in paper.user and ROOM_LEVEL_EXPLANATION in paper.user
    assert paper.keys == flat_paper.keys  # the answer still ranks workspaces
    compact = ranking_question("bread", graph, {"ws_0"}, style="compact")
    assert "kitchen(room_0)" not in compact.user and "bedroom(room_1):\n  desk(ws_1): nothing seen" in compact.user
    assert compact_graph_dict(graph, rooms=graph.room_keys())["kitchen(room_0)"] == {"countertop(ws_0)": []}
    assert ranking_question("bread", graph, style="paper", room_level=False) == flat_paper
    assert json.loads(graph.dumps())["rooms"][1] == {"id": "room_1", "name": "bedroom", "area": 12.0,
                                                     "workspaces": ["ws_1", "ws_2"]}


# ---------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def encoder(minilm_encoder):
    return minilm_encoder


def _oracle_agent(ranker: SemanticRanker):
    """A run's agent: oracle perception, rooms named by the room layer's namer over the ranker's encoder."""
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.perception.pipeline import Perception

    return HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), ranker,
                      room_namer=TextRoomNamer(ranker.similarity.encoder))


def test_a_house_episode_builds_rooms_from_what_the_agent_saw(encoder) -> None:
    """The committed house set: rooms appear as the agent sees them, every room big enough, every workspace in one."""
    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.episodes import load_episodes
    from hsgon_local.evaluation.runner import SETTINGS, run_episode
    from hsgon_local.world.scenes import load_scenes

    builds: list[tuple[int, int, int]] = []

    class Watching(HSGONAgent):
        def decide(self, observation):
            action = super().decide(observation)
            held = [ws for room in self.graph.rooms.values() for ws in room.workspace_ids]
            assert sorted(held) == sorted(self.graph.workspaces) and len(held) == len(set(held))
            assert all(room.area >= 1.5 for room in self.graph.rooms.values())
            builds.append((len(self.graph.rooms), int(self.observed().sum()), len(self.grid.points)))
            return action

    env = OfflineEnvironment(load_scenes(ROOT / "benchmarks" / "houses_v1.json.gz"))
    spec = next(s for s in load_episodes(ROOT / "benchmarks" / "episodes_houses_v1.json") if s.scene == "House020")
    plain = _oracle_agent(SemanticRanker(encoder))
    agent = Watching(plain.perception, SemanticRanker(encoder), room_namer=TextRoomNamer(encoder))
    run_episode(env, agent, spec, SETTINGS["unconstrained"], max_steps=10)
    assert builds[0][0] == 1 and max(count for count, _, _ in builds) >= 2  # the second room once seen through a door
    assert all(seen < total for _, seen, total in builds[:1])  # the first scan does not observe the whole house


def test_ithor_rooms_step_identically_with_and_without_the_room_term(ithor_scenes, encoder) -> None:
    """Single real rooms: the steps of a few committed episodes are the same with room_weight 0 and 1."""
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.episodes import load_episodes
    from hsgon_local.evaluation.runner import SETTINGS, run_episode

    env = OfflineEnvironment(ithor_scenes)
    for spec in load_episodes(ROOT / "benchmarks" / "episodes_ithor_v1.json")[::60]:
        for setting in ("constrained", "unconstrained"):
            results = [run_episode(env, _oracle_agent(SemanticRanker(encoder, room_weight=w)), spec, SETTINGS[setting])
                       for w in (0.0, 1.0)]
            assert results[0].steps == results[1].steps and results[0].graph == results[1].graph


def test_rooms_are_named_by_the_room_namer_never_by_the_ranker(encoder) -> None:
    """The ranker ranks; the room layer's namer names the rooms. A run's backend brings one over its text encoder
    (whichever ranker it has, a model ranker behind the semantic fallback too); an agent given none leaves them
    unnamed."""
    from fakes import BuggyRanker

    from hsgon_local.agent.assembly import make_agent, make_backend
    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.perception.pipeline import Perception
    from hsgon_local.ranking.rankers import FallbackRanker, NearestRanker, RoomNamer

    fallback = FallbackRanker(BuggyRanker(), SemanticRanker(TableEncoder("bread", {})))
    assert not isinstance(fallback, RoomNamer) and not isinstance(SemanticRanker(encoder), RoomNamer)
    for ranker in ("semantic", "nearest", "random"):
        backend = make_backend(make_run_config("local", ranker), text_encoder=encoder)
        assert isinstance(backend.room_namer, TextRoomNamer) and backend.room_namer.encoder is encoder
        assert make_agent(backend)._room_namer is backend.room_namer
    perception = Perception(None, None, None)  # type: ignore[arg-type]
    assert HSGONAgent(perception, fallback)._room_namer is None  # no namer given: rooms stay "room"
    namer = FixedNamer({})
    assert HSGONAgent(perception, NearestRanker(), room_namer=namer)._room_namer is namer


# ---------------------------------------------------------------- two doors, rooms of different types (issue 24, item 5)

# A hub with two doors, 2 m x 2 m rooms: the left room's doorway in row 3, the right room's in row 5 (one point wide,
# 2 cells of wall deep), so segmentation finds three rooms joined by two doorways.
_WALLS = "########  ########  ########"
TWO_DOORS = _rows([_WALLS] * 3 + ["##################  ########", _WALLS, "########  ##################"] + [_WALLS] * 2)


def two_doors_graph(namer: RoomNamer) -> tuple[HierarchicalSceneGraph, set[str]]:
    """What the agent holds after a scan in the hub: through each door a cabinet (the same name, nothing seen in
    either), and beside each the workspace that names its room (a fridge: kitchen; a toilet: bathroom), both already
    searched, as is the hub's sofa. The rooms come from the observed floor, named by ``namer``."""
    graph = HierarchicalSceneGraph()
    add_workspace(graph, "ws_0", "sofa", (3.0, 0.5, 1.0))
    add_workspace(graph, "ws_1", "cabinet", (0.75, 0.5, 1.0))  # left room
    add_workspace(graph, "ws_2", "cabinet", (5.75, 0.5, 1.0))  # right room
    add_workspace(graph, "ws_3", "fridge", (0.25, 0.9, 0.25), [("obj_0", "egg", (0.25, 1.0, 0.25))])
    add_workspace(graph, "ws_4", "toilet", (6.5, 0.4, 1.5), [("obj_1", "toilet paper", (6.5, 0.5, 1.5))])
    rooms = build_rooms(graph, TWO_DOORS, np.ones(len(TWO_DOORS.points), dtype=bool), namer)
    graph.set_rooms(rooms)
    return graph, {"ws_0", "ws_3", "ws_4"}


def test_the_two_doors_case_segments_into_three_rooms_of_different_types(encoder) -> None:
    graph, _ = two_doors_graph(TextRoomNamer(encoder))
    names = {ws: graph.room_of(ws).name for ws in ("ws_1", "ws_2", "ws_0")}
    assert len(graph.rooms) == 3 and names["ws_1"] == "kitchen" and names["ws_2"] == "bathroom"


def test_the_room_term_chooses_the_door_to_the_room_that_matches_the_target(encoder) -> None:
    """Two doors, two cabinets alike: without rooms the tie goes to the first id (the kitchen's); the room term
    sends the agent through the bathroom's door for a soap bar, and the room layer off ranks as no rooms at all."""
    graph, visited = two_doors_graph(TextRoomNamer(encoder))
    roomless, _ = two_doors_graph(TextRoomNamer(encoder))
    roomless.set_rooms([])
    without = SemanticRanker(encoder, room_weight=0.0).rank("soap bar", graph, visited)
    assert [c.node_id for c in without.candidates] == ["ws_1", "ws_2"]
    assert without.candidates == SemanticRanker(encoder).rank("soap bar", roomless, visited).candidates
    with_rooms = SemanticRanker(encoder).rank("soap bar", graph, visited)
    assert with_rooms.candidates[0].node_id == "ws_2"  # the decision changed: the bathroom's cabinet
    assert SemanticRanker(encoder).rank("egg", graph, visited).candidates[0].node_id == "ws_1"  # and back for an egg


# ---------------------------------------------------------------- the model rankers' switch (contract 6)


def test_the_room_switches_reach_every_room_aware_model_ranker_and_keep_the_digest() -> None:
    """--room-layer (the LLM rankers' room level, on by default as before) and --room-prior (co-occurrence's, new,
    off by default): at the default nothing is recorded, so every existing configuration keeps its digest."""
    from hsgon_local.config.run_config import apply_field_flag, field_flags, make_run_config

    specs = {f.flag: f for f in field_flags()}
    layer, prior = specs["--room-layer"], specs["--room-prior"]
    assert {owner for owner, _ in layer.targets} == {"llamacpp-llm", "llamacpp-likelihood", "openai-llm"}
    assert prior.targets == (("llamacpp-cooccurrence", "room_prior"),)
    assert layer.choices == prior.choices == ("on", "off")
    for choice, spec, field_name, other in (("llm", layer, "room_layer", "off"), ("likelihood", layer, "room_layer", "off"),
                                            ("cooccurrence", prior, "room_prior", "on")):
        config = make_run_config("local", choice)
        assert field_name not in config.ranker.to_dict()  # at the default: the digest of every existing run
        changed, applied = apply_field_flag(config, spec, other)
        assert applied and changed.ranker.to_dict()[field_name] == other
        assert changed.validated().ranker.to_dict()[field_name] == other
    for flag_spec in (layer, prior):
        _, applied = apply_field_flag(make_run_config("local", "semantic"), flag_spec, "off")
        assert not applied  # semantic's room layer is --room-weight 0


@pytest.mark.parametrize("value", ['"maybe"', '"ON"', '""', "1", "true"])
@pytest.mark.parametrize(("adapter", "field_name"), [("llamacpp-cooccurrence", "room_prior"),
                                                     ("llamacpp-llm", "room_layer")])
def test_a_room_switch_that_is_not_on_or_off_is_refused_naming_the_field(value: str, adapter: str, field_name: str,
                                                                        tmp_path: Path) -> None:
    from hsgon_local.config.toml_io import load_config_file

    path = tmp_path / "bad.toml"
    path.write_text(f'[ranker]\ntype = "{adapter}"\n{field_name} = {value}\n')
    with pytest.raises(ConfigError, match=f"{field_name} must be") as info:
        load_config_file(path)
    assert str(path) in str(info.value) and "--" not in str(info.value)


def test_a_room_prior_file_round_trips_and_on_is_recorded(tmp_path: Path) -> None:
    from hsgon_local.config.toml_io import config_to_toml, load_config_file

    path = tmp_path / "run.toml"
    path.write_text('[ranker]\ntype = "llamacpp-cooccurrence"\nroom_prior = "on"\n')
    config = load_config_file(path)
    assert config.ranker.room_prior == "on" and 'room_prior = "on"' in config_to_toml(config)
    assert load_config_file(path) == config


@pytest.mark.parametrize(("argv", "needle"), [
    (["--ranker", "cooccurrence", "--room-prior", "maybe"], "--room-prior: invalid choice: 'maybe'"),
    (["--ranker", "llm", "--room-layer", "of"], "--room-layer: invalid choice: 'of'"),
    (["--ranker", "semantic", "--room-layer", "off"], "--room-layer"),
    (["--ranker", "llm", "--room-prior", "on"], "--room-prior"),
])
def test_a_bad_room_switch_flag_is_exit_2_with_one_line(argv: list[str], needle: str, capsys) -> None:
    from hsgon_local.cli import main

    try:
        code = main(["config", "show", *argv])
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err.splitlines()[-1] and "Traceback" not in err


# ---------------------------------------------------------------- the co-occurrence ranker's room prior (real SmolLM2)

ROOMS_BY_CONTENT = {"fridge": "kitchen", "toilet": "bathroom", "sofa": "living room"}


@pytest.fixture(scope="module")
def cooccurrence():
    """The co-occurrence ranker on the real SmolLM2 weights of the installed model package (skip when absent, fail
    under CI)."""
    from hsgon_local.adapters.llamacpp import runtime
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

    from hsgon_local.models.registry import ModelNotFoundError, load_registry
    from hsgon_local.types.errors import MissingDependencyError

    try:
        runtime.import_llama_cpp()
        path = str(load_registry().get("smollm2-135m-instruct-q4_1").resolve())
    except (MissingDependencyError, ModelNotFoundError) as exc:
        skip_or_fail(str(exc))
    config = LlamaCppConfig(path, timeout_s=300.0)
    assert LlamaCppCooccurrenceRanker(config).room_prior is False  # the default: the ranker as it was
    return LlamaCppCooccurrenceRanker(config, room_prior=True), LlamaCppCooccurrenceRanker(config)


def _order_and_scores(ranking) -> list[tuple[str, float]]:
    return [(c.node_id, c.score) for c in ranking.candidates]


def test_the_room_prior_chooses_the_door_to_the_room_that_matches_the_target(cooccurrence) -> None:
    from hsgon_local.adapters.llamacpp.likelihood import workspace_sentence

    prior, no_prior = cooccurrence
    graph, visited = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    assert [graph.room_of(ws).name for ws in ("ws_1", "ws_2")] == ["kitchen", "bathroom"]
    assert workspace_sentence(graph, "ws_2", "bathroom") == "Items in the bathroom, on or in the cabinet:"
    roomless, _ = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    roomless.set_rooms([])
    off = no_prior.rank("soap bar", graph, visited)
    assert _order_and_scores(off) == _order_and_scores(prior.rank("soap bar", roomless, visited))  # off = no rooms
    assert off.candidates[0].score == off.candidates[1].score and off.candidates[0].node_id == "ws_1"  # a tie: by id
    on = prior.rank("soap bar", graph, visited)
    assert on.candidates[0].node_id == "ws_2"  # the decision changed: through the bathroom's door
    assert prior.rank("egg", graph, visited).candidates[0].node_id == "ws_1"  # and the kitchen's for an egg


def test_with_one_room_the_room_prior_changes_nothing(cooccurrence) -> None:
    prior, no_prior = cooccurrence
    graph, visited = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    roomless, _ = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    roomless.set_rooms([])
    expected = _order_and_scores(no_prior.rank("soap bar", roomless, visited))
    graph.set_rooms([RoomNode("room_0", "kitchen", list(graph.workspaces), 12.0)])
    assert _order_and_scores(prior.rank("soap bar", graph, visited)) == expected
    # two rooms seen, but the open workspaces in one: nothing to choose between rooms, the same sentences
    graph, _ = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    assert (_order_and_scores(prior.rank("soap bar", graph, visited | {"ws_2"}))
            == _order_and_scores(no_prior.rank("soap bar", roomless, visited | {"ws_2"})))


def test_the_llm_rankers_ask_with_the_room_level_unless_it_is_off() -> None:
    """HSG-ON-LLM (and the likelihood ranker, which asks the same question): two rooms put the room level in the
    dictionary; room layer off asks the flat question, the one a graph without rooms gets."""
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppLikelihoodRanker
    from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

    config = LlamaCppConfig("never-loaded.gguf")  # the question is built without the model
    graph, visited = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    roomless, _ = two_doors_graph(FixedNamer(ROOMS_BY_CONTENT))
    roomless.set_rooms([])
    for cls in (LlamaCppRanker, LlamaCppLikelihoodRanker):
        for style in ("paper", "compact"):
            on, off = cls(config, prompt_style=style), cls(config, prompt_style=style, room_level=False)
            flat = on._question("soap bar", roomless, visited)
            assert off._question("soap bar", graph, visited) == flat
            question = on._question("soap bar", graph, visited)
            assert "bathroom(room_" in question.user and question != flat and question.keys == flat.keys
