"""The hierarchical scene graph (room -> workspace -> object) of the paper's section 4.1.

A local graph is built from one frame: detections and workspace segments are back-projected
into world points, and each object is linked to the name-matching workspace whose image box
overlaps it most. Local graphs merge into the global graph: a workspace within 0.5 m of a
global one (or sharing much of its surface) is the same workspace. Nothing here ever sees a
simulator id.

Instance association (one node per object). A local object is another view of a global node
of the same label when, with occupancy measured on a 5 cm voxel grid over *every* point of
each view (not the bounded sample kept for memory), any of these holds:

1. **overlap**: at least 10 % of the smaller cloud's voxels are occupied by the other
   (ConceptGraphs-style);
2. **proximity**: the centroids lie within 0.25 m of each other;
3. **contact of compatible parts**: the clouds touch (at least 3 voxels of the smaller cloud,
   or all of it when it has fewer, are face-, edge- or corner-neighbours of the other's
   voxels, i.e. a gap under 5 cm always counts and up to ~10 cm may) *and* the parts fit one
   object: their vertical extents overlap by at least half of the shorter one (two faces of
   one fridge, seen from two sides), or their horizontal (x-z) footprints overlap by at least
   half of the smaller one's 5 cm cells (the lower and the upper part of one face, seen from
   near and far);
4. **containment**: at least 90 % of the smaller cloud's voxels lie inside the other's
   bounding box (padded by one voxel): a sliver of a face the earlier views missed, or a full
   view of what was only a sliver;
5. **stacked parts**: their footprints overlap by at least half of the smaller one's cells and
   the vertical gap between them is at most the shorter part's own height and at most 0.5 m
   (the lower and upper part of a fridge door with the middle occluded by a counter; a mug on
   the shelf 25 cm above a 10 cm mug is not one).

Views arrive one at a time, so two partial views of one object can each start a node before a
third view links them: whenever a node absorbs a view, it is tested against the other nodes of
its label with the same rules, and any it now associates with is fused into it (the older id
survives; ``MergeReport.fused_objects`` says which id went where). The best match for a view
scores overlap + proximity, or overlap + the contact, contained or footprint share
(+ similarity); ties go to the older node.

Rules 3-5 and the fusion are what hold tall objects together: partial views at different
heights, or of perpendicular faces, share few voxels and have centroids a metre apart, but they
touch, or one lies in the other's box. Over the benchmark's 360 oracle episodes
(``benchmarks/reports/association.md``) the duplicate rate (nodes per true instance - 1) fell
from 0.147 to 0.022; the share of nodes holding two true instances rose from 0.7 % to 1.5 %.
Two same-label objects that do not touch (stools side by side, mugs 30 cm apart, a mug on the
shelf above another) stay two nodes; two that touch and fit become one (the merged pairs in the
benchmark's constrained episodes all have boxes within 5 cm: vases side by side on a counter, a
butter knife against a knife, two chairs whose boxes meet): geometry alone can't tell them apart,
which is what the optional visual embedding is for. When both carry an embedding, the embeddings
must also agree (cosine >= 0.75).

Graph update at scale: the graph's node dicts index every node's x-z extent on a 1 m grid hash,
so a merge compares a view only with the nodes whose extents come within the rules' reach
(0.25 m for objects, 0.5 m for workspaces) instead of every node: about 1 ms per frame from 50
to 10,000 objects (``benchmarks/reports/graph_scaling.md``), with results identical to the full
scan (``spatial_index=False``). It refuses point clouds that are empty, not (N, 3), or hold NaN
or infinite coordinates.

The room layer (``rooms``, ``RoomNode``) is built by the agent from the floor it has observed
(``navigation.build_rooms``, rules there) and handed in whole with ``set_rooms``, which refuses a
workspace in two rooms or in none. ``to_room_dict`` is the paper's dictionary with the room level when
there are two rooms or more; ``to_paper_dict`` stays flat (results record it).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hsgon_local.graph.spatial_index import IndexedNode, NodeTable
from hsgon_local.types import Box2D, Detection, Observation, Segment
from hsgon_local.types.geometry import backproject, box_intersection, box_mask

MAX_POINTS = 1500  # points kept per node: enough for overlap tests, bounded memory
VOXEL = 0.05  # metres: the grid on which point overlap is measured
WORKSPACE_MERGE_DISTANCE = 0.5  # the paper's threshold between workspace positions
WORKSPACE_MERGE_OVERLAP = 0.3  # same-name workspaces sharing this much surface are one (long counters)
OBJECT_MATCH_OVERLAP = 0.1
OBJECT_MATCH_DISTANCE = 0.25
OBJECT_MATCH_COSINE = 0.75
CONTACT_MIN_VOXELS = 3  # touching voxels needed for rule 3 (fewer when the smaller cloud is smaller than that)
CONTACT_VERTICAL_OVERLAP = 0.5  # share of the shorter vertical extent the two must share (rule 3)
CONTACT_FOOTPRINT_OVERLAP = 0.5  # or: share of the smaller x-z footprint the two must share (rule 3)
CONTAINED_SHARE = 0.9  # share of the smaller cloud's voxels inside the other's box (rule 4)
STACKED_MAX_GAP = 0.5  # metres: the most a stacked part may float above the other (rule 5)
UNKNOWN_ROOM = "unknown room"  # where a workspace merged after the last room build is listed
_FIELD = (1 << 21) - 1  # one axis of a voxel code
_Y_BITS = np.int64(_FIELD << 21)


def bound_points(points: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """At most ``limit`` points, evenly spaced through the array (deterministic)."""
    if len(points) <= limit:
        return points
    index = np.linspace(0, len(points) - 1, limit).round().astype(int)
    return points[index]


def voxel_keys(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """Sorted unique int64 codes of the voxels the points occupy (21 bits per axis: +-52 km at 5 cm)."""
    cells = np.floor(np.asarray(points) / voxel).astype(np.int64) + (1 << 20)
    return np.unique((cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2])


def voxel_overlap(keys_a: np.ndarray, keys_b: np.ndarray) -> float:
    """Share of the smaller voxel set that the other also occupies (0..1)."""
    if len(keys_a) == 0 or len(keys_b) == 0:
        return 0.0
    return len(np.intersect1d(keys_a, keys_b, assume_unique=True)) / min(len(keys_a), len(keys_b))


def point_overlap(a: np.ndarray, b: np.ndarray, voxel: float = VOXEL) -> float:
    """Share of the smaller cloud's voxels that the other cloud also occupies (0..1)."""
    return voxel_overlap(voxel_keys(a, voxel), voxel_keys(b, voxel))


