"""The shared prompts and tolerant parsers (used by the openai and llama.cpp clients)."""

from __future__ import annotations

import numpy as np
import pytest

from hsgon_local.prompts import (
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
