"""The shared prompts and tolerant parsers (used by the openai and llama.cpp clients)."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import workspace_graph

from hsgon_local.ranking.prompts import (
    AnswerParseError,
    batched_workspace_schema,
    draw_boxes,
    key_id,
    normalise_workspace_name,
    parse_batched_answer,
    parse_ranking,
    ranking_prompt,
    ranking_schema,
)

KEYS = ["countertop(ws_0)", "bed(ws_1)", "dining table(ws_2)"]


@pytest.mark.parametrize(
    ("answer", "expected"),
    [
        ("The workspace of the bread is the countertop.", "countertop"),
        ("on top of the desk", "desk"),
        ("The Dining Table!", "dining table"),
        ("inside the sink\nbecause it is wet", "sink"),
        ("", ""),
    ],
)
def test_normalise_workspace_name(answer: str, expected: str) -> None:
    assert normalise_workspace_name(answer) == expected


def test_parse_ranking_json_prose_and_unknowns() -> None:
    assert parse_ranking('{"ranking": ["bed(ws_1)", "countertop(ws_0)"]}', KEYS) == ["ws_1", "ws_0"]
    assert parse_ranking('Sure! ["dining table(ws_2)", "ws_9", "bed(ws_1)", "bed(ws_1)"]', KEYS) == ["ws_2", "ws_1"]
    assert parse_ranking("I would try countertop(ws_0) first, then ws_2.", KEYS) == ["ws_0", "ws_2"]
    with pytest.raises(AnswerParseError, match="no known workspace"):
        parse_ranking('{"ranking": ["sofa(ws_7)"]}', KEYS)


def test_ranking_prompt_and_schema() -> None:
    prompt = ranking_prompt("bread", {"countertop(ws_0)": ["toaster(obj_1)"]})
    assert '{"countertop(ws_0)": ["toaster(obj_1)"]}' in prompt and "Target object: bread" in prompt
    assert "Input format explanation" in prompt
    schema = ranking_schema(KEYS)
    assert schema["properties"]["ranking"]["items"]["enum"] == KEYS
    assert key_id("dining table(ws_12)") == "ws_12"
    with pytest.raises(ValueError):
        key_id("no id here")


def test_batched_answer_is_one_based_and_bounded() -> None:
    assert parse_batched_answer('{"1": "The Countertop", "2": "bed", "5": "desk"}', 2) == {0: "countertop", 1: "bed"}
    assert batched_workspace_schema(2)["required"] == ["1", "2"]
    with pytest.raises(AnswerParseError):
        parse_batched_answer("no json here", 2)


def test_draw_boxes_marks_only_the_box_outline() -> None:
    frame = np.full((40, 60, 3), 100, dtype=np.uint8)
    image = np.asarray(draw_boxes(frame, [(10, 5, 30, 25)]))
    changed = np.any(image != frame, axis=2)
    assert changed[5, 10:30].all() and changed[24, 10:30].all()  # top and bottom edges
    assert not changed[12:18, 15:25].any()  # interior untouched
    assert not changed[30:, :].any() and not changed[:, 40:].any()  # outside untouched
    assert (image[changed] == [255, 0, 0]).all()


# ---------------------------------------------------------------- the compact prompt


def _graph():
    return workspace_graph([("countertop", ["bowl", "toaster", "bowl"]), ("countertop", []), ("bed", ["pillow"]),
                            ("sink", ["bowl"])])

def test_compact_prompt_holds_every_unvisited_key_and_no_visited_one() -> None:
    from hsgon_local.ranking.prompts import compact_graph_dict, ranking_question

    graph = _graph()
    visited = {"ws_0", "ws_3"}
    question = ranking_question("bread", graph, visited, style="compact")
    assert question.keys == ("countertop(ws_1)", "bed(ws_2)")
    for ws_id, ws in graph.workspaces.items():
        assert (ws.key in question.user) == (ws_id not in visited), ws.key
    assert "obj_" not in question.user and "bowl" not in question.user  # the visited workspaces' objects went too
    assert question.user.endswith("Object: bread") and question.static_end in question.user
    assert compact_graph_dict(graph) == {"countertop(ws_0)": ["bowl x2", "toaster"], "countertop(ws_1)": [],
                                         "bed(ws_2)": ["pillow"], "sink(ws_3)": ["bowl"]}
    assert question.parse('{"ranking": ["bed(ws_2)", "countertop(ws_0)"]}') == ["ws_2"]  # a visited key is not an answer


def test_compact_prompt_is_shorter_and_keeps_a_room_level() -> None:
    from hsgon_local.ranking.prompts import compact_graph_dict, compact_ranking_prompt, ranking_question

    graph = _graph()
    paper, compact = ranking_question("bread", graph, style="paper"), ranking_question("bread", graph, style="compact")
    assert paper.keys == compact.keys and len(compact.user) < 0.8 * len(paper.user)
    nested = compact_graph_dict(graph, {"ws_3"}, rooms={"ws_0": "kitchen(room_0)", "ws_1": "kitchen(room_0)",
                                                        "ws_2": "bedroom(room_1)"})
    assert nested == {"kitchen(room_0)": {"countertop(ws_0)": ["bowl x2", "toaster"], "countertop(ws_1)": []},
                      "bedroom(room_1)": {"bed(ws_2)": ["pillow"]}}
    text = compact_ranking_prompt("bread", nested)
    assert "\nkitchen(room_0):\n  countertop(ws_0): bowl x2, toaster\n" in text
    with pytest.raises(ValueError, match="prompt style"):
        ranking_question("bread", graph, style="verbose")


def test_object_question_schema_and_parse() -> None:
    from hsgon_local.ranking.prompts import object_question, object_schema, parse_object

    keys = ["bowl(obj_0)", "toaster(obj_1)"]
    assert object_question("bread", keys).endswith("bowl(obj_0), toaster(obj_1)\nObject to find: bread")
    assert object_schema(keys)["properties"]["object"]["enum"] == keys
    assert parse_object('{"object": "toaster(obj_1)"}', keys) == "obj_1"
    with pytest.raises(AnswerParseError):
        parse_object('{"object": "sofa(obj_9)"}', keys)