# The 26 neighbours of a voxel and itself, as offsets on the packed codes: each axis field
# stays inside its 21 bits for any cell within +-52 km, so adding a packed offset never borrows.
_NEIGHBOUR_OFFSETS = np.array(
    [(dx << 42) + (dy << 21) + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], dtype=np.int64
)


def voxel_contact(keys_a: np.ndarray, keys_b: np.ndarray) -> int:
    """How many voxels of the smaller set occupy or neighbour (26-connectivity) a voxel of the other."""
    small, large = (keys_a, keys_b) if len(keys_a) <= len(keys_b) else (keys_b, keys_a)
    if len(small) == 0:
        return 0
    near = np.isin(small[:, None] + _NEIGHBOUR_OFFSETS[None, :], large, kind="sort" if len(large) > 64 else None)
    return int(near.any(axis=1).sum())


def footprint_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique x-z cells (the horizontal footprint) of a voxel set."""
    return np.unique(keys & ~_Y_BITS)


def interval_overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Length shared by two intervals over the shorter one's length (0..1; 1 when either is a point inside)."""
    shared = min(a[1], b[1]) - max(a[0], b[0])
    shorter = min(a[1] - a[0], b[1] - b[0])
    if shared < 0:
        return 0.0
    return 1.0 if shorter <= 0 else min(1.0, shared / shorter)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.dot(a, b) / max(1e-12, float(np.linalg.norm(a) * np.linalg.norm(b))))


# ---------------------------------------------------------------- nodes


def _extents_touch(a: tuple[list[float], list[float]], b: tuple[list[float], list[float]]) -> bool:
    """Whether two padded boxes intersect: a cheap test before the voxel overlap (plain floats:
    numpy's per-call overhead dominates on three numbers)."""
    return all(a[0][k] <= b[1][k] and b[0][k] <= a[1][k] for k in range(3))


