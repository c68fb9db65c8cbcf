"""Ground-truth scene graphs of a scene's receptacles, for tests and benchmarks of the rankers.

A workspace is a furniture-level receptacle as ``Scene.furniture_parent`` defines it (so the graph
agrees with the oracle perception and the evaluator): each non-structural object goes under its
furniture parent; objects that only the floor holds are left out (the floor is no workspace).
Receptacles that hold nothing appear as empty workspaces when they are furniture themselves (not
pickupable, not the floor, and standing on the floor or on nothing: an appliance on a counter yields
to the counter, as in ``furniture_parent``). Names are the natural lower-case words, positions the
box centres. This builds graphs from simulator truth; the agent never sees one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hsgon_local.graph.nodes import ObjectNode, WorkspaceNode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types.vocabulary import STRUCTURAL_TYPES, natural_name
from hsgon_local.world.scenes import Scene, SceneObject


def workspace_children(scene: Scene, exclude_types: Sequence[str] = ()) -> dict[str, list[SceneObject]]:
    """Scene workspace object id -> the objects it holds (scene order): holders first, then empty furniture."""
    excluded = set(exclude_types)
    holders: dict[str, list[SceneObject]] = {}
    for obj in scene.objects:
        if obj.type in STRUCTURAL_TYPES or obj.type in excluded:
            continue
        parent = scene.furniture_parent(obj)
        if parent is None or parent.type == "Floor":
            continue
        holders.setdefault(parent.id, []).append(obj)
    order = sorted(holders, key=[o.id for o in scene.objects].index)
    children = {ws_id: holders[ws_id] for ws_id in order}
    for obj in scene.objects:
        if obj.id in children or not obj.receptacle or obj.pickupable or obj.type == "Floor":
            continue
        if obj.id in {o.id for held in holders.values() for o in held}:
            continue  # it sits in a workspace itself (an appliance on a counter)
        below = scene.furniture_parent(obj)
        if below is None or below.type == "Floor":
            children[obj.id] = []
    return children


def receptacle_graph(
    scene: Scene,
    max_workspaces: int | None = None,
    exclude_types: Sequence[str] = (),
    source_ids: dict[str, str] | None = None,
) -> HierarchicalSceneGraph:
    """A ground-truth HSG of a scene: ``ws_0..`` (holders first, then empty furniture; at most
    ``max_workspaces``), ``obj_0..`` under them. Objects of ``exclude_types`` (e.g. the target) are
    left out. ``source_ids``, when given, is filled with graph id -> scene object id (for scoring)."""
    if max_workspaces is not None and max_workspaces < 1:
        raise ValueError(f"max_workspaces must be >= 1 or None, got {max_workspaces}")
    children = workspace_children(scene, exclude_types)
    order = list(children)[:max_workspaces]
    graph = HierarchicalSceneGraph(room=scene.name)
    for ws_index, ws_obj_id in enumerate(order):
        ws = scene.object(ws_obj_id)
        ws_id = f"ws_{ws_index}"
        node = WorkspaceNode(ws_id, natural_name(ws.type), (0, 0, 1, 1), np.asarray([ws.aabb_center], dtype=float))
        graph.workspaces[ws_id] = node
        if source_ids is not None:
            source_ids[ws_id] = ws_obj_id
        for obj in children[ws_obj_id]:
            obj_id = f"obj_{len(graph.objects)}"
            if source_ids is not None:
                source_ids[obj_id] = obj.id
            graph.objects[obj_id] = ObjectNode(
                obj_id, natural_name(obj.type), (0, 0, 1, 1), np.asarray([obj.aabb_center], dtype=float), workspace_id=ws_id
            )
            node.object_ids.append(obj_id)
    graph._next_ws, graph._next_obj = len(graph.workspaces), len(graph.objects)
    return graph


def target_holders(scene: Scene, source_ids: dict[str, str], target_type: str) -> set[str]:
    """The graph workspace ids whose furniture holds an instance of ``target_type`` (hit@1's truth)."""
    workspace_of = {scene_id: ws_id for ws_id, scene_id in source_ids.items() if ws_id.startswith("ws_")}
    holders = set()
    for obj in scene.objects_of_type(target_type):
        parent = scene.furniture_parent(obj)
        if parent is not None and parent.id in workspace_of:
            holders.add(workspace_of[parent.id])
    return holders
