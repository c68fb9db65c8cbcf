"""The room namer (``ranking.rankers.TextRoomNamer``, issue 24 item 5): built rooms named by their type with the
real MiniLM encoder, its options refused when unusable, and the namer-accuracy script on a slice of the real
iTHOR rooms."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from hsgon_local.ranking.rankers import ROOM_NAMES, UNNAMED_ROOM, TextRoomNamer
from hsgon_local.types.vocabulary import COCO80_CLASSES

ROOT = Path(__file__).resolve().parents[2]

# Rooms as an agent holds them: workspaces, their objects and what stands on the floor (iTHOR's natural names).
BUILT_ROOMS = {
    "kitchen": ["countertop", "fridge", "stove burner", "toaster", "coffee machine", "egg", "pan"],
    "bedroom": ["bed", "pillow", "alarm clock", "dresser", "desk lamp"],
    "bathroom": ["toilet", "toilet paper", "towel holder", "towel", "soap bar", "bathtub"],
}


@pytest.fixture(scope="module")
def encoder(minilm_encoder):
    return minilm_encoder


def test_built_rooms_are_named_their_type(encoder) -> None:
    """The default namer on built rooms; the namer before it (bare names) called a bedroom a kitchen. A living
    room is left out: the default names most living rooms "bedroom" (benchmarks/reports/room_namer.md)."""
    namer = TextRoomNamer(encoder)
    assert {room: namer.name_room(names) for room, names in BUILT_ROOMS.items()} == {r: r for r in BUILT_ROOMS}
    assert namer.name_room(["bed"]) == "bedroom" and namer.name_room(["toilet"]) == "bathroom"
    assert namer.name_room([]) == UNNAMED_ROOM
    assert namer.name_room(BUILT_ROOMS["bedroom"] * 3) == namer.name_room(BUILT_ROOMS["bedroom"])  # distinct names
    bare, study = TextRoomNamer(encoder, room_prompt="{}", item_prompt="{}"), ["shelf", "desk", "book", "pen"]
    assert bare.name_room(study) == "kitchen" and namer.name_room(study) == "bedroom"  # MiniLM's pull, bare


def test_centring_and_votes_use_the_reference_once(encoder) -> None:
    class Counting:
        name = "counting"

        def __init__(self) -> None:
            self.calls: list[int] = []

        def encode(self, texts):
            self.calls.append(len(texts))
            return encoder.encode(texts)

    counting = Counting()
    namer = TextRoomNamer(counting, reference=COCO80_CLASSES, votes=True, scale=True)
    assert namer.name_room(BUILT_ROOMS["bathroom"]) == "bathroom"
    namer.name_room(BUILT_ROOMS["kitchen"])
    assert counting.calls[0] == len(ROOM_NAMES) + len(COCO80_CLASSES)  # the reference: encoded once, first
    assert counting.calls[1:] == [len(ROOM_NAMES) + len(set(BUILT_ROOMS[r])) for r in ("bathroom", "kitchen")]


class ZeroEncoder:
    name = "zeros"

    def encode(self, texts):
        return np.zeros((len(texts), 4))


@pytest.mark.parametrize(("options", "message"), [
    ({"room_names": ()}, "room names"),
    ({"room_names": "kitchen"}, "room_names"),
    ({"room_names": ["kitchen", ""]}, "room_names"),
    ({"room_names": ["kitchen", 3]}, "room_names"),
    ({"reference": "towel"}, "reference"),
    ({"reference": ["towel", None]}, "reference"),
    ({"reference": ["  "]}, "reference"),
    ({"room_prompt": "a room"}, "room_prompt"),
    ({"room_prompt": "{} and {}"}, "room_prompt"),
    ({"item_prompt": "{0}"}, "item_prompt"),
    ({"item_prompt": "a {name}"}, "item_prompt"),
    ({"item_prompt": "a {} }"}, "item_prompt"),
    ({"item_prompt": None}, "item_prompt"),
    ({"votes": "no"}, "votes"),
    ({"scale": 1}, "scale"),
    ({"scale": True}, "scale needs a reference"),
    ({"scale": True, "reference": ["towel", "towel"]}, "scale needs a reference"),
])
def test_unusable_namer_options_are_refused_naming_the_option(options, message) -> None:
    with pytest.raises(ValueError, match=message):
        TextRoomNamer(ZeroEncoder(), **options)


def test_the_room_namer_script_on_a_slice(encoder, tmp_path) -> None:
    """benchmarks/room_namer.py on the first scene of each type: every candidate scored on every input, the chosen
    namer marked; unusable options refused before any work (exit 2)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import room_namer

    out = tmp_path / "room_namer.md"
    assert room_namer.main(["--per-type", "1", "--out", str(out)]) == 0
    text = out.read_text(encoding="utf-8")
    for name in room_namer.NAMERS:
        assert f"| {name}" in text
    assert text.count("(chosen, the default)") == 1
    rows = room_namer.collect(encoder, 1)
    assert {(r["set"], r["type"]) for r in rows} == {(room_namer.CHOICE, "Kitchen"), (room_namer.CHOICE, "Bedroom"),
                                                     (room_namer.HELD_OUT, "LivingRoom"),
                                                     (room_namer.HELD_OUT, "Bathroom")}
    assert {r["source"] for r in rows} == set(room_namer.SOURCES)
    tally = room_namer.score(rows, TextRoomNamer(encoder), "all")
    scored = [r for r in rows if r["workspaces"] or r["standing"]]
    assert sum(cell[1] for cell in tally.values()) == len(scored)
    for bad in (["--per-type", "0"], ["--per-type", "x"], ["--out", str(tmp_path / "no" / "such.md")]):
        with pytest.raises(SystemExit) as stop:
            room_namer.main(bad)
        assert stop.value.code == 2