@dataclass(frozen=True)
class PointCloud:
    """A node's world points (bounded) with what matching needs, computed once.

    ``voxels`` is the occupancy of every point ever given (computed before the bound, and a
    union over absorbed views), so the bound on ``points`` never shrinks what overlap tests see;
    ``extent`` (padded by one voxel) likewise covers every point; ``position`` is the mean of
    ``points``.
    """

    points: np.ndarray
    voxels: np.ndarray
    extent: tuple[list[float], list[float]]
    position: tuple[float, float, float]

    @classmethod
    def of(cls, points: np.ndarray) -> PointCloud:
        full = np.asarray(points, dtype=float)
        if full.ndim != 2 or full.shape[1] != 3 or len(full) == 0:
            raise ValueError(f"a node's points must be a non-empty (N, 3) array, got shape {full.shape}")
        if not np.isfinite(full).all():
            raise ValueError("a node's points hold NaN or infinite coordinates: drop invalid depth before building nodes")
        extent = ((full.min(axis=0) - VOXEL).tolist(), (full.max(axis=0) + VOXEL).tolist())
        voxels = voxel_keys(full)  # before the bound: a subsample leaves holes in a big face's occupancy
        points = bound_points(full)
        return cls(points, voxels, extent, tuple(float(v) for v in points.mean(axis=0)))  # type: ignore[arg-type]

    @property
    def vertical(self) -> tuple[float, float]:
        """The cloud's height interval (y), without the extent's padding."""
        return (self.extent[0][1] + VOXEL, self.extent[1][1] - VOXEL)

    def absorb(self, other: PointCloud) -> PointCloud:
        points = bound_points(np.concatenate([self.points, other.points]))
        extent = ([min(a, b) for a, b in zip(self.extent[0], other.extent[0], strict=True)],
                  [max(a, b) for a, b in zip(self.extent[1], other.extent[1], strict=True)])
        position = tuple(float(v) for v in points.mean(axis=0))
        return PointCloud(points, np.union1d(self.voxels, other.voxels), extent, position)  # type: ignore[arg-type]


class _Geometry:
    """``points``, ``position``, ``voxels`` and ``extent`` of a node, from its PointCloud.

    Assigning ``points`` directly (tests, tools) rebuilds the cloud, so derived values never go stale.
    """

    cloud: PointCloud

    @property
    def points(self) -> np.ndarray:
        return self.cloud.points

    @points.setter
    def points(self, value: np.ndarray) -> None:
        self.cloud = PointCloud.of(value)

    @property
    def position(self) -> tuple[float, float, float]:
        return self.cloud.position

    @property
    def voxels(self) -> np.ndarray:
        return self.cloud.voxels

    @property
    def extent(self) -> tuple[list[float], list[float]]:
        return self.cloud.extent


class _Node(_Geometry, IndexedNode):
    """What object and workspace nodes share: a cloud whose replacement re-files the node in the
    graph's spatial index (``graph_index.NodeTable``), whoever replaces it (a merge, a tool assigning ``points``)."""

    id: str
    name: str

    @property
    def cloud(self) -> PointCloud:
        return self._cloud

    @cloud.setter
    def cloud(self, value: PointCloud) -> None:
        self._cloud = value
        self._refile()


class ObjectNode(_Node):
    def __init__(self, id: str, name: str, box: Box2D, points: np.ndarray | PointCloud,  # noqa: A002
                 embedding: np.ndarray | None = None, workspace_id: str | None = None, views: int = 1) -> None:
        self.id, self.name, self.box = id, name, box
        self.cloud = points if isinstance(points, PointCloud) else PointCloud.of(points)
        self.embedding, self.workspace_id, self.views = embedding, workspace_id, views

    @property
    def key(self) -> str:
        return f"{self.name}({self.id})"


class WorkspaceNode(_Node):
    def __init__(self, id: str, name: str, box: Box2D, points: np.ndarray | PointCloud,  # noqa: A002
                 embedding: np.ndarray | None = None, object_ids: list[str] | None = None, views: int = 1) -> None:
        self.id, self.name, self.box = id, name, box
        self.cloud = points if isinstance(points, PointCloud) else PointCloud.of(points)
        self.embedding, self.object_ids, self.views = embedding, list(object_ids or []), views

    @property
    def key(self) -> str:
        return f"{self.name}({self.id})"


@dataclass
class RoomNode:
    """A room of the agent's own segmentation of the floor it has observed (``navigation.build_rooms``):
    never a scene label. ``name`` comes from its workspaces and objects (``"room"`` when nothing named it)."""

    id: str  # room_k, numbered in the (x, z) order of the room's first observed grid point; renumbered per build
    name: str
    workspace_ids: list[str]
    area: float  # square metres of observed free floor

    @property
    def key(self) -> str:
        return f"{self.name}({self.id})"


# ---------------------------------------------------------------- the local graph of one frame


@dataclass
class LocalObject(_Geometry):
    name: str
    box: Box2D
    cloud: PointCloud
    workspace_name: str | None
    embedding: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.cloud, PointCloud):  # plain points are welcome too
            self.cloud = PointCloud.of(self.cloud)


