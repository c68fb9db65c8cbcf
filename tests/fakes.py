"""Test doubles shared by the suites: each implements a whole interface once, and tests inject them.

Fakes stand in only where a real thing can't be had in a test (a model's judgement, a failing ranker);
the real graph, environment and runner are used everywhere else.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hsgon_local.graph.nodes import ObjectNode, WorkspaceNode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types import Ranking


class TinyEncoder:
    """A TextEncoder that gives each distinct text of a call its own unit vector (all cosines 0)."""

    name = "tiny"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        return np.eye(len(texts), max(4, len(texts)))[: len(texts)]


class BuggyRanker:
    """A Ranker whose own code is broken (a stray KeyError): the CLI must call it a bug, not bad input."""

    name = "buggy"

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        return {}["no such key"]


def add_workspace(graph: HierarchicalSceneGraph, node_id: str, name: str, position, objects=()) -> None:
    graph.workspaces[node_id] = WorkspaceNode(node_id, name, (0, 0, 1, 1), np.array([position], dtype=float))
    for obj_id, obj_name, obj_position in objects:
        add_object(graph, obj_id, obj_name, obj_position, node_id)


def add_object(graph: HierarchicalSceneGraph, node_id: str, name: str, position, workspace_id: str | None = None):
    graph.objects[node_id] = ObjectNode(node_id, name, (0, 0, 1, 1), np.array([position], dtype=float),
                                        workspace_id=workspace_id)
    if workspace_id is not None:
        graph.workspaces[workspace_id].object_ids.append(node_id)


def workspace_graph(spec: Sequence[tuple[str, Sequence[str]]]) -> HierarchicalSceneGraph:
    """A graph with workspace ``ws_i`` named ``spec[i][0]`` 1 m apart along x, holding objects ``spec[i][1]``."""
    graph = HierarchicalSceneGraph()
    for i, (name, objects) in enumerate(spec):
        add_workspace(graph, f"ws_{i}", name, (float(i), 0.9, 1.0))
        for label in objects:
            add_object(graph, f"obj_{len(graph.objects)}", label, (float(i), 1.0, 1.0), f"ws_{i}")
    return graph
