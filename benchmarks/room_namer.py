"""The room namer on the real iTHOR rooms: is each scene's room named its own type?

Each packaged iTHOR scene is one room of a known type (``Scene.room_type``: Kitchen, Bedroom, LivingRoom,
Bathroom), so the scenes are labelled rooms, and none of them is a house of house set v2 (never used here). Three
inputs, each a list of workspaces with the objects on them (what ``agent.hsgon_agent.rooms_of`` hands the namer):

- **whole room**: every workspace of the scene's ground-truth graph (``world.receptacles.receptacle_graph``:
  furniture-level receptacles and what they hold);
- **start scan**: what the agent holds after the start scan of the scene's episodes (the 12-view 360-degree scan,
  oracle perception, the unconstrained setting's 10 m depth range; its graph at the first decision, before any
  movement; every episode of a scene starts at the same pose, so one per scene): its workspaces with their objects
  and the objects standing on no workspace (a bed, a toilet: the agent names a room from those too). A scan that
  holds nothing is counted apart, not scored;
- **one workspace**: each workspace of the ground-truth graph alone with its objects (a room glimpsed through a
  door shows about this much; many are a drawer or a cabinet, which no namer can place).

Each namer of ``NAMERS`` names the room from the names; the score is the share named the scene's type, per room
set, input and type. The namer is **chosen on the kitchens and bedrooms** by the rule of ``choose`` (declared with
the candidates, before this script's first run) and **checked on the held-out living rooms and bathrooms**.

Usage: python benchmarks/room_namer.py [--per-type N] [--out benchmarks/reports/room_namer.md]
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import run_episode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.rankers import SemanticRanker, TextRoomNamer
from hsgon_local.types import Ranking
from hsgon_local.types.interfaces import TextEncoder
from hsgon_local.types.protocol import SETTINGS
from hsgon_local.types.vocabulary import COCO80_CLASSES
from hsgon_local.world.receptacles import receptacle_graph
from hsgon_local.world.scenes import load_scenes

ROOT = Path(__file__).resolve().parents[1]
CHOICE, HELD_OUT = "kitchens and bedrooms (choice)", "living rooms and bathrooms (held out)"
ROOM_SETS = {  # set -> (scene file, its episode file)
    CHOICE: ("ithor_kitchens_bedrooms_v1.json.gz", ROOT / "benchmarks/episodes_ithor_v1.json"),
    HELD_OUT: ("ithor_livingrooms_bathrooms_v1.json.gz", ROOT / "benchmarks/episodes_livingrooms_bathrooms_v1.json"),
}
SOURCES = ("whole room", "start scan", "one workspace")
TYPE_NAMES = {"Kitchen": "kitchen", "Bedroom": "bedroom", "LivingRoom": "living room", "Bathroom": "bathroom"}

# The candidates (issue 24 item 5's list), in order of how much they change the namer used before; the first is it.
# name -> (TextRoomNamer options, which names it reads: "all" = workspaces, their objects and the standing objects;
# "placed" = without the standing objects (the agent's input before); "workspaces" = the workspace names only).
BARE = {"room_prompt": "{}", "item_prompt": "{}"}  # the names as they are
CENTRED = {"reference": COCO80_CLASSES}
NAMERS: dict[str, tuple[dict[str, Any], str]] = {
    "mean (before), without the standing objects": (BARE, "placed"),
    "mean (before)": (BARE, "all"),
    "votes": ({**BARE, "votes": True}, "all"),
    "prompts 'a {}'": ({}, "all"),
    "centred": ({**BARE, **CENTRED}, "all"),
    "centred + votes": ({**BARE, **CENTRED, "votes": True}, "all"),
    "centred + prompts": (CENTRED, "all"),
    "centred + votes, workspace names only": ({**BARE, **CENTRED, "votes": True}, "workspaces"),
    "centred and scaled": ({**BARE, **CENTRED, "scale": True}, "all"),
    "centred and scaled + votes": ({**BARE, **CENTRED, "scale": True, "votes": True}, "all"),
}
DEFAULT = "prompts 'a {}'"  # TextRoomNamer's defaults: ``main`` checks that the rule chose it
TIE = 0.005  # choice scores this close count as equal, and the earlier (smaller) change wins


def graph_names(graph: HierarchicalSceneGraph) -> list[list[str]]:
    """Each workspace of a graph as [its name, the names of its objects...] (repeats kept)."""
    return [[w.name, *(o.name for o in graph.objects_in(w.id))] for w in graph.workspaces.values()]


def standing_names(graph: HierarchicalSceneGraph) -> list[str]:
    """The names of the objects on no workspace (what ``rooms_of`` adds to a room's names)."""
    return [o.name for o in graph.objects.values() if o.workspace_id is None]


class GraphKeeper:
    """The semantic ranker, keeping the names the agent holds at its first decision (the graph it is asked to rank)."""

    def __init__(self, encoder: TextEncoder) -> None:
        self.inner, self.name = SemanticRanker(encoder), "semantic"
        self.first: tuple[list[list[str]], list[str]] | None = None

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        if self.first is None:
            self.first = graph_names(graph), standing_names(graph)
        return self.inner.rank(target, graph, visited)


def first_scenes(scenes: Sequence[str], types: dict[str, str], per_type: int | None) -> list[str]:
    """The scenes in name order, at most ``per_type`` of each room type."""
    kept: collections.Counter = collections.Counter()
    out = []
    for name in sorted(scenes):
        if per_type is None or kept[types[name]] < per_type:
            kept[types[name]] += 1
            out.append(name)
    return out


def collect(encoder: TextEncoder, per_type: int | None) -> list[dict[str, Any]]:
    """One row per input: room set, scene, type, input (``SOURCES``), its workspaces as [name, objects...] and the
    names of the objects standing on no workspace."""
    rows: list[dict[str, Any]] = []
    for set_name, (scene_file, episode_file) in ROOM_SETS.items():
        scenes = load_scenes(scene_file)
        env = OfflineEnvironment(scenes)
        names = first_scenes(list(scenes), {n: scenes[n].room_type for n in scenes}, per_type)
        first_episode = {}
        for spec in load_episodes(episode_file):
            first_episode.setdefault(spec.scene, spec)
        for name in names:
            row = {"set": set_name, "scene": name, "type": scenes[name].room_type}
            truth = graph_names(receptacle_graph(scenes[name]))
            rows.append({**row, "source": "whole room", "workspaces": truth, "standing": []})
            if name in first_episode:
                ranker = GraphKeeper(encoder)
                agent = HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), ranker)
                run_episode(env, agent, first_episode[name], SETTINGS["unconstrained"], max_steps=1)
                workspaces, standing = ranker.first or ([], [])
                rows.append({**row, "source": "start scan", "workspaces": workspaces, "standing": standing})
            rows += [{**row, "source": "one workspace", "workspaces": [w], "standing": []} for w in truth]
    return rows


