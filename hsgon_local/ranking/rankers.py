"""Choosing where to go next: HSG-ON's semantic score, its ablation and two sanity baselines.

* ``SemanticRanker`` (paper 4.2.1, docs/protocol.md section 5): S_i = w_ws * s(workspace_i)
  + w_obj * mean_k s(object_k), s = cosine(name embedding, target embedding); S_i = w_ws * s(ws_i)
  for an empty workspace. With the room layer (``room_weight`` w_room > 0) and the open workspaces in
  two rooms or more, S_i gains w_room * (s(room(i)) - max_r s(r)), s(room) the cosine of the room's
  name and the target, the max over the rooms holding an open workspace: rooms are scored first and
  their workspaces within them (a large w_room ranks all of the best room's workspaces first). The term
  is 0 for every workspace of the best room, and the ranker skips it (no encoder call, the same
  floats) with one room, so a single room ranks exactly as without the layer. w_room = 1.0 (the
  default) weighs the room level as the paper weighs the other two, fixed before any run on houses.
* ``TextRoomNamer``: a room's name is the entry of ``ROOM_NAMES`` with the highest mean cosine between "a <room
  name>" and "a <name>" over the distinct names of its workspaces and objects (ties: the earlier entry). Chosen
  among issue 24 item 5's candidates (votes, prompts, cosines centred per room name, workspace names only) by a
  rule declared beforehand, on the real iTHOR kitchens and bedrooms only, and checked on the held-out living rooms
  and bathrooms (``benchmarks/room_namer.py``, ``benchmarks/reports/room_namer.md``: it names kitchens, bedrooms
  and bathrooms, and living rooms mostly "bedroom"). ``TextRoomNamer(encoder, room_prompt="{}",
  item_prompt="{}")`` is the bare-name namer used before.
* ``NonHierarchicalRanker`` (the paper's ablation): the score of object j is the mean
  similarity of the objects within 0.7 m of it (itself included); candidates are objects.
* ``RandomRanker`` (seeded) and ``NearestRanker``: what any method must beat.
* ``FallbackRanker``: runs a model-backed ranker and, when it raises ``RankerError``, the
  semantic ranker instead, recording why.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types import Candidate, Pose, Ranking
from hsgon_local.types.interfaces import PoseAware, Ranker, RankerError, Resettable, TextEncoder, usage_of


class SimilarityTable:
    """Cosine similarity of names to a target, one encoder call per batch of unseen names."""

    def __init__(self, encoder: TextEncoder) -> None:
        self.encoder = encoder

    def to_target(self, target: str, names: Sequence[str]) -> dict[str, float]:
        unique = sorted(set(names))
        if not unique:
            return {}
        vectors = self.encoder.encode([target, *unique])
        return {name: float(np.dot(vectors[0], vectors[i + 1])) for i, name in enumerate(unique)}


# iTHOR's four room types (the scene sets' only ones), fixed before any run: a room is named one of these.
ROOM_NAMES = ("kitchen", "bedroom", "living room", "bathroom")
UNNAMED_ROOM = "room"  # a room with nothing in it, or named by nobody


@runtime_checkable
class RoomNamer(Protocol):
    """Names a room from the names of the workspaces and objects in it (the agent asks before each decision)."""

    def name_room(self, names: Sequence[str]) -> str: ...


class TextRoomNamer:
    """Names a room (one of ``room_names``) from the distinct names of its contents, with the text encoder.

    ``room_prompt`` / ``item_prompt`` wrap a room name / a content name (at ``{}``) before encoding. ``reference``:
    names whose mean cosine to each room name is subtracted from that room name's cosines (its pull toward every
    object, e.g. ``COCO80_CLASSES``); empty (the default): no centring. ``scale``: the centred cosines also divided
    by the room name's standard deviation over the reference. ``votes``: each content name votes for the room name
    it is closest to and the most votes win (ties: the higher mean); else the highest mean cosine wins."""

    def __init__(self, encoder: TextEncoder, room_names: Sequence[str] = ROOM_NAMES,
                 reference: Sequence[str] = (), votes: bool = False, scale: bool = False,
                 room_prompt: str = "a {}", item_prompt: str = "a {}") -> None:
        if not room_names:
            raise ValueError("the list of room names is empty")
        for label, names in (("room_names", room_names), ("reference", reference)):
            if isinstance(names, str) or not all(isinstance(n, str) and n.strip() for n in names):
                raise ValueError(f"{label} must be a sequence of non-empty names, got {str(names)[:80]!r}")
        for label, prompt in (("room_prompt", room_prompt), ("item_prompt", item_prompt)):
            rest = prompt.replace("{}", "", 1) if isinstance(prompt, str) else "{"
            if not isinstance(prompt, str) or "{}" not in prompt or "{" in rest or "}" in rest:
                raise ValueError(f"{label} must hold one '{{}}' (where the name goes) and no other braces, "
                                 f"got {str(prompt)[:80]!r}")
        for label, flag_value in (("votes", votes), ("scale", scale)):
            if not isinstance(flag_value, bool):
                raise ValueError(f"{label} must be True or False, got {str(flag_value)[:40]!r}")
        if scale and len(set(reference)) < 2:
            raise ValueError("scale needs a reference of two names or more (a standard deviation per room name)")
        self.encoder, self.room_names, self.reference = encoder, tuple(room_names), tuple(reference)
        self.votes, self.scale, self.room_prompt, self.item_prompt = votes, scale, room_prompt, item_prompt
        self._prompted_rooms = [room_prompt.format(r) for r in self.room_names]
        self._statistics: tuple[np.ndarray, np.ndarray] | None = None

    def _reference_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Each room name's mean (and spread) of cosines over the reference, encoded once; 0 (1) without one."""
        if self._statistics is None:
            bias, spread = np.zeros(len(self.room_names)), np.ones(len(self.room_names))
            if self.reference:
                items = [self.item_prompt.format(n) for n in self.reference]
                vectors = self.encoder.encode([*self._prompted_rooms, *items])
                cosines = vectors[:len(self.room_names)] @ vectors[len(self.room_names):].T
                bias = cosines.mean(axis=1)
                spread = np.maximum(cosines.std(axis=1), 1e-9) if self.scale else spread
            self._statistics = bias, spread
        return self._statistics

    def name_room(self, names: Sequence[str]) -> str:
        contents = sorted(set(names))
        if not contents:
            return UNNAMED_ROOM
        bias, spread = self._reference_statistics()
        vectors = self.encoder.encode([*self._prompted_rooms, *(self.item_prompt.format(n) for n in contents)])
        rooms, things = vectors[:len(self.room_names)], vectors[len(self.room_names):]
        centred = (rooms @ things.T - bias[:, None]) / spread[:, None]  # rows: room names; columns: contents
        mean = centred.mean(axis=1)
        if not self.votes:
            return self.room_names[int(np.argmax(mean))]
        votes = np.bincount(np.argmax(centred, axis=0), minlength=len(self.room_names))
        best = np.flatnonzero(votes == votes.max())  # the most votes; among them the higher mean, then the earlier
        return self.room_names[int(best[np.argmax(mean[best])])]


