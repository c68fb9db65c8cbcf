"""Prompts, answer schemas and tolerant parsers shared by every LLM/LVLM client.

The cloud (OpenAI-compatible) and local (llama.cpp) clients send the same words, so
their answers are comparable; only the transport differs.
"""

from __future__ import annotations

import base64
import io
import json
import re
from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.types import Box2D

# ---------------------------------------------------------------- workspace ranking (HSG-ON-LLM)

RANKING_SYSTEM = "You are a household robot's planner. You answer only with JSON."

RANKING_FORMAT_EXPLANATION = (
    "Input format explanation: the scene graph is a Python dictionary. Each key is a workspace "
    "(a localized area or container-like surface, such as a countertop or a desk) and each value "
    "is the list of objects located on or in that workspace. Every entry has the form name(id)."
)


def ranking_prompt(target: str, graph_dict: dict[str, list[str]]) -> str:
    """The user message of the ranking query (DESIGN.md section 4 / the paper's Figure 6)."""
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