def names_read(row: dict[str, Any], reads: str) -> list[str]:
    if reads == "workspaces":
        return [w[0] for w in row["workspaces"]]
    placed = [n for w in row["workspaces"] for n in w]
    return placed if reads == "placed" else placed + row["standing"]


def score(rows: Sequence[dict[str, Any]], namer: TextRoomNamer, reads: str) -> dict[tuple[str, str, str], list[int]]:
    """(set, input, type) -> [named right, scored]; rows with nothing to name are not scored."""
    tally: dict[tuple[str, str, str], list[int]] = collections.defaultdict(lambda: [0, 0])
    for row in rows:
        if row["workspaces"] or row["standing"]:  # one input set for every namer (nothing at all: not scored)
            cell = tally[(row["set"], row["source"], row["type"])]
            cell[0] += namer.name_room(names_read(row, reads)) == TYPE_NAMES[row["type"]]
            cell[1] += 1
    return tally


def rate(tally: dict[tuple[str, str, str], list[int]], set_name: str, source: str, room_type: str | None = None) -> float:
    cells = [v for (s, src, t), v in tally.items() if s == set_name and src == source and room_type in (None, t)]
    right, total = sum(c[0] for c in cells), sum(c[1] for c in cells)
    return right / total if total else float("nan")


def choice_score(tally: dict[tuple[str, str, str], list[int]]) -> float:
    """The rule: on the kitchens and bedrooms only, the mean over the three inputs of the mean over the two types."""
    types = sorted({t for (s, _, t) in tally if s == CHOICE})
    return sum(rate(tally, CHOICE, src, t) for src in SOURCES for t in types) / (len(SOURCES) * len(types))


