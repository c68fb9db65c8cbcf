"""The hierarchical scene graph (room -> workspace -> object) of the paper's section 4.1: merging local graphs
into the global one, the room layer, and the dictionaries results and prompts read.

The package by job: ``graph.points`` (point clouds, voxel math), ``graph.nodes`` (object, workspace and room
nodes), ``graph.local_graph`` (one frame -> a local graph), ``graph.association`` (when a view and a node are
one object), ``graph.spatial_index`` (the node tables' x-z grid) and this module (merge and serialisation).

A local graph is built from one frame: detections and workspace segments are back-projected
into world points, and each object is linked to the name-matching workspace whose image box
overlaps it most. Local graphs merge into the global graph: a workspace within 0.5 m of a
global one (or sharing much of its surface) is the same workspace. Nothing here ever sees a
simulator id.

Instance association (one node per object) follows the five rules of ``graph.association``. Views arrive one
at a time, so two partial views of one object can each start a node before a third view links them: whenever a
node absorbs a view, it is tested against the other nodes of its label with the same rules, and any it now
associates with is fused into it (the older id survives; ``MergeReport.fused_objects`` says which id went
where). The best match for a view scores overlap + proximity, or overlap + the contact, contained or footprint
share (+ similarity); ties go to the older node.

Graph update at scale: the graph's node dicts index every node's x-z extent on a 1 m grid hash,
so a merge compares a view only with the nodes whose extents come within the rules' reach
(0.25 m for objects, 0.5 m for workspaces) instead of every node: about 1 ms per frame from 50
to 10,000 objects (``benchmarks/reports/graph_scaling.md``), with results identical to the full
scan (``spatial_index=False``). It refuses point clouds that are empty, not (N, 3), or hold NaN
or infinite coordinates.

The room layer (``rooms``, ``RoomNode``) is built by the agent from the floor it has observed
(``agent.hsgon_agent.build_rooms``, rules there) and handed in whole with ``set_rooms``, which refuses a
workspace in two rooms or in none. ``to_room_dict`` is the paper's dictionary with the room level when
there are two rooms or more; ``to_paper_dict`` stays flat (results record it).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from hsgon_local.graph.association import OBJECT_MATCH_COSINE, OBJECT_MATCH_DISTANCE, association_score
from hsgon_local.graph.local_graph import LocalObject, LocalSceneGraph, LocalWorkspace
from hsgon_local.graph.nodes import ObjectNode, RoomNode, WorkspaceNode
from hsgon_local.graph.points import cosine, extents_touch, voxel_overlap
from hsgon_local.graph.spatial_index import NodeTable

WORKSPACE_MERGE_DISTANCE = 0.5  # the paper's threshold between workspace positions
WORKSPACE_MERGE_OVERLAP = 0.3  # same-name workspaces sharing this much surface are one (long counters)
UNKNOWN_ROOM = "unknown room"  # where a workspace merged after the last room build is listed


@dataclass
class MergeReport:
    new_workspaces: list[str] = field(default_factory=list)
    merged_workspaces: list[str] = field(default_factory=list)
    new_objects: list[str] = field(default_factory=list)
    matched_objects: list[str] = field(default_factory=list)
    object_ids: list[str] = field(default_factory=list)  # the global id of each local object, in order
    fused_objects: dict[str, str] = field(default_factory=dict)  # a node found to duplicate another -> the survivor


Fusion = tuple[ObjectNode, ObjectNode, ObjectNode]  # (the survivor, the node folded into it, the node that grew)


@dataclass
class Association:
    """A frame's objects associated with the graph (``HierarchicalSceneGraph.associate``): per local object, in
    order, its node and the fusions its growth set off; ``report`` the objects' part of the frame's MergeReport.
    What is left for ``merge``: filing each object under the workspace the frame links it to."""

    report: MergeReport
    nodes: list[ObjectNode]
    fusions: list[list[Fusion]]


def _creation_rank(node_id: str) -> float:
    """``obj_k`` -> k; any other id (nodes a caller put in by hand) ranks last."""
    number = node_id.rpartition("_")[2]
    return int(number) if number.isdigit() else math.inf


def _record_fusion(report: MergeReport, drop: str, keep: str) -> None:
    """The frame's report in terms of the surviving node."""
    report.fused_objects = {old: (keep if new == drop else new) for old, new in report.fused_objects.items()}
    report.fused_objects[drop] = keep
    report.object_ids = [keep if i == drop else i for i in report.object_ids]
    report.new_objects = [i for i in report.new_objects if i != drop]
    report.matched_objects = list(dict.fromkeys(keep if i == drop else i for i in report.matched_objects))
    if keep not in report.new_objects and keep not in report.matched_objects:
        report.matched_objects.append(keep)