def sort_candidates(candidates: Sequence[Candidate]) -> list[Candidate]:
    """Highest score first; ties broken by id (``id_order``) so the order never depends on dict order or luck: the
    one order of every ranker's candidates."""
    return sorted(candidates, key=lambda c: (-c.score, id_order(c.node_id)))


def nothing_to_rank(ranker: str) -> Ranking:
    """A model ranker's answer once every workspace is visited: no candidates, and no model asked."""
    return Ranking([], ranker, info={"reason": "no unvisited workspace", "requests": 0})


def id_order(node_id: str) -> tuple[str, int]:
    """``ws_10`` after ``ws_9``: ids compare by prefix, then numerically."""
    prefix, _, number = node_id.rpartition("_")
    return (prefix, int(number) if number.isdigit() else 0)


class SemanticRanker:
    name = "semantic"

    def __init__(self, encoder: TextEncoder, workspace_weight: float = 1.0, object_weight: float = 1.0,
                 room_weight: float = 1.0) -> None:
        if not math.isfinite(room_weight) or room_weight < 0:
            raise ValueError(f"room_weight must be a finite number >= 0, got {room_weight}")
        self.similarity = SimilarityTable(encoder)
        self.workspace_weight, self.object_weight, self.room_weight = workspace_weight, object_weight, room_weight

    def workspace_score(self, workspace_similarity: float, object_similarities: Sequence[float]) -> float:
        score = self.workspace_weight * workspace_similarity
        if object_similarities:
            score += self.object_weight * float(np.mean(object_similarities))
        return score

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        open_workspaces = [w for w in graph.workspaces.values() if w.id not in visited]
        names = [w.name for w in open_workspaces] + [o.name for w in open_workspaces for o in graph.objects_in(w.id)]
        rooms = self.open_rooms(graph, [w.id for w in open_workspaces])
        sims = self.similarity.to_target(target, names + sorted(set(rooms.values())))
        best_room = max((sims[name] for name in rooms.values()), default=0.0)
        candidates = []
        for w in open_workspaces:
            score = self.workspace_score(sims[w.name], [sims[o.name] for o in graph.objects_in(w.id)])
            if rooms:
                score += self.room_weight * (sims[rooms[w.id]] - best_room)
            candidates.append(Candidate(w.id, w.name, score, w.position))
        return Ranking(sort_candidates(candidates), ranker=self.name)

    def open_rooms(self, graph: HierarchicalSceneGraph, workspace_ids: Sequence[str]) -> dict[str, str]:
        """Workspace id -> its room's name when the room term applies (w_room > 0, the open workspaces in two
        rooms or more); else empty, and the score is the room-less S_i."""
        return open_room_names(graph, workspace_ids) if self.room_weight != 0 else {}