def choose(scores: dict[str, float]) -> str:
    """The highest choice score; within ``TIE`` of it, the earliest candidate (the smaller change)."""
    best = max(scores.values())
    return next(name for name, value in scores.items() if value >= best - TIE)


def report(rows: list[dict[str, Any]], tallies: dict[str, dict], chosen: str, seconds: tuple[float, float]) -> str:
    scores = {name: choice_score(t) for name, t in tallies.items()}
    counts = collections.Counter((r["set"], r["source"]) for r in rows)
    empty = collections.Counter((r["set"], r["type"]) for r in rows
                                if r["source"] == "start scan" and not (r["workspaces"] or r["standing"]))
    try:
        load = subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        load = "uptime unavailable"
    lines = [
        "# The room namer on the real iTHOR rooms (issue 24, item 5)", "",
        "`python benchmarks/room_namer.py --out benchmarks/reports/room_namer.md` (the method is its docstring; "
        "regenerate: `benchmarks/regenerate.sh room_namer`). "
        "Each packaged iTHOR scene is one room of a known type; a namer names it from the names of its workspaces "
        "and their objects, and is right when it says the scene's type. **The namer was chosen on the kitchens and "
        "bedrooms (60 scenes) and only checked on the held-out living rooms and bathrooms (30); house set v2 was "
        "never used.** Rule, declared with the candidates: the highest mean, over the three inputs, of the "
        f"per-type accuracy on the kitchens and bedrooms; within {TIE} of the best, the earlier candidate (the "
        "smaller change).", "",
        f"Inputs scored: {', '.join(f'{s} / {src}: {n}' for (s, src), n in sorted(counts.items()))}. "
        f"Start scans with no workspace (nothing to name; not scored): "
        f"{', '.join(f'{t} {n}' for (_, t), n in sorted(empty.items())) or 'none'}.", "",
        "## Every candidate (share of inputs named their room's type)", "",
        "| namer | choice score | K+B whole room | K+B start scan | K+B one workspace | L+B whole room | "
        "L+B start scan | L+B one workspace |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, tally in tallies.items():
        mark = " **(chosen, the default)**" if name == chosen else ""
        cells = [f"{rate(tally, s, src):.2f}" for s in (CHOICE, HELD_OUT) for src in SOURCES]
        lines.append(f"| {name}{mark} | {scores[name]:.3f} | " + " | ".join(cells) + " |")
    lines += ["", "K+B: kitchens and bedrooms (choice); L+B: living rooms and bathrooms (held out). "
              "Candidates (`NAMERS`): *mean* = the room name of highest mean cosine (the namer before); *votes* = each "
              "distinct name votes for its nearest room name; *prompts* = 'a kitchen' against 'a towel'; *centred* = "
              "each room name's cosines minus its mean cosine over the 80 COCO class names (MiniLM's pull toward "
              "'kitchen' for everything); *scaled* = also divided by that room name's standard deviation over them; "
              "*workspace names only* = the objects left out.", "",
              "## Per type: the namer before and the chosen one", "",
              "| room set | type | input | mean (before) | " + chosen + " |", "|---|---|---|---:|---:|"]
    for set_name in (CHOICE, HELD_OUT):
        types = sorted({r["type"] for r in rows if r["set"] == set_name})
        for room_type in types:
            for src in SOURCES:
                before = tallies["mean (before)"].get((set_name, src, room_type), [0, 0])
                after = tallies[chosen].get((set_name, src, room_type), [0, 0])
                lines.append(f"| {set_name.split(' (')[0]} | {room_type} | {src} | {before[0]}/{before[1]} | "
                             f"{after[0]}/{after[1]} |")
    lines += ["", *findings(rows, tallies, chosen)]
    lines += ["", f"Cost: {seconds[0]:.1f} s wall, {seconds[1]:.1f} CPU-s (collection and naming, MiniLM on CPU); "
              f"Python {platform.python_version()}, {os.cpu_count()} cores; `uptime`: {load}.", ""]
    return "\n".join(lines)


def findings(rows: list[dict[str, Any]], tallies: dict[str, dict], chosen: str) -> list[str]:
    """What the tables show, in words, from the tallies (so a rerun's text follows its numbers)."""
    def count(name: str, set_name: str, src: str, room_type: str) -> str:
        right, total = tallies[name].get((set_name, src, room_type), [0, 0])
        return f"{right}/{total}"

    held = {name: sum(rate(t, HELD_OUT, src) for src in SOURCES) / len(SOURCES) for name, t in tallies.items()}
    best_held = max(held, key=lambda name: held[name])
    scans = [r for r in rows if r["source"] == "start scan" and (r["workspaces"] or r["standing"])]
    return [
        "## What it shows", "",
        f"- **On the choice set the chosen namer ({chosen}) names every whole kitchen and bedroom right** (bedrooms: "
        f"{count(chosen, CHOICE, 'whole room', 'Bedroom')} against {count('mean (before)', CHOICE, 'whole room', 'Bedroom')}"
        f" for the mean namer before; start scans {count(chosen, CHOICE, 'start scan', 'Bedroom')} against "
        f"{count('mean (before)', CHOICE, 'start scan', 'Bedroom')}): MiniLM's bare names pull toward 'kitchen'.",
        f"- **The held-out check fails for living rooms**: the chosen namer names "
        f"{count(chosen, HELD_OUT, 'whole room', 'LivingRoom')} whole living rooms and "
        f"{count(chosen, HELD_OUT, 'start scan', 'LivingRoom')} start scans of living rooms right (most are "
        f"'bedroom'; before: {count('mean (before)', HELD_OUT, 'whole room', 'LivingRoom')} and "
        f"{count('mean (before)', HELD_OUT, 'start scan', 'LivingRoom')}); bathrooms "
        f"{count(chosen, HELD_OUT, 'whole room', 'Bathroom')} and {count(chosen, HELD_OUT, 'start scan', 'Bathroom')}. "
        "The choice set holds no living room and no bathroom, so it cannot tell a namer that never says 'living "
        "room' from one that does; its scores saturate (whole rooms and start scans at 1.00 for most candidates) "
        "and the single workspaces, mostly cabinets and drawers no namer can place, decide.",
        f"- The candidate best on the held-out set is *{best_held}* (held-out mean over the inputs "
        f"{held[best_held]:.2f}, against {held[chosen]:.2f} for the chosen one); it was **not** chosen, because "
        "choosing by the held-out set is what this protocol rules out. Its choice-set score is in the first table.",
        "- **Standing objects**: the agent now names a room from the objects standing on no workspace too (a bed, "
        "a toilet, a fridge: the oracle perception puts them on no workspace). Without them "
        f"{sum(1 for r in scans if not r['workspaces'])} of {len(scans)} start scans held nothing to name "
        "(`mean (before), without the standing objects` is the agent's input before: such a scan counts as wrong).",
        "- Disclosure: the candidate list and the rule were written after an exploratory grid (prompts x centring "
        "vocabularies x votes) whose printout showed both room sets; the rule is the one declared with the "
        "candidates, applied as written.",
    ]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-type", type=int, default=None, help="the first N scenes of each room type (a slice)")
    parser.add_argument("--out", type=Path, default=None, help="write the report here (default: print it)")
    args = parser.parse_args(argv)
    if args.per_type is not None and args.per_type < 1:
        parser.error(f"--per-type must be >= 1, got {args.per_type}")
    if args.out is not None and not args.out.parent.is_dir():
        parser.error(f"--out: no folder {args.out.parent}")
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    start, cpu = time.perf_counter(), time.process_time()
    encoder = MiniLMTextEncoder()
    rows = collect(encoder, args.per_type)
    tallies = {}
    for name, (options, reads) in NAMERS.items():
        tallies[name] = score(rows, TextRoomNamer(encoder, **options), reads)
    chosen = choose({name: choice_score(t) for name, t in tallies.items()})
    text = report(rows, tallies, chosen, (time.perf_counter() - start, time.process_time() - cpu))
    if args.out is None:
        print(text)
    else:
        args.out.write_text(text, encoding="utf-8")
    if args.per_type is None and chosen != DEFAULT:
        print(f"the rule chose {chosen!r}, not TextRoomNamer's default {DEFAULT!r}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
