"""The graph's nodes: objects and workspaces (each a ``PointCloud`` filed in the graph's spatial index) and the
rooms of the agent's own floor segmentation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from hsgon_local.graph.points import CloudGeometry, PointCloud
from hsgon_local.graph.spatial_index import IndexedNode
from hsgon_local.types import Box2D

_N = TypeVar("_N", bound="_Node")


class _Node(CloudGeometry, IndexedNode):
    """What object and workspace nodes share: a cloud whose replacement re-files the node in the
    graph's spatial index (``graph.spatial_index.NodeTable``), whoever replaces it (a merge, a tool assigning ``points``)."""

    id: str
    name: str

    @property
    def cloud(self) -> PointCloud:
        return self._cloud

    @cloud.setter
    def cloud(self, value: PointCloud) -> None:
        self._cloud = value
        self._refile()

    def copy(self: _N) -> _N:
        """The same node, in no table yet; its cloud is shared (a value: merges replace it, never change it)."""
        twin = object.__new__(type(self))
        twin.__dict__.update((k, v) for k, v in self.__dict__.items() if k != "_tables")
        return twin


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

    def copy(self) -> WorkspaceNode:
        twin = super().copy()
        twin.object_ids = list(self.object_ids)
        return twin

    @property
    def key(self) -> str:
        return f"{self.name}({self.id})"


@dataclass
class RoomNode:
    """A room of the agent's own segmentation of the floor it has observed (``agent.hsgon_agent.build_rooms``):
    never a scene label. ``name`` comes from its workspaces and objects (``"room"`` when nothing named it)."""

    id: str  # room_k, numbered in the (x, z) order of the room's first observed grid point; renumbered per build
    name: str
    workspace_ids: list[str]
    area: float  # square metres of observed free floor

    @property
    def key(self) -> str:
        return f"{self.name}({self.id})"