@dataclass
class LocalWorkspace(_Geometry):
    name: str
    box: Box2D
    cloud: PointCloud
    embedding: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.cloud, PointCloud):
            self.cloud = PointCloud.of(self.cloud)


@dataclass
class LocalSceneGraph:
    objects: list[LocalObject]
    workspaces: list[LocalWorkspace]
    edges: dict[int, int]  # local object index -> local workspace index


def build_local_graph(
    observation: Observation,
    detections: Sequence[Detection],
    workspace_names: Mapping[int, str],
    segments: Sequence[Segment],
    max_depth: float | None = None,
    embeddings: Mapping[int, np.ndarray] | None = None,
    object_clouds: Sequence[PointCloud | None] | None = None,
) -> LocalSceneGraph:
    """Nodes and edges of one frame. Pixels without valid depth (or beyond ``max_depth``) are dropped,
    and so is any node left with no points: the robot did not really perceive it."""
    objects: list[LocalObject] = []
    clouds = object_clouds if object_clouds is not None else detection_clouds(observation, detections, max_depth)
    for index, (detection, cloud) in enumerate(zip(detections, clouds, strict=True)):
        if cloud is None:
            continue
        embedding = embeddings.get(index) if embeddings else None
        objects.append(LocalObject(detection.label, detection.box, cloud, workspace_names.get(index), embedding))
    workspaces: list[LocalWorkspace] = []
    for segment in segments:
        points = backproject(observation.depth, observation.pose, observation.intrinsics, segment.mask, max_depth)
        if len(points):
            workspaces.append(LocalWorkspace(segment.name, segment.box, PointCloud.of(points)))
    return LocalSceneGraph(objects, workspaces, link_objects_to_workspaces(objects, workspaces))


def detection_clouds(
    observation: Observation, detections: Sequence[Detection], max_depth: float | None = None
) -> list[PointCloud | None]:
    """World points of each detection's mask (or box) with valid depth; None where there are none."""
    clouds: list[PointCloud | None] = []
    for detection in detections:
        mask = detection.mask if detection.mask is not None else box_mask(observation.depth.shape, detection.box)
        points = backproject(observation.depth, observation.pose, observation.intrinsics, mask, max_depth)
        clouds.append(PointCloud.of(points) if len(points) else None)
    return clouds


def link_objects_to_workspaces(objects: Sequence[LocalObject], workspaces: Sequence[LocalWorkspace]) -> dict[int, int]:
    """Each object -> the workspace of its inferred name whose box overlaps its box most.

    When no same-name box overlaps (a thin surface seen edge-on), the nearest same-name
    workspace within 1 m is taken instead, so a clearly named object is not orphaned.
    """
    edges: dict[int, int] = {}
    for i, obj in enumerate(objects):
        candidates = [j for j, ws in enumerate(workspaces) if ws.name == obj.workspace_name]
        if not candidates:
            continue
        overlaps = [box_intersection(obj.box, workspaces[j].box) for j in candidates]
        if max(overlaps) > 0:
            edges[i] = candidates[int(np.argmax(overlaps))]
            continue
        distances = [math.dist(workspaces[j].position, obj.position) for j in candidates]
        if min(distances) <= 1.0:
            edges[i] = candidates[int(np.argmin(distances))]
    return edges


# ---------------------------------------------------------------- instance association


def association_score(node: PointCloud, local: PointCloud) -> float | None:
    """How well a local view fits a same-label node (higher is better), or None when no rule of the
    module docstring says they are one object."""
    distance = math.dist(node.position, local.position)
    proximity = max(0.0, 1.0 - distance / OBJECT_MATCH_DISTANCE)
    overlap = 0.0
    if _extents_touch(node.extent, local.extent):  # padded by a voxel: else no overlap, contact or containment
        overlap = voxel_overlap(node.voxels, local.voxels)
        if overlap >= OBJECT_MATCH_OVERLAP or distance <= OBJECT_MATCH_DISTANCE:
            return overlap + proximity
        smaller = min(len(node.voxels), len(local.voxels))
        touching = voxel_contact(node.voxels, local.voxels)
        if touching >= min(CONTACT_MIN_VOXELS, smaller) and _parts_fit(node, local):
            return overlap + touching / smaller
        contained = _contained_share(node, local)
        if contained >= CONTAINED_SHARE:
            return overlap + contained
    elif distance <= OBJECT_MATCH_DISTANCE:
        return proximity
    if _footprints_touch(node.extent, local.extent) and _stacked(node.vertical, local.vertical):
        footprint = voxel_overlap(footprint_keys(node.voxels), footprint_keys(local.voxels))
        if footprint >= CONTACT_FOOTPRINT_OVERLAP:
            return overlap + footprint
    return None


