"""Prompts, answer schemas and tolerant parsers shared by every LLM/LVLM client.

The cloud (OpenAI-compatible) and local (llama.cpp) clients send the same words, so
their answers are comparable; only the transport differs. Two ranking prompt styles:
``paper`` (the paper's whole dictionary with object ids and its format explanation) and
``compact`` (only the unvisited workspaces, objects grouped with counts, one short instruction:
about a third of the tokens). This module builds text and parses answers; it never calls a model.
"""

from __future__ import annotations

import base64
import io
import json
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.types import Box2D

if TYPE_CHECKING:
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

# ---------------------------------------------------------------- workspace ranking (HSG-ON-LLM)

RANKING_SYSTEM = "You are a household robot's planner. You answer only with JSON."

RANKING_FORMAT_EXPLANATION = (
    "Input format explanation: the scene graph is a Python dictionary. Each key is a workspace "
    "(a localized area or container-like surface, such as a countertop or a desk) and each value "
    "is the list of objects located on or in that workspace. Every entry has the form name(id)."
)


def ranking_prompt(target: str, graph_dict: dict[str, list[str]]) -> str:
    """The user message of the ranking query (docs/protocol.md section 5 / the paper's Figure 6)."""
    return (
        f"{RANKING_FORMAT_EXPLANATION}\n\n"
        f"Scene graph: {json.dumps(graph_dict, ensure_ascii=False)}\n\n"
        f"Target object: {target}\n\n"
        "Rank the workspaces by how likely the target object is to be found there, most likely first. "
        'Answer as JSON: {"ranking": ["workspace_name(ws_id)", ...]} using only keys of the dictionary.'
    )


def ranking_schema(keys: Sequence[str]) -> dict:
    """JSON schema restricting the answer to a non-empty ranked list of the given keys."""
    return {
        "type": "object",
        "properties": {"ranking": {"type": "array", "items": {"type": "string", "enum": list(keys)}, "minItems": 1}},
        "required": ["ranking"],
    }


PROMPT_STYLES = ("paper", "compact")
DEFAULT_PROMPT_STYLE = "compact"  # as good as "paper" and ~45 % fewer tokens: benchmarks/reports/llm_quality.md
PAPER_STATIC_END = "Scene graph: "  # the paper prompt is the same for every decision up to here

COMPACT_INSTRUCTION = (
    "A robot searches a home for an object. Each line is a workspace it has not searched yet, "
    "name(id): the objects seen on or in it. "
    'Answer as JSON {"ranking": [workspaces, most likely first]}.'
)
COMPACT_STATIC_END = 'Answer as JSON {"ranking": [workspaces, most likely first]}.'


def grouped_objects(names: Iterable[str]) -> list[str]:
    """``["bowl", "toaster", "bowl"] -> ["bowl x2", "toaster"]`` (first-seen order)."""
    counts = Counter(names)
    return [name if count == 1 else f"{name} x{count}" for name, count in counts.items()]


def compact_graph_dict(
    graph: HierarchicalSceneGraph, visited: Iterable[str] = (), rooms: dict[str, str] | None = None
) -> dict[str, list[str]] | dict[str, dict[str, list[str]]]:
    """The unvisited workspaces, ``{"countertop(ws_0)": ["bowl x2", "toaster"]}``: no object ids, no
    visited workspace (the paper excludes explored ones).

    ``rooms`` (workspace id -> room key such as ``"kitchen(room_0)"``) nests the workspaces under
    their rooms, ``{"kitchen(room_0)": {...}}``, for graphs with a room level; workspaces without a
    room go under ``"unknown room"``.
    """
    skip = set(visited)
    flat = {
        ws.key: grouped_objects(o.name for o in graph.objects_in(ws.id))
        for ws in graph.workspaces.values()
        if ws.id not in skip
    }
    if rooms is None:
        return flat
    nested: dict[str, dict[str, list[str]]] = {}
    for ws in graph.workspaces.values():
        if ws.id not in skip:
            nested.setdefault(rooms.get(ws.id, "unknown room"), {})[ws.key] = flat[ws.key]
    return nested


def compact_lines(graph_dict: dict) -> list[str]:
    """``countertop(ws_0): bowl x2, toaster`` per workspace (a third fewer tokens than the JSON); rooms,
    when the dictionary nests them, as unindented headers with their workspaces indented below."""
    lines: list[str] = []
    for key, value in graph_dict.items():
        if isinstance(value, dict):
            lines.append(f"{key}:")
            lines.extend("  " + line for line in compact_lines(value))
        else:
            lines.append(f"{key}: {', '.join(value)}" if value else f"{key}: nothing seen")
    return lines