def open_room_names(graph: HierarchicalSceneGraph, workspace_ids: Sequence[str]) -> dict[str, str]:
    """Workspace id -> its room's name when the given (open) workspaces lie in two rooms or more and each is in a
    room; else empty: with one room the room level cannot tell the candidates apart, so every room-aware ranker
    skips it there and ranks exactly as without the layer (the room set's results stay as they were)."""
    rooms = {ws_id: graph.room_of(ws_id) for ws_id in workspace_ids}
    if None in rooms.values() or len({room.id for room in rooms.values() if room is not None}) < 2:
        return {}
    return {ws_id: room.name for ws_id, room in rooms.items() if room is not None}


class NonHierarchicalRanker:
    name = "nonhier"

    def __init__(self, encoder: TextEncoder, radius: float = 0.7) -> None:
        self.similarity = SimilarityTable(encoder)
        self.radius = radius

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        objects = list(graph.objects.values())
        if not objects:
            return Ranking([], ranker=self.name)
        sims = self.similarity.to_target(target, [o.name for o in objects])
        positions = np.array([o.position for o in objects])
        values = np.array([sims[o.name] for o in objects])
        candidates = []
        for j, obj in enumerate(objects):
            if obj.id in visited:
                continue
            near = np.linalg.norm(positions - positions[j], axis=1) <= self.radius
            candidates.append(Candidate(obj.id, obj.name, float(values[near].mean()), obj.position))
        return Ranking(sort_candidates(candidates), ranker=self.name)


class RandomRanker:
    """A random order of the unvisited workspaces, from a seed the agent resets per episode."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = random.Random(seed)

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        open_workspaces = [w for w in graph.workspaces.values() if w.id not in visited]
        order = list(range(len(open_workspaces)))
        self._rng.shuffle(order)
        candidates = [
            Candidate(open_workspaces[i].id, open_workspaces[i].name, 1.0 / (rank + 1), open_workspaces[i].position)
            for rank, i in enumerate(order)
        ]
        return Ranking(candidates, ranker=self.name)


class NearestRanker:
    """The unvisited workspace nearest to the agent (straight line on the floor)."""

    name = "nearest"

    def __init__(self) -> None:
        self._pose: Pose | None = None

    def set_pose(self, pose: Pose) -> None:
        self._pose = pose

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        x, z = self._pose.xz if self._pose else (0.0, 0.0)
        candidates = [
            Candidate(w.id, w.name, -math.hypot(w.position[0] - x, w.position[2] - z), w.position)
            for w in graph.workspaces.values()
            if w.id not in visited
        ]
        return Ranking(sort_candidates(candidates), ranker=self.name)


class FallbackRanker:
    """A model-backed ranker with the semantic ranker behind it for when the model fails.

    Every decision is counted as served by the model or by the fallback, so an episode (and a run)
    can tell whether the model ranker answered at all (``--on-model-failure``).
    """

    def __init__(self, primary: Ranker, fallback: Ranker) -> None:
        self.primary, self.fallback = primary, fallback
        self.name = primary.name
        self.served = 0
        self.fell_back = 0
        self.last_failure: str | None = None

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        if not any(w not in visited for w in graph.workspaces):
            return Ranking([], ranker=self.name)  # nothing to ask the model about
        try:
            ranking = self.primary.rank(target, graph, visited)
            self.served += 1
        except RankerError as exc:
            ranking = self.fallback.rank(target, graph, visited)
            ranking.fallback = f"{self.primary.name} failed ({exc}); used {self.fallback.name}"
            self.fell_back += 1
            self.last_failure = str(exc)
        return ranking

    def reset(self, seed: int) -> None:
        self.served = self.fell_back = 0
        self.last_failure = None
        for ranker in (self.primary, self.fallback):
            if isinstance(ranker, Resettable):
                ranker.reset(seed)

    def pop_usage(self) -> dict[str, float]:
        return usage_of(self.primary)

    def set_pose(self, pose: Pose) -> None:
        for ranker in (self.primary, self.fallback):
            if isinstance(ranker, PoseAware):
                ranker.set_pose(pose)
