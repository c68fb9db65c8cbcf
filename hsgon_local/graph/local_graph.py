"""The local graph of one frame: detections and workspace segments back-projected into world points, and
each object linked to the name-matching workspace whose image box overlaps it most. Pixels without valid depth
(or beyond the setting's range) are dropped, and so is any node left with no points."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hsgon_local.graph.points import CloudGeometry, PointCloud
from hsgon_local.types import Box2D, Detection, Observation, Segment
from hsgon_local.types.geometry import backproject, box_intersection, box_mask


@dataclass
class LocalObject(CloudGeometry):
    name: str
    box: Box2D
    cloud: PointCloud
    workspace_name: str | None
    embedding: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.cloud, PointCloud):  # plain points are welcome too
            self.cloud = PointCloud.of(self.cloud)


@dataclass
class LocalWorkspace(CloudGeometry):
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
    clouds = object_clouds if object_clouds is not None else detection_clouds(observation, detections, max_depth)
    objects = local_objects(detections, clouds, workspace_names, embeddings)
    workspaces: list[LocalWorkspace] = []
    for segment in segments:
        points = backproject(observation.depth, observation.pose, observation.intrinsics, segment.mask, max_depth)
        if len(points):
            workspaces.append(LocalWorkspace(segment.name, segment.box, PointCloud.of(points)))
    return LocalSceneGraph(objects, workspaces, link_objects_to_workspaces(objects, workspaces))


def local_objects(detections: Sequence[Detection], clouds: Sequence[PointCloud | None],
                  workspace_names: Mapping[int, str] | None = None,
                  embeddings: Mapping[int, np.ndarray] | None = None) -> list[LocalObject]:
    """The frame's objects: one per detection with points (its cloud not None), in detection order, with the
    workspace name the LVLM gave it (by detection index) if any."""
    objects = []
    for index, (detection, cloud) in enumerate(zip(detections, clouds, strict=True)):
        if cloud is not None:
            name = workspace_names.get(index) if workspace_names else None
            embedding = embeddings.get(index) if embeddings else None
            objects.append(LocalObject(detection.label, detection.box, cloud, name, embedding))
    return objects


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