def compact_ranking_prompt(target: str, graph_dict: dict) -> str:
    """The compact user message: the instruction first (the same for every decision), then the
    unvisited workspaces one per line, then the target (last, where a small model attends most)."""
    return "\n".join([COMPACT_INSTRUCTION, *compact_lines(graph_dict), f"Object: {target}"])


@dataclass(frozen=True)
class RankingQuestion:
    """One ranking query: the messages, the answer keys allowed (the unvisited ones, graph order) and
    where the part of ``user`` that is the same for every decision ends (``static_end``)."""

    system: str
    user: str
    keys: tuple[str, ...]
    static_end: str

    def parse(self, text: str) -> list[str]:
        return parse_ranking(text, self.keys)


def ranking_question(
    target: str, graph: HierarchicalSceneGraph, visited: Iterable[str] = (), style: str = DEFAULT_PROMPT_STYLE,
    room_level: bool = True,
) -> RankingQuestion:
    """The ranking query in a prompt style (see the module docstring) for the unvisited workspaces; with
    ``room_level`` and a graph of two rooms or more, the workspaces grouped by room (``room_ranking_prompt``).
    The answer is still a ranking of workspaces."""
    skip = set(visited)
    keys = tuple(graph.workspace_key(ws_id) for ws_id in graph.workspaces if ws_id not in skip)
    rooms = graph.room_keys() if room_level else None
    if style == "paper":
        user = ranking_prompt(target, graph.to_paper_dict()) if rooms is None else room_ranking_prompt(target, graph)
        return RankingQuestion(RANKING_SYSTEM, user, keys, PAPER_STATIC_END)
    if style == "compact":
        user = compact_ranking_prompt(target, compact_graph_dict(graph, skip, rooms=rooms))
        return RankingQuestion(RANKING_SYSTEM, user, keys, COMPACT_STATIC_END)
    raise ValueError(f"prompt style must be one of {PROMPT_STYLES}, got {style!r}")


# ---------------------------------------------------------------- the room level (issue 11, item 5)

ROOM_LEVEL_EXPLANATION = (
    "The workspaces are grouped by room: each top-level key is a room, name(id), named from what is in it, "
    "and its value is that room's dictionary of workspaces."
)


def room_ranking_prompt(target: str, graph: HierarchicalSceneGraph) -> str:
    """The paper prompt over the dictionary with the room level, ``{"kitchen(room_0)": {"countertop(ws_0)":
    [...]}}`` (``HierarchicalSceneGraph.to_room_dict``), its format explanation saying so."""
    prompt = ranking_prompt(target, graph.to_room_dict())  # type: ignore[arg-type]
    return prompt.replace(RANKING_FORMAT_EXPLANATION, f"{RANKING_FORMAT_EXPLANATION} {ROOM_LEVEL_EXPLANATION}", 1)


# ---------------------------------------------------------------- object choice (the LGX-style baseline)

OBJECT_INSTRUCTION = (
    "A robot searches a home for an object. These are the objects it has seen, name(id); it will walk to one "
    'of them and look around it. Answer as JSON {"object": "name(id)"}.'
)
OBJECT_STATIC_END = OBJECT_INSTRUCTION[-20:]


def object_question(target: str, keys: Sequence[str]) -> str:
    """LGX's object-level question: which seen object to approach to find the target."""
    return f"{OBJECT_INSTRUCTION}\n{', '.join(keys)}\nObject to find: {target}"


def object_schema(keys: Sequence[str]) -> dict:
    return {"type": "object", "properties": {"object": {"type": "string", "enum": list(keys)}}, "required": ["object"]}


def parse_object(text: str, keys: Sequence[str]) -> str:
    """The object id an answer names: ``{"object": "bowl(obj_3)"}`` or any text naming a known id."""
    ids = {key_id(k) for k in keys}
    for found in re.findall(r"\b(obj_\d+)\b", text):
        if found in ids:
            return found
    raise AnswerParseError(f"answer names no known object: {text[:200]!r}")


class AnswerParseError(ValueError):
    """A model answer that names nothing we asked about."""


_KEY_ID = re.compile(r"\(([A-Za-z]+_\d+)\)\s*$")


def key_id(key: str) -> str:
    """``"countertop(ws_0)" -> "ws_0"``."""
    match = _KEY_ID.search(key)
    if not match:
        raise ValueError(f"not a name(id) key: {key!r}")
    return match.group(1)