class HierarchicalSceneGraph:
    """The global graph. Ids are ``ws_k`` / ``obj_k`` in order of creation.

    ``workspaces`` and ``objects`` are dicts that also index their nodes on an x-z grid, so a merge
    compares a view only with the nodes near it. ``spatial_index=False`` scans every node instead
    (the old way, kept to check the index against: the two give identical graphs).

    ``rooms`` is the room layer, empty until the agent builds it (``set_rooms``) from the part of the floor it
    has observed; ``room`` stays the name of the whole (one-room) graph for views that show a single root.
    """

    def __init__(self, room: str = "room", spatial_index: bool = True) -> None:
        self.room = room
        self.rooms: dict[str, RoomNode] = {}
        self._room_of: dict[str, str] = {}
        self.spatial_index = spatial_index
        self.workspaces: dict[str, WorkspaceNode] = NodeTable(by_name=False)
        self.objects: dict[str, ObjectNode] = NodeTable(by_name=True)
        self._next_ws = 0
        self._next_obj = 0

    def copy(self) -> HierarchicalSceneGraph:
        """An independent graph equal to this one: merging into either leaves the other as it was. The nodes
        are new, their point clouds shared (values: a merge replaces a node's cloud, never changes it)."""
        twin = copy.copy(self)
        twin.workspaces, twin.objects = (
            table.with_copies() if isinstance(table, NodeTable) else {k: v.copy() for k, v in table.items()}
            for table in (self.workspaces, self.objects))
        twin.rooms = {k: replace(room, workspace_ids=list(room.workspace_ids)) for k, room in self.rooms.items()}
        twin._room_of = dict(self._room_of)
        return twin

    def _workspaces_near(self, local: LocalWorkspace | WorkspaceNode) -> list[WorkspaceNode]:
        """Every workspace the 0.5 m or shared-surface test could accept (all of them without the index)."""
        if self.spatial_index and isinstance(self.workspaces, NodeTable):
            return self.workspaces.near(local.extent, WORKSPACE_MERGE_DISTANCE)
        return list(self.workspaces.values())

    def _objects_near(self, local: LocalObject | ObjectNode) -> list[ObjectNode]:
        """Every same-label object an association rule could accept: each needs the extents to touch,
        the footprints to touch or the centroids within 0.25 m, so nothing farther is listed."""
        if self.spatial_index and isinstance(self.objects, NodeTable):
            return self.objects.near(local.extent, OBJECT_MATCH_DISTANCE, local.name)
        return [node for node in self.objects.values() if node.name == local.name]

    def merge(self, local: LocalSceneGraph, association: Association | None = None) -> MergeReport:
        """One frame's local graph into the global graph: its objects associated with the graph (unless
        ``association``, made of these objects by ``associate``, already did), its workspaces merged, then each
        object filed under its workspace as the frame links them."""
        if association is None:
            association = self.associate(local.objects)
        elif len(association.nodes) != len(local.objects):
            raise ValueError(f"an association of {len(association.nodes)} objects for a frame of {len(local.objects)}")
        report = association.report
        workspace_ids = [self._merge_workspace(ws, report) for ws in local.workspaces]
        for i, (node, fusions) in enumerate(zip(association.nodes, association.fusions, strict=True)):
            workspace_id = workspace_ids[local.edges[i]] if i in local.edges else None
            if workspace_id is not None and workspace_id != node.workspace_id:
                self._move_object(node, workspace_id)
            for keep, drop, grown in fusions:
                self._file_fusion(keep, drop, grown)
        return report

    def associate(self, objects: Sequence[LocalObject]) -> Association:
        """Each of a frame's objects into the graph, once: into the node it is another view of (else a new
        node), a grown node fused with the nodes it now reaches. The workspaces they sit on wait for ``merge``,
        so the frame's workspaces may be named after this, by the node ids found here (the keyed LVLM)."""
        association = Association(MergeReport(), [], [])
        for obj in objects:
            node = self._associate_object(obj, association.report)
            association.nodes.append(node)
            # it grew: it may now reach a node an earlier, partial view started
            association.fusions.append(self._fuse_duplicates(node, association.report) if node.views > 1 else [])
        return association

    def _merge_workspace(self, local: LocalWorkspace, report: MergeReport) -> str:
        match = self._matching_workspace(local)
        if match is None:
            node = WorkspaceNode(f"ws_{self._next_ws}", local.name, local.box, local.cloud, local.embedding)
            self._next_ws += 1
            self.workspaces[node.id] = node
            report.new_workspaces.append(node.id)
            return node.id
        match.cloud = match.cloud.absorb(local.cloud)
        match.box, match.views = local.box, match.views + 1
        report.merged_workspaces.append(match.id)
        return match.id

    def _matching_workspace(self, local: LocalWorkspace) -> WorkspaceNode | None:
        best, best_distance = None, float("inf")
        for node in self._workspaces_near(local):
            distance = math.dist(node.position, local.position)
            same_surface = (node.name == local.name and extents_touch(node.extent, local.extent)
                            and voxel_overlap(node.voxels, local.voxels) >= WORKSPACE_MERGE_OVERLAP)
            if (distance < WORKSPACE_MERGE_DISTANCE or same_surface) and distance < best_distance:
                best, best_distance = node, distance
        return best

    def _associate_object(self, local: LocalObject, report: MergeReport) -> ObjectNode:
        match = self.match_object(local)
        if match is None:
            match = ObjectNode(f"obj_{self._next_obj}", local.name, local.box, local.cloud, local.embedding)
            self._next_obj += 1
            self.objects[match.id] = match
            report.new_objects.append(match.id)
        else:
            match.cloud = match.cloud.absorb(local.cloud)
            match.box, match.views = local.box, match.views + 1
            if local.embedding is not None:
                match.embedding = local.embedding if match.embedding is None else (match.embedding + local.embedding) / 2
            report.matched_objects.append(match.id)
        report.object_ids.append(match.id)
        return match

    def _fuse_duplicates(self, node: ObjectNode, report: MergeReport) -> list[Fusion]:
        """Fold into one node every same-label node the grown ``node`` now associates with (the rules of
        ``graph.association``, node against node): the older id survives, the newest sighting's box wins. The
        fusions, in order, for ``merge`` to file (the newest sighting's workspace wins there)."""
        fusions: list[Fusion] = []
        while (other := self._duplicate_of(node)) is not None:
            keep, drop = (other, node) if _creation_rank(other.id) < _creation_rank(node.id) else (node, other)
            keep.cloud = keep.cloud.absorb(drop.cloud)
            keep.box, keep.views = node.box, keep.views + drop.views
            if drop.embedding is not None:
                keep.embedding = drop.embedding if keep.embedding is None else (keep.embedding + drop.embedding) / 2
            del self.objects[drop.id]
            _record_fusion(report, drop.id, keep.id)
            fusions.append((keep, drop, node))
            node = keep
        return fusions

    def _file_fusion(self, keep: ObjectNode, drop: ObjectNode, grown: ObjectNode) -> None:
        """A fusion in the workspaces' object lists: the dropped node leaves its workspace, the survivor goes to
        the grown node's workspace (else stays in its own)."""
        workspace_id = grown.workspace_id or keep.workspace_id
        if drop.workspace_id is not None:
            self.workspaces[drop.workspace_id].object_ids.remove(drop.id)
        if workspace_id is not None and workspace_id != keep.workspace_id:
            self._move_object(keep, workspace_id)

    def _duplicate_of(self, node: ObjectNode) -> ObjectNode | None:
        """The oldest other node that ``node`` associates with, if any."""
        for other in self._objects_near(node):
            if other is node or other.name != node.name or association_score(other.cloud, node.cloud) is None:
                continue
            if other.embedding is None or node.embedding is None:
                return other
            if cosine(other.embedding, node.embedding) >= OBJECT_MATCH_COSINE:
                return other
        return None

    def match_object(self, local: LocalObject) -> ObjectNode | None:
        """The global object this local one is another view of, if any: same name,
        one of the five association rules of the module docstring, agreeing embeddings when both have one."""
        best, best_score = None, 0.0
        for node in self._objects_near(local):
            if node.name != local.name:
                continue
            score = association_score(node.cloud, local.cloud)
            if score is None:
                continue
            if node.embedding is not None and local.embedding is not None:
                similarity = cosine(node.embedding, local.embedding)
                if similarity < OBJECT_MATCH_COSINE:
                    continue
                score += similarity
            if score > best_score:
                best, best_score = node, score
        return best

    def _move_object(self, node: ObjectNode, workspace_id: str) -> None:
        if node.workspace_id is not None:
            self.workspaces[node.workspace_id].object_ids.remove(node.id)
        node.workspace_id = workspace_id
        self.workspaces[workspace_id].object_ids.append(node.id)

    # ------------------------------------------------------------ views and export

    def objects_in(self, workspace_id: str) -> list[ObjectNode]:
        return [self.objects[i] for i in self.workspaces[workspace_id].object_ids]

    def to_paper_dict(self) -> dict[str, list[str]]:
        """The paper's dictionary: ``{"countertop(ws_0)": ["bread(obj_1)", ...]}``."""
        return {ws.key: [o.key for o in self.objects_in(ws.id)] for ws in self.workspaces.values()}

    def workspace_key(self, workspace_id: str) -> str:
        return self.workspaces[workspace_id].key

    # ------------------------------------------------------------ the room layer

    def set_rooms(self, rooms: Sequence[RoomNode]) -> None:
        """Replace the room layer. Every workspace must be in exactly one room: the builder assigns each one,
        so a workspace left out or listed twice is a bug, refused here."""
        owner: dict[str, str] = {}
        for room in rooms:
            for ws_id in room.workspace_ids:
                if ws_id in owner:
                    raise ValueError(f"workspace {ws_id} is in two rooms ({owner[ws_id]} and {room.id})")
                if ws_id not in self.workspaces:
                    raise ValueError(f"room {room.id} holds {ws_id}, which is not a workspace of the graph")
                owner[ws_id] = room.id
        missing = [ws_id for ws_id in self.workspaces if ws_id not in owner]
        if rooms and missing:
            raise ValueError(f"workspaces in no room: {missing}")
        if len({room.id for room in rooms}) != len(rooms):
            raise ValueError("two rooms share an id")
        self.rooms = {room.id: room for room in rooms}
        self._room_of = owner

    def room_of(self, workspace_id: str) -> RoomNode | None:
        """The room holding a workspace (None before the room layer is built)."""
        room_id = self._room_of.get(workspace_id)
        return self.rooms[room_id] if room_id is not None else None

    def room_keys(self) -> dict[str, str] | None:
        """Workspace id -> its room's key (``"kitchen(room_0)"``) when the graph has two rooms or more; None with
        one room or none, where the room level says nothing and the flat dictionary stays the paper's."""
        if len(self.rooms) < 2:
            return None
        return {ws_id: self.rooms[room_id].key for ws_id, room_id in self._room_of.items()}

    def to_room_dict(self) -> dict[str, dict[str, list[str]]] | dict[str, list[str]]:
        """The paper's dictionary with the room level, ``{"kitchen(room_0)": {"countertop(ws_0)": [...]}}``, when
        there are two rooms or more (rooms in id order, workspaces in graph order); else ``to_paper_dict()``."""
        keys = self.room_keys()
        flat = self.to_paper_dict()
        if keys is None:
            return flat
        nested: dict[str, dict[str, list[str]]] = {room.key: {} for room in self.rooms.values()}
        for ws in self.workspaces.values():  # one merged after the last build has no room yet
            nested.setdefault(keys.get(ws.id, UNKNOWN_ROOM), {})[ws.key] = flat[ws.key]
        return {key: value for key, value in nested.items() if value}

    def to_json(self) -> dict[str, Any]:
        def position(node: ObjectNode | WorkspaceNode) -> list[float]:
            return [round(v, 4) for v in node.position]

        rooms = {"rooms": [{"id": r.id, "name": r.name, "area": round(r.area, 4), "workspaces": list(r.workspace_ids)}
                           for r in self.rooms.values()]} if self.rooms else {}
        return {
            "room": self.room,
            **rooms,
            "workspaces": [
                {"id": w.id, "name": w.name, "position": position(w), "points": len(w.points), "views": w.views,
                 "objects": list(w.object_ids)}
                for w in self.workspaces.values()
            ],
            "objects": [
                {"id": o.id, "name": o.name, "position": position(o), "points": len(o.points), "views": o.views,
                 "workspace": o.workspace_id}
                for o in self.objects.values()
            ],
        }

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, sort_keys=True)
