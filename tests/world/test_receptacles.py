"""Ground-truth receptacle graphs agree with Scene.furniture_parent, on the real iTHOR scenes."""

from __future__ import annotations

import pytest

from hsgon_local.types.vocabulary import STRUCTURAL_TYPES, natural_name
from hsgon_local.world.receptacles import receptacle_graph, target_holders, workspace_children


def test_every_object_sits_under_its_furniture_parent(ithor_scenes):
    for name in ("FloorPlan1", "FloorPlan301"):
        scene = ithor_scenes[name]
        ids: dict[str, str] = {}
        graph = receptacle_graph(scene, source_ids=ids)
        for obj_id, node in graph.objects.items():
            parent = scene.furniture_parent(scene.object(ids[obj_id]))
            assert parent is not None and ids[node.workspace_id] == parent.id
            assert graph.workspaces[node.workspace_id].name == natural_name(parent.type)
        placed = {ids[o] for o in graph.objects}
        for obj in scene.objects:  # nothing held by furniture is left out
            parent = scene.furniture_parent(obj)
            if obj.type not in STRUCTURAL_TYPES and parent is not None and parent.type != "Floor" and obj.id not in {
                ids[w] for w in graph.workspaces
            }:
                assert obj.id in placed, obj.id


def test_holders_first_then_empty_furniture_and_no_floor(ithor_scenes):
    scene = ithor_scenes["FloorPlan1"]
    graph = receptacle_graph(scene)
    sizes = [len(ws.object_ids) for ws in graph.workspaces.values()]
    first_empty = sizes.index(0)
    assert all(sizes[:first_empty]) and not any(sizes[first_empty:])
    names = {ws.name for ws in graph.workspaces.values()}
    assert "floor" not in names and {"countertop", "fridge", "microwave"} <= names
    assert "toaster" not in names  # an appliance on the counter is an object of the counter, not a workspace
    assert any(o.name == "toaster" for o in graph.objects.values())


def test_exclude_cap_and_target_holders(ithor_scenes):
    scene = ithor_scenes["FloorPlan1"]
    ids: dict[str, str] = {}
    graph = receptacle_graph(scene, max_workspaces=5, exclude_types=["Apple"], source_ids=ids)
    assert list(graph.workspaces) == [f"ws_{i}" for i in range(5)]
    assert all(o.name != "apple" for o in graph.objects.values())
    full_ids: dict[str, str] = {}
    receptacle_graph(scene, exclude_types=["Apple"], source_ids=full_ids)
    holders = target_holders(scene, full_ids, "Apple")
    apples = scene.objects_of_type("Apple")
    assert holders and {full_ids[h] for h in holders} == {scene.furniture_parent(a).id for a in apples} - {
        p.id for a in apples if (p := scene.furniture_parent(a)) is not None and p.type == "Floor"
    }
    assert list(workspace_children(scene, ["Apple"]))[:5] == [ids[f"ws_{i}"] for i in range(5)]


def test_bad_cap_is_refused(ithor_scenes):
    with pytest.raises(ValueError, match="max_workspaces"):
        receptacle_graph(ithor_scenes["FloorPlan1"], max_workspaces=0)