def _footprints_touch(a: tuple[list[float], list[float]], b: tuple[list[float], list[float]]) -> bool:
    return a[0][0] <= b[1][0] and b[0][0] <= a[1][0] and a[0][2] <= b[1][2] and b[0][2] <= a[1][2]


def _stacked(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether one height interval sits above the other with a gap no taller than the shorter part (<= 0.5 m)."""
    gap = max(a[0], b[0]) - min(a[1], b[1])
    return gap <= min(a[1] - a[0], b[1] - b[0], STACKED_MAX_GAP)


def _contained_share(a: PointCloud, b: PointCloud) -> float:
    """Share of the smaller cloud's voxel centres inside the larger cloud's padded bounding box."""
    small, large = (a, b) if len(a.voxels) <= len(b.voxels) else (b, a)
    if len(small.voxels) == 0:
        return 0.0
    centres = (_voxel_cells(small.voxels) + 0.5) * VOXEL
    low, high = np.asarray(large.extent[0]), np.asarray(large.extent[1])
    return float(np.mean(np.all((centres >= low) & (centres <= high), axis=1)))


def _voxel_cells(keys: np.ndarray) -> np.ndarray:
    """(N, 3) integer cells of packed voxel codes (the inverse of ``voxel_keys``)."""
    return np.stack([(keys >> 42) & _FIELD, (keys >> 21) & _FIELD, keys & _FIELD], axis=1) - (1 << 20)


def _parts_fit(a: PointCloud, b: PointCloud) -> bool:
    """Whether two touching clouds can be parts of one object: they span the same heights, or one
    stands on the other's footprint."""
    if interval_overlap(a.vertical, b.vertical) >= CONTACT_VERTICAL_OVERLAP:
        return True
    return voxel_overlap(footprint_keys(a.voxels), footprint_keys(b.voxels)) >= CONTACT_FOOTPRINT_OVERLAP


# ---------------------------------------------------------------- the global graph


@dataclass
class MergeReport:
    new_workspaces: list[str] = field(default_factory=list)
    merged_workspaces: list[str] = field(default_factory=list)
    new_objects: list[str] = field(default_factory=list)
    matched_objects: list[str] = field(default_factory=list)
    object_ids: list[str] = field(default_factory=list)  # the global id of each local object, in order
    fused_objects: dict[str, str] = field(default_factory=dict)  # a node found to duplicate another -> the survivor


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

    def merge(self, local: LocalSceneGraph) -> MergeReport:
        report = MergeReport()
        workspace_ids = [self._merge_workspace(ws, report) for ws in local.workspaces]
        for i, obj in enumerate(local.objects):
            workspace_id = workspace_ids[local.edges[i]] if i in local.edges else None
            self._merge_object(obj, workspace_id, report)
        return report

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
            same_surface = (node.name == local.name and _extents_touch(node.extent, local.extent)
                            and voxel_overlap(node.voxels, local.voxels) >= WORKSPACE_MERGE_OVERLAP)
            if (distance < WORKSPACE_MERGE_DISTANCE or same_surface) and distance < best_distance:
                best, best_distance = node, distance
        return best

    def _merge_object(self, local: LocalObject, workspace_id: str | None, report: MergeReport) -> None:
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
        if workspace_id is not None and workspace_id != match.workspace_id:
            self._move_object(match, workspace_id)
        if match.views > 1:  # it grew: it may now reach a node an earlier, partial view started
            self._fuse_duplicates(match, report)

    def _fuse_duplicates(self, node: ObjectNode, report: MergeReport) -> None:
        """Fold into one node every same-label node the grown ``node`` now associates with (the rules of
        the module docstring, node against node): the older id survives, the newest sighting's box and
        workspace win."""
        while (other := self._duplicate_of(node)) is not None:
            keep, drop = (other, node) if _creation_rank(other.id) < _creation_rank(node.id) else (node, other)
            keep.cloud = keep.cloud.absorb(drop.cloud)
            keep.box, keep.views = node.box, keep.views + drop.views
            if drop.embedding is not None:
                keep.embedding = drop.embedding if keep.embedding is None else (keep.embedding + drop.embedding) / 2
            workspace_id = node.workspace_id or keep.workspace_id
            if drop.workspace_id is not None:
                self.workspaces[drop.workspace_id].object_ids.remove(drop.id)
            del self.objects[drop.id]
            if workspace_id is not None and workspace_id != keep.workspace_id:
                self._move_object(keep, workspace_id)
            _record_fusion(report, drop.id, keep.id)
            node = keep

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