def parse_ranking(text: str, keys: Sequence[str]) -> list[str]:
    """Workspace ids, best first, from a model's answer; tolerant of prose around the JSON.

    Accepts ``{"ranking": [...]}``, a bare list, or any text naming keys or ids; unknown
    entries are dropped, duplicates kept once. Raises AnswerParseError when nothing known remains.
    """
    ids = {key_id(k): k for k in keys}
    entries = _json_list(text)
    if entries is None:
        entries = re.findall(r"[A-Za-z ]*\(?\b(?:ws)_\d+\b\)?", text)
    ranked: list[str] = []
    for entry in entries:
        found = re.search(r"\b(ws_\d+)\b", str(entry))
        if found and found.group(1) in ids and found.group(1) not in ranked:
            ranked.append(found.group(1))
    if not ranked:
        raise AnswerParseError(f"answer names no known workspace: {text[:200]!r}")
    return ranked


def _json_list(text: str) -> list | None:
    for candidate in (text, *re.findall(r"\{.*\}|\[.*\]", text, flags=re.S)):
        try:
            value = json.loads(candidate)
        except (json.JSONDecodeError, TypeError):
            continue
        if isinstance(value, dict):
            value = value.get("ranking", value.get("workspaces"))
        if isinstance(value, list):
            return value
    return None


# ---------------------------------------------------------------- workspace inference (LVLM)


def workspace_question(label: str) -> str:
    """The paper's per-object question, with a request for a short answer."""
    return (
        f"What is a workspace of the {label}? The {label} is inside the red box. "
        "Answer with the name of the furniture or surface it is on or in, in one or two words."
    )


def batched_workspace_question(labels: Sequence[str]) -> str:
    numbered = ", ".join(f"{i + 1}: {label}" for i, label in enumerate(labels))
    return (
        f"The image shows numbered red boxes around objects ({numbered}). For each box, what is the "
        "workspace of the object: the furniture or surface it is on or in, in one or two words? "
        'Answer as JSON mapping box number to workspace, e.g. {"1": "countertop"}.'
    )


def batched_workspace_schema(count: int) -> dict:
    keys = [str(i + 1) for i in range(count)]
    return {
        "type": "object",
        "properties": {k: {"type": "string", "maxLength": 40} for k in keys},
        "required": keys,
    }


_ARTICLES = re.compile(r"^(?:on top of|inside|the|an|a|on|in|at)\s+")


def normalise_workspace_name(text: str) -> str:
    """Lower-case, first line, no punctuation or leading article: ``"The Countertop." -> "countertop"``."""
    line = text.strip().splitlines()[0] if text.strip() else ""
    line = re.sub(r"[^a-z0-9 ]+", " ", line.lower()).strip()
    # "The workspace of the bread is the countertop" -> "the countertop"
    line = re.split(r"\b(?:is|are)\b", line)[-1].strip()
    previous = None
    while previous != line:
        previous, line = line, _ARTICLES.sub("", line).strip()
    return " ".join(line.split()[:3])


def parse_batched_answer(text: str, count: int) -> dict[int, str]:
    """``{"1": "countertop", ...}`` -> ``{0: "countertop", ...}`` (box numbers are 1-based in the prompt)."""
    match = re.search(r"\{.*\}", text, flags=re.S)
    if not match:
        raise AnswerParseError(f"no JSON object in the answer: {text[:200]!r}")
    try:
        value = json.loads(match.group(0))
    except json.JSONDecodeError as exc:
        raise AnswerParseError(f"answer is not valid JSON: {text[:200]!r}") from exc
    answers: dict[int, str] = {}
    for key, name in value.items():
        if str(key).isdigit() and 1 <= int(key) <= count and isinstance(name, str):
            cleaned = normalise_workspace_name(name)
            if cleaned:
                answers[int(key) - 1] = cleaned
    return answers


def draw_boxes(rgb: np.ndarray, boxes: Sequence[Box2D], numbered: bool = False) -> Image.Image:
    """The visual prompt: the frame with red boxes drawn (numbered 1..n when ``numbered``)."""
    image = Image.fromarray(np.asarray(rgb, dtype=np.uint8)).convert("RGB")
    draw = ImageDraw.Draw(image)
    width = max(2, round(min(image.size) / 150))
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        draw.rectangle([x1, y1, max(x1, x2 - 1), max(y1, y2 - 1)], outline=(255, 0, 0), width=width)
        if numbered:
            label = str(i + 1)
            tx, ty = x1 + width, max(0, y1 - 11)
            draw.rectangle([tx - 1, ty, tx + 7 * len(label) + 1, ty + 11], fill=(255, 0, 0))
            draw.text((tx, ty), label, fill=(255, 255, 255))
    return image


def png_bytes(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def png_data_url(image: Image.Image) -> str:
    return "data:image/png;base64," + base64.b64encode(png_bytes(image)).decode("ascii")
