"""The hierarchical scene graph: local edges, the 0.5 m workspace merge, instance association (one node per
object: tall objects seen in parts, neighbours kept apart, on built clouds and real iTHOR episodes), export."""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict

import numpy as np
import pytest
from conftest import skip_or_fail

from hsgon_local.graph.local_graph import (
    LocalObject,
    LocalSceneGraph,
    LocalWorkspace,
    build_local_graph,
    detection_clouds,
    link_objects_to_workspaces,
)
from hsgon_local.graph.points import MAX_POINTS, PointCloud, bound_points, point_overlap, voxel_contact, voxel_keys
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types import Detection, Intrinsics, Observation, Pose, Segment


def surface(cx: float, cz: float, width: float = 0.4, depth: float | None = None, y: float = 0.9,
            step: float = 0.02) -> np.ndarray:
    """A flat horizontal patch of points centred on (cx, y, cz)."""
    depth = width if depth is None else depth
    xs = np.arange(-width / 2, width / 2 + 1e-9, step) + cx
    zs = np.arange(-depth / 2, depth / 2 + 1e-9, step) + cz
    gx, gz = np.meshgrid(xs, zs)
    return np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], axis=1)


def blob(cx: float, cy: float, cz: float, half: float = 0.05, step: float = 0.02) -> np.ndarray:
    """A small cube of points (an object)."""
    r = np.arange(-half, half + 1e-9, step)
    g = np.stack(np.meshgrid(r, r, r), axis=-1).reshape(-1, 3)
    return g + np.array([cx, cy, cz])


def ws(name: str, points: np.ndarray, box=(0, 0, 100, 100)) -> LocalWorkspace:
    return LocalWorkspace(name, box, points)


def obj(name: str, points: np.ndarray, workspace: str | None = None, box=(10, 10, 20, 20),
        embedding: np.ndarray | None = None) -> LocalObject:
    return LocalObject(name, box, points, workspace, embedding)


def local(objects, workspaces) -> LocalSceneGraph:
    return LocalSceneGraph(list(objects), list(workspaces), link_objects_to_workspaces(objects, workspaces))


# ---------------------------------------------------------------- point overlap


def test_point_overlap_hand_cases():
    a = surface(0.0, 0.0, width=0.4)
    assert point_overlap(a, a) == pytest.approx(1.0)
    assert point_overlap(a, surface(2.0, 0.0)) == 0.0
    assert point_overlap(a, np.empty((0, 3))) == 0.0
    # a cloud that is a subset of another: the smaller one's voxels are all shared
    assert point_overlap(a, a[: len(a) // 2]) == pytest.approx(1.0)


def test_bound_points_is_deterministic_and_bounded():
    points = np.arange(3 * 5000, dtype=float).reshape(5000, 3)
    bounded = bound_points(points)
    assert len(bounded) == MAX_POINTS
    np.testing.assert_array_equal(bounded, bound_points(points))
    np.testing.assert_array_equal(bounded[0], points[0])
    np.testing.assert_array_equal(bounded[-1], points[-1])
    small = points[:10]
    assert bound_points(small) is small


# ---------------------------------------------------------------- local graph edges


def test_object_links_to_same_name_workspace_with_largest_box_overlap():
    cup = obj("cup", blob(0, 0.95, 0), "countertop", box=(10, 10, 20, 20))
    workspaces = [
        ws("dining table", surface(0, 0), box=(0, 0, 40, 40)),  # full overlap, but the wrong name
        ws("countertop", surface(0, 0), box=(15, 15, 60, 60)),  # 5 x 5 = 25 px
        ws("countertop", surface(0, 0), box=(12, 0, 40, 40)),  # 8 x 10 = 80 px
        ws("countertop", surface(0, 0), box=(50, 50, 90, 90)),  # none
    ]
    assert link_objects_to_workspaces([cup], workspaces) == {0: 2}


def test_object_never_links_to_a_different_name():
    cup = obj("cup", blob(0, 0.95, 0), "countertop")
    assert link_objects_to_workspaces([cup], [ws("dining table", surface(0, 0))]) == {}
    unnamed = obj("cup", blob(0, 0.95, 0), None)
    assert link_objects_to_workspaces([unnamed], [ws("countertop", surface(0, 0))]) == {}


def test_nearest_same_name_fallback_within_one_metre():
    # no box overlaps: the nearest same-name workspace within 1 m (centre to centre) is taken
    cup = obj("cup", blob(0.0, 0.9, 0.0), "countertop", box=(0, 0, 5, 5))
    far = ws("countertop", surface(0.9, 0.0), box=(50, 50, 60, 60))  # 0.9 m
    near = ws("countertop", surface(0.5, 0.0), box=(70, 70, 80, 80))  # 0.5 m
    other = ws("sink", surface(0.1, 0.0), box=(80, 80, 90, 90))
    assert link_objects_to_workspaces([cup], [far, near, other]) == {0: 1}
    too_far = ws("countertop", surface(1.1, 0.0), box=(50, 50, 60, 60))
    assert link_objects_to_workspaces([cup], [too_far]) == {}


def test_build_local_graph_from_a_synthetic_frame():
    intr = Intrinsics(64, 64, 90.0)
    depth = np.full((64, 64), 1.0, dtype=np.float32)
    depth[:, 56:] = 0.0  # a stripe with no depth reading
    observation = Observation(np.zeros((64, 64, 3), np.uint8), depth, Pose(0, 0.9, 0, 0, 30), intr)
    cup_mask = np.zeros((64, 64), dtype=bool)
    cup_mask[30:34, 30:34] = True
    detections = [
        Detection("bowl", (58, 10, 62, 14)),  # lies entirely in the no-depth stripe: dropped
        Detection("cup", (30, 30, 34, 34), mask=cup_mask),
        Detection("apple", (5, 5, 9, 9)),  # no mask: its box is used
    ]
    counter_mask = np.zeros((64, 64), dtype=bool)
    counter_mask[20:40, 0:60] = True
    table_mask = np.zeros((64, 64), dtype=bool)
    table_mask[0:12, 0:12] = True
    segments = [Segment("countertop", (0, 20, 60, 40), counter_mask), Segment("dining table", (0, 0, 12, 12), table_mask)]
    names = {0: "countertop", 1: "countertop", 2: "dining table"}
    graph = build_local_graph(observation, detections, names, segments)
    assert [o.name for o in graph.objects] == ["cup", "apple"]
    assert [o.workspace_name for o in graph.objects] == ["countertop", "dining table"]
    assert len(graph.objects[0].points) == 16
    assert len(graph.objects[1].points) == 16
    assert [w.name for w in graph.workspaces] == ["countertop", "dining table"]
    assert len(graph.workspaces[0].points) == 20 * 56  # the no-depth columns are not perceived
    assert graph.edges == {0: 0, 1: 1}


def test_build_local_graph_max_depth_drops_far_nodes_and_bounds_points():
    intr = Intrinsics(64, 64, 90.0)
    depth = np.full((64, 64), 3.0, dtype=np.float32)
    depth[:, :32] = 1.0
    observation = Observation(np.zeros((64, 64, 3), np.uint8), depth, Pose(0, 0.9, 0), intr)
    far = Detection("cup", (40, 40, 50, 50))
    big = Detection("bed", (0, 0, 32, 64))  # 2048 pixels
    graph = build_local_graph(observation, [far, big], {}, [], max_depth=1.2)
    assert [o.name for o in graph.objects] == ["bed"]
    assert len(graph.objects[0].points) == MAX_POINTS


# ---------------------------------------------------------------- workspace merge (0.5 m)


def test_workspace_04m_away_merges_and_its_objects_join_it():
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0, 0.95, 0), "countertop")], [ws("countertop", surface(0.0, 0.0))]))
    report = graph.merge(
        local([obj("bread", blob(0.4, 0.95, 0), "countertop")], [ws("countertop", surface(0.4, 0.0))])
    )
    assert report.merged_workspaces == ["ws_0"] and report.new_workspaces == []
    assert list(graph.workspaces) == ["ws_0"]
    assert graph.workspaces["ws_0"].views == 2
    assert [o.name for o in graph.objects_in("ws_0")] == ["cup", "bread"]
    assert graph.objects["obj_1"].workspace_id == "ws_0"


def test_workspace_06m_away_without_shared_surface_is_new():
    graph = HierarchicalSceneGraph()
    graph.merge(local([], [ws("countertop", surface(0.0, 0.0))]))
    report = graph.merge(
        local([obj("bread", blob(0.6, 0.95, 0), "countertop")], [ws("countertop", surface(0.6, 0.0))])
    )
    assert report.new_workspaces == ["ws_1"]
    assert list(graph.workspaces) == ["ws_0", "ws_1"]
    assert graph.objects["obj_0"].workspace_id == "ws_1"
    assert graph.objects_in("ws_0") == []


def test_long_counter_sharing_surface_merges_beyond_05m_but_only_same_name():
    long_a = surface(1.0, 0.0, width=2.0, depth=0.5)
    long_b = surface(1.6, 0.0, width=2.0, depth=0.5)  # centres 0.6 m apart, 70 % shared surface
    graph = HierarchicalSceneGraph()
    graph.merge(local([], [ws("countertop", long_a)]))
    assert graph.merge(local([], [ws("countertop", long_b)])).merged_workspaces == ["ws_0"]
    other = HierarchicalSceneGraph()
    other.merge(local([], [ws("countertop", long_a)]))
    assert other.merge(local([], [ws("dining table", long_b)])).new_workspaces == ["ws_1"]


def test_workspace_merge_picks_the_nearest_global_workspace():
    graph = HierarchicalSceneGraph()
    graph.merge(local([], [ws("countertop", surface(0.0, 0.0)), ws("countertop", surface(0.0, 0.7))]))
    assert list(graph.workspaces) == ["ws_0", "ws_1"]
    report = graph.merge(local([], [ws("countertop", surface(0.0, 0.45))]))  # 0.45 from ws_0, 0.25 from ws_1
    assert report.merged_workspaces == ["ws_1"]


def test_object_moves_when_seen_on_another_workspace():
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0, 0.95, 0), "countertop")], [ws("countertop", surface(0.3, 0.0))]))
    graph.merge(local([obj("cup", blob(0, 0.95, 0), "dining table")], [ws("dining table", surface(-0.4, 0.0))]))
    assert list(graph.objects) == ["obj_0"]
    assert graph.objects["obj_0"].workspace_id == "ws_1"
    assert graph.workspaces["ws_0"].object_ids == [] and graph.workspaces["ws_1"].object_ids == ["obj_0"]


# ---------------------------------------------------------------- instance association


def test_same_object_seen_twice_is_one_instance():
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0.0, 0.95, 0.0))], []))
    report = graph.merge(local([obj("cup", blob(0.03, 0.95, 0.0))], []))  # overlapping points
    assert report.matched_objects == ["obj_0"] and report.new_objects == []
    assert list(graph.objects) == ["obj_0"]
    assert graph.objects["obj_0"].views == 2


def test_same_name_one_metre_apart_are_two_instances():
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0.0, 0.95, 0.0))], []))
    graph.merge(local([obj("cup", blob(1.0, 0.95, 0.0))], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]
    assert [o.views for o in graph.objects.values()] == [1, 1]


def test_different_names_never_merge():
    graph = HierarchicalSceneGraph()
    points = blob(0.0, 0.95, 0.0)
    graph.merge(local([obj("cup", points)], []))
    graph.merge(local([obj("bowl", points.copy())], []))
    assert [(o.id, o.name) for o in graph.objects.values()] == [("obj_0", "cup"), ("obj_1", "bowl")]


def test_embeddings_below_threshold_prevent_a_merge():
    e1 = np.array([1.0, 0.0])
    e_far = np.array([0.6, 0.8])  # cosine 0.6 < 0.75
    e_near = np.array([0.8, 0.6])  # cosine 0.8 >= 0.75
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0, 0.95, 0), embedding=e1)], []))
    graph.merge(local([obj("cup", blob(0, 0.95, 0), embedding=e_far)], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]

    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0, 0.95, 0), embedding=e1)], []))
    graph.merge(local([obj("cup", blob(0, 0.95, 0), embedding=e_near)], []))
    assert list(graph.objects) == ["obj_0"]
    np.testing.assert_allclose(graph.objects["obj_0"].embedding, (e1 + e_near) / 2)


def test_points_per_node_stay_bounded_over_many_views():
    graph = HierarchicalSceneGraph()
    rng = np.random.default_rng(0)
    for _ in range(10):
        counter = surface(0.0, 0.0, width=1.0) + rng.normal(0, 0.005, size=(2601, 3))
        cup = blob(0.0, 0.95, 0.0, half=0.1, step=0.01) + rng.normal(0, 0.002, size=(9261, 3))
        graph.merge(local([obj("cup", bound_points(cup), "countertop")], [ws("countertop", bound_points(counter))]))
    assert list(graph.workspaces) == ["ws_0"] and list(graph.objects) == ["obj_0"]
    assert graph.workspaces["ws_0"].views == 10 and graph.objects["obj_0"].views == 10
    assert len(graph.workspaces["ws_0"].points) <= MAX_POINTS
    assert len(graph.objects["obj_0"].points) <= MAX_POINTS


# ---------------------------------------------------------------- export


def test_paper_dict_format_exactly():
    graph = HierarchicalSceneGraph()
    graph.merge(
        local(
            [obj("apple", blob(3, 0.9, 3)), obj("bread", blob(0, 0.95, 0), "countertop")],
            [ws("countertop", surface(0, 0))],
        )
    )
    assert graph.to_paper_dict() == {"countertop(ws_0)": ["bread(obj_1)"]}
    assert json.dumps(graph.to_paper_dict()) == '{"countertop(ws_0)": ["bread(obj_1)"]}'
    assert graph.workspace_key("ws_0") == "countertop(ws_0)"


def test_paper_dict_lists_empty_workspaces_and_keeps_creation_order():
    graph = HierarchicalSceneGraph()
    graph.merge(
        local(
            [obj("cup", blob(0, 0.95, 0), "countertop"), obj("fork", blob(0.1, 0.95, 0.1), "countertop")],
            [ws("countertop", surface(0, 0)), ws("dining table", surface(3, 0))],
        )
    )
    assert graph.to_paper_dict() == {"countertop(ws_0)": ["cup(obj_0)", "fork(obj_1)"], "dining table(ws_1)": []}


def test_to_json_structure():
    graph = HierarchicalSceneGraph(room="kitchen")
    counter = surface(0.5, -1.0)
    cup = blob(0.5, 0.95, -1.0)
    graph.merge(local([obj("cup", cup, "countertop")], [ws("countertop", counter)]))
    record = graph.to_json()
    assert record["room"] == "kitchen"
    (workspace,) = record["workspaces"]
    assert workspace == {
        "id": "ws_0", "name": "countertop", "position": [round(v, 4) for v in counter.mean(axis=0)],
        "points": len(counter), "views": 1, "objects": ["obj_0"],
    }
    (cup_record,) = record["objects"]
    assert cup_record == {
        "id": "obj_0", "name": "cup", "position": [round(v, 4) for v in cup.mean(axis=0)],
        "points": len(cup), "views": 1, "workspace": "ws_0",
    }
    assert json.loads(graph.dumps()) == record


def test_real_frames_give_graph_ids_never_derived_from_simulator_ids(ithor_scenes):
    """A 360 degree scan of FloorPlan1 with oracle perception: ids are ws_k/obj_k, no simulator id anywhere."""
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.envs.offline import OfflineEnvironment

    scene = ithor_scenes["FloorPlan1"]
    env = OfflineEnvironment(ithor_scenes)
    start = scene.agent_start
    observation = env.reset("FloorPlan1", Pose(start.x, start.y, start.z, start.yaw, 30.0))
    detector, lvlm, segmenter = OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()
    graph = HierarchicalSceneGraph()
    for _ in range(12):
        detections = detector.detect(observation)
        names = lvlm.infer(observation, detections)
        segments = segmenter.segment(observation, sorted(set(names.values())))
        graph.merge(build_local_graph(observation, detections, names, segments))
        observation = env.rotate(30.0)
    assert graph.workspaces and graph.objects
    assert list(graph.workspaces) == [f"ws_{k}" for k in range(len(graph.workspaces))]
    assert list(graph.objects) == [f"obj_{k}" for k in range(len(graph.objects))]
    text = graph.dumps() + json.dumps(graph.to_paper_dict())
    for scene_object in scene.objects:
        assert scene_object.id not in text
    assert "|" not in text  # AI2-THOR ids look like "Type|x|y|z"
    for key, values in graph.to_paper_dict().items():
        assert re.fullmatch(r"[a-z ]+\(ws_\d+\)", key)
        assert all(re.fullmatch(r"[a-z ]+\(obj_\d+\)", v) for v in values)
    for node in [*graph.workspaces.values(), *graph.objects.values()]:
        assert len(node.points) <= MAX_POINTS
    # edges both ways agree, and an object sits in at most one workspace
    listed = [o for w in graph.workspaces.values() for o in w.object_ids]
    assert len(listed) == len(set(listed))
    for w in graph.workspaces.values():
        assert all(graph.objects[o].workspace_id == w.id for o in w.object_ids)
    for o in graph.objects.values():
        assert o.workspace_id is None or o.id in graph.workspaces[o.workspace_id].object_ids


# ---------------------------------------------------------------- one node per object (issue 12, item 4)


def face(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float], step: float = 0.02) -> np.ndarray:
    """Points on an axis-aligned rectangle (one of the three ranges is a single value): a face of a box."""
    axes = [np.arange(lo, hi + 1e-9, step) if hi > lo else np.array([lo]) for lo, hi in (x, y, z)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def test_full_resolution_occupancy_survives_the_point_bound():
    # a 1 m x 1.8 m fridge door at 2 cm spacing is 4,600 points; the bound keeps 1,500, the voxels keep all
    door = face((0.0, 1.0), (0.0, 1.8), (0.0, 0.0))
    cloud = PointCloud.of(door)
    assert len(door) > MAX_POINTS and len(cloud.points) == MAX_POINTS
    np.testing.assert_array_equal(cloud.voxels, voxel_keys(door))
    assert cloud.extent[1][1] == pytest.approx(1.8 + 0.05)


def test_voxel_contact_counts_neighbouring_cells_only():
    a = voxel_keys(np.array([[0.01, 0.01, 0.01], [0.06, 0.01, 0.01]]))  # cells (0,0,0), (1,0,0)
    touching = voxel_keys(np.array([[0.11, 0.06, 0.01]]))  # (2,1,0): a corner neighbour of (1,0,0)
    apart = voxel_keys(np.array([[0.16, 0.01, 0.01]]))  # (3,0,0): one empty cell between
    assert voxel_contact(a, touching) == 1
    assert voxel_contact(a, apart) == 0
    assert voxel_contact(a, np.empty(0, dtype=np.int64)) == 0


def test_tall_object_seen_at_two_heights_merges():
    # the door of a 1.9 m fridge: near, the camera sees its lower part; far, over a counter, its upper part
    lower = face((0.0, 0.8), (0.0, 0.8), (0.0, 0.0))
    upper = face((0.0, 0.8), (1.1, 1.9), (0.0, 0.0))
    assert point_overlap(lower, upper) == 0.0 and math.dist(lower.mean(axis=0), upper.mean(axis=0)) > 1.0
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("refrigerator", lower)], []))
    report = graph.merge(local([obj("refrigerator", upper)], []))
    assert report.matched_objects == ["obj_0"] and list(graph.objects) == ["obj_0"]
    assert graph.objects["obj_0"].views == 2


def test_two_faces_of_one_tall_object_merge():
    # the front (z = 0.57) and the side (x = -1.65) of the FloorPlan1 fridge, at different heights
    side = face((-1.65, -1.65), (0.0, 1.8), (0.57, 1.58))
    front = face((-2.3, -1.65), (0.0, 0.85), (0.57, 0.57))
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("refrigerator", side)], []))
    assert graph.merge(local([obj("refrigerator", front)], [])).matched_objects == ["obj_0"]
    assert list(graph.objects) == ["obj_0"]


def test_a_sliver_inside_a_known_object_merges():
    # FloorPlan1's third fridge node: a 3 cm strip near the top of the door, in a gap the earlier views
    # left (they reached the top only at the door's far edge), touching nothing seen so far
    body = np.concatenate([face((0.0, 0.8), (0.0, 1.8), (0.0, 0.0)), face((0.6, 0.8), (1.8, 1.96), (0.0, 0.0))])
    sliver = face((0.2, 0.4), (1.92, 1.95), (0.0, 0.0))
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("refrigerator", body)], []))
    assert voxel_contact(graph.objects["obj_0"].voxels, voxel_keys(sliver)) == 0
    assert graph.merge(local([obj("refrigerator", sliver)], [])).matched_objects == ["obj_0"]
    assert list(graph.objects) == ["obj_0"]


def test_grown_node_fuses_with_the_node_an_earlier_partial_view_started():
    graph = HierarchicalSceneGraph()
    counter = ws("countertop", surface(0.4, -0.3, width=1.0))
    graph.merge(local([obj("refrigerator", face((0.0, 0.3), (0.0, 0.5), (0.0, 0.0)), "countertop")], [counter]))
    graph.merge(local([obj("refrigerator", face((0.5, 0.8), (1.4, 1.9), (0.0, 0.0)))], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]  # nothing yet says the two corners are one door
    # a view of most of the door covers the first corner and reaches into the second
    report = graph.merge(local([obj("refrigerator", face((0.0, 0.8), (0.0, 1.6), (0.0, 0.0)))], []))
    assert list(graph.objects) == ["obj_0"]
    assert report.fused_objects == {"obj_1": "obj_0"} and report.object_ids == ["obj_0"]
    node = graph.objects["obj_0"]
    assert node.views == 3 and node.workspace_id == "ws_0"
    assert graph.workspaces["ws_0"].object_ids == ["obj_0"]
    assert graph.to_paper_dict() == {"countertop(ws_0)": ["refrigerator(obj_0)"]}


def stool(cx: float, cz: float, width: float = 0.35, height: float = 0.65) -> list[np.ndarray]:
    """Two partial views of a box stool: its front face and its seat."""
    half = width / 2
    front = face((cx - half, cx + half), (0.0, height), (cz - half, cz - half))
    seat = face((cx - half, cx + half), (height, height), (cz - half, cz + half))
    return [front, seat]


def test_two_stools_side_by_side_stay_two():
    # centres 0.45 m apart: 10 cm of floor between two 35 cm stools
    graph = HierarchicalSceneGraph()
    for left, right in zip(stool(0.0, 0.0), stool(0.45, 0.0), strict=True):
        graph.merge(local([obj("chair", left), obj("chair", right)], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]
    assert [o.views for o in graph.objects.values()] == [2, 2]


def test_two_mugs_30cm_apart_stay_two():
    graph = HierarchicalSceneGraph()
    for shift in (0.0, 0.02, -0.02):  # three views, a little depth noise each
        mugs = [blob(x + shift, 0.95, 0.0, half=0.04) for x in (0.0, 0.3)]
        graph.merge(local([obj("cup", m) for m in mugs], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]
    assert [o.views for o in graph.objects.values()] == [3, 3]


def test_mug_on_the_shelf_above_a_mug_stays_two():
    # same footprint, 10 cm mugs, 25 cm of air between them: not the parts of one tall object
    low, high = blob(0.0, 0.95, 0.0, half=0.05), blob(0.0, 1.30, 0.0, half=0.05)
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", low)], []))
    graph.merge(local([obj("cup", high)], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]


def test_embeddings_that_disagree_keep_touching_parts_apart():
    lower = face((0.0, 0.8), (0.0, 0.9), (0.0, 0.0))
    upper = face((0.0, 0.8), (0.9, 1.8), (0.0, 0.0))
    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("refrigerator", lower, embedding=np.array([1.0, 0.0]))], []))
    graph.merge(local([obj("refrigerator", upper, embedding=np.array([0.0, 1.0]))], []))
    assert list(graph.objects) == ["obj_0", "obj_1"]


class _TrueInstances:
    """Which true instance each graph node was built from (the test reads the oracle's ground truth)."""

    def __init__(self) -> None:
        self.of_node: dict[str, set[str]] = defaultdict(set)

    def record(self, observation: Observation, detections: list[Detection], clouds: list, report) -> None:
        truth = observation.ground_truth
        kept = [d for d, c in zip(detections, clouds, strict=True) if c is not None]
        for detection, node_id in zip(kept, report.object_ids, strict=True):
            values = truth.instance_mask[detection.mask]
            values = values[values >= 0]
            self.of_node[node_id].add(truth.object_ids[int(np.bincount(values).argmax())])
        for drop, keep in report.fused_objects.items():
            self.of_node[keep] |= self.of_node.pop(drop, set())


def _scan(env, scene: str, pose: Pose, graph: HierarchicalSceneGraph, tally: _TrueInstances,
          max_depth: float | None) -> None:
    """A 360 degree scan (12 views) from ``pose``, merged into ``graph`` as the agent does."""
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    detector, lvlm, segmenter = OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()
    observation = env.reset(scene, pose)
    for _ in range(12):
        detections = detector.detect(observation)
        names = lvlm.infer(observation, detections)
        segments = segmenter.segment(observation, sorted(set(names.values())))
        clouds = detection_clouds(observation, detections, max_depth)
        report = graph.merge(build_local_graph(observation, detections, names, segments, max_depth, object_clouds=clouds))
        tally.record(observation, detections, clouds, report)
        observation = env.rotate(30.0)


def test_real_fridge_is_one_node_in_the_floorplan1_kettle_episode(ithor_scenes):
    """The issue's case: `hsgon episode --scene FloorPlan1 --target Kettle` made three refrigerator nodes."""
    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
    from hsgon_local.perception.pipeline import Perception
    from hsgon_local.ranking.rankers import SemanticRanker

    try:
        from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

        encoder = MiniLMTextEncoder()
    except Exception as exc:  # noqa: BLE001 - any missing runtime or model file: the semantic ranker can't run
        skip_or_fail(f"the MiniLM text encoder is not available ({exc})")
    agent = HSGONAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), SemanticRanker(encoder))
    run_episode(OfflineEnvironment(ithor_scenes), agent, EpisodeSpec("FloorPlan1", "Kettle"), SETTINGS["constrained"])
    fridges = [o for o in agent.graph.objects.values() if o.name == "refrigerator"]
    assert len(fridges) == 1
    assert fridges[0].views >= 10  # seen from many views, at many heights: the case that used to split
    (truth,) = [o for o in ithor_scenes["FloorPlan1"].objects if o.type == "Fridge"]
    x, _, z = fridges[0].position
    low, high = truth.aabb_min, truth.aabb_max
    assert low[0] - 0.1 <= x <= high[0] + 0.1 and low[2] - 0.1 <= z <= high[2] + 0.1


def test_real_neighbouring_chairs_stay_apart(ithor_scenes):
    """FloorPlan29: three chairs in a row at a table, 9 and 21 cm apart; scans from five points near them."""
    from hsgon_local.envs.offline import OfflineEnvironment

    env = OfflineEnvironment(ithor_scenes)
    scene = ithor_scenes["FloorPlan29"]
    chairs = {o.id for o in scene.objects if o.type == "Chair"}
    assert len(chairs) == 3
    graph, tally = HierarchicalSceneGraph(), _TrueInstances()
    start = scene.agent_start
    env.reset("FloorPlan29", Pose(start.x, start.y, start.z, 0.0, 30.0))  # the reachable grid comes with the scene
    for x, z in [(1.0, 0.2), (1.57, 0.2), (0.34, 0.2), (1.25, -0.5), (0.3, -0.5)]:
        px, pz = env.grid.nearest(x, z)
        _scan(env, "FloorPlan29", Pose(px, start.y, pz, 0.0, 30.0), graph, tally, 1.2)
    chair_nodes = [o.id for o in graph.objects.values() if o.name == "chair"]
    seen = set().union(*(tally.of_node[i] for i in chair_nodes))
    assert seen == chairs  # every chair was seen...
    assert all(len(tally.of_node[i]) == 1 for i in chair_nodes)  # ...and no node holds two of them


# ---------------------------------------------------------------- the spatial index (issue 15, item 3)


def test_bad_points_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="non-empty"):
        PointCloud.of(np.empty((0, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        PointCloud.of(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN or infinite"):
        PointCloud.of(np.array([[0.0, 0.9, 0.0], [np.nan, 0.9, 0.0]]))


def test_index_follows_nodes_put_in_by_hand_moved_and_removed():
    from hsgon_local.graph.nodes import ObjectNode

    graph = HierarchicalSceneGraph()
    graph.objects["mine"] = ObjectNode("mine", "cup", (0, 0, 1, 1), blob(5.0, 0.9, 5.0))
    assert graph.match_object(obj("cup", blob(5.02, 0.9, 5.0))) is graph.objects["mine"]
    graph.objects["mine"].points = blob(-3.0, 0.9, -3.0)  # a tool moves it: the index must follow
    assert graph.match_object(obj("cup", blob(5.02, 0.9, 5.0))) is None
    assert graph.match_object(obj("cup", blob(-3.02, 0.9, -3.0))) is graph.objects["mine"]
    graph.objects["mine"] = ObjectNode("mine", "cup", (0, 0, 1, 1), blob(1.0, 0.9, 1.0))  # replaced under its key
    assert graph.match_object(obj("cup", blob(-3.02, 0.9, -3.0))) is None
    assert graph.match_object(obj("cup", blob(1.02, 0.9, 1.0))) is graph.objects["mine"]
    del graph.objects["mine"]
    assert graph.match_object(obj("cup", blob(1.02, 0.9, 1.0))) is None
    graph.objects.update({"a": ObjectNode("a", "cup", (0, 0, 1, 1), blob(2.0, 0.9, 2.0))})
    assert graph.match_object(obj("cup", blob(2.02, 0.9, 2.0))).id == "a"
    assert graph.objects.pop("a").id == "a" and graph.match_object(obj("cup", blob(2.02, 0.9, 2.0))) is None


def test_index_lists_candidates_in_creation_order_so_ties_go_to_the_older_node():
    for spatial_index in (True, False):
        graph = HierarchicalSceneGraph(spatial_index=spatial_index)
        graph.merge(local([obj("cup", blob(0.0, 0.95, 0.0)), obj("cup", blob(3.0, 0.95, 0.0))], []))
        graph.objects["obj_0"].points = blob(3.0, 0.95, 0.0)  # two identical nodes: the older must win
        assert graph.match_object(obj("cup", blob(3.0, 0.95, 0.0))).id == "obj_0"


def test_copies_and_pickles_keep_a_working_index():
    import copy
    import pickle

    graph = HierarchicalSceneGraph()
    graph.merge(local([obj("cup", blob(0, 0.95, 0), "countertop")], [ws("countertop", surface(0, 0))]))
    for twin in (copy.deepcopy(graph), pickle.loads(pickle.dumps(graph))):
        report = twin.merge(local([obj("cup", blob(0.02, 0.95, 0), "countertop")], [ws("countertop", surface(0.1, 0))]))
        assert report.matched_objects == ["obj_0"] and report.merged_workspaces == ["ws_0"]
        assert twin.objects["obj_0"].views == 2 and graph.objects["obj_0"].views == 1  # the original is untouched


def test_index_and_full_scan_agree_on_a_dense_random_scene():
    rng = np.random.default_rng(7)
    graphs = [HierarchicalSceneGraph(spatial_index=True), HierarchicalSceneGraph(spatial_index=False)]
    for _ in range(40):  # views of 6 objects each, scattered over 6 x 6 m, labels drawn from three
        centres = rng.uniform(-3, 3, size=(6, 2))
        objects = [obj(str(rng.choice(["cup", "bowl", "chair"])), blob(x, 0.9 + rng.uniform(0, 0.6), z,
                                                                        half=float(rng.uniform(0.03, 0.1))))
                   for x, z in centres]
        workspaces = [ws("countertop", surface(*rng.uniform(-3, 3, size=2), width=float(rng.uniform(0.3, 2.0))))]
        reports = [g.merge(local(objects, workspaces)) for g in graphs]
        assert reports[0] == reports[1]
    assert graphs[0].dumps() == graphs[1].dumps()
    assert len(graphs[0].objects) > 100  # many nodes, some close: the search matters


class _TwinGraph(HierarchicalSceneGraph):
    """The agent's graph (with the index) that merges every frame into a full-scan twin too and checks both
    give the same report and the same graph."""

    def __init__(self) -> None:
        super().__init__(spatial_index=True)
        self.twin = HierarchicalSceneGraph(spatial_index=False)
        self.frames = 0

    def merge(self, local_graph: LocalSceneGraph, association=None):
        assert association is None  # oracle perception: no keyed LVLM, the merge associates
        report = super().merge(local_graph)
        assert self.twin.merge(local_graph) == report
        assert self.twin.to_paper_dict() == self.to_paper_dict() and self.twin.dumps() == self.dumps()
        self.frames += 1
        return report

    def set_rooms(self, rooms) -> None:  # the agent's room layer, mirrored so the two dumps stay comparable
        super().set_rooms(rooms)
        self.twin.set_rooms(rooms)


def test_index_gives_identical_merges_on_real_episodes(ithor_scenes):
    """Every frame of 12 real iTHOR episodes (6 scenes, both settings), merged with and without the index."""
    from pathlib import Path

    from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

    from hsgon_local.agent.hsgon_agent import HSGONAgent
    from hsgon_local.envs.offline import OfflineEnvironment
    from hsgon_local.evaluation.episodes import load_episodes
    from hsgon_local.evaluation.runner import SETTINGS, run_episode
    from hsgon_local.perception.pipeline import Perception
    from hsgon_local.ranking.rankers import NearestRanker

    class TwinAgent(HSGONAgent):
        def reset(self, *args, **kwargs) -> None:
            super().reset(*args, **kwargs)
            self.graph = _TwinGraph()

    episodes = load_episodes(Path(__file__).resolve().parents[2] / "benchmarks" / "episodes_ithor_v1.json")[::30]
    env = OfflineEnvironment(ithor_scenes)
    agent = TwinAgent(Perception(OracleDetector(), OracleWorkspaceLVLM(), OracleSegmenter()), NearestRanker())
    frames = 0
    for spec in episodes:
        for setting in ("constrained", "unconstrained"):
            run_episode(env, agent, spec, SETTINGS[setting])
            frames += agent.graph.frames
            assert agent.graph.objects and list(agent.graph.objects) == list(agent.graph.twin.objects)
    assert len({spec.scene for spec in episodes}) == 6 and frames >= 12 * 12


def _fusing_frames() -> list[LocalSceneGraph]:
    """Frames whose merges move objects between workspaces and fuse a grown node with an older one."""
    counter, table = ws("countertop", surface(0.4, -0.3, width=1.0)), ws("table", surface(3.0, 0.0, width=0.8))
    door_low, door_high = face((0.0, 0.3), (0.0, 0.5), (0.0, 0.0)), face((0.5, 0.8), (1.4, 1.9), (0.0, 0.0))
    door = face((0.0, 0.8), (0.0, 1.6), (0.0, 0.0))
    return [local([obj("refrigerator", door_low, "countertop"), obj("cup", blob(3.0, 0.95, 0.0), "table")],
                  [counter, table]),
            local([obj("refrigerator", door_high, "table")], [table]),
            local([obj("cup", blob(3.02, 0.95, 0.0), "countertop"), obj("refrigerator", door, "table"),
                   obj("refrigerator", door_high)], [table, counter])]


def test_associating_first_and_merging_after_is_the_one_step_merge():
    """The keyed LVLM's path (each object associated once, before the frame's workspaces are named, then filed under
    them) builds exactly the graph, and the report, of the one-step merge."""
    one_step, two_steps = HierarchicalSceneGraph(), HierarchicalSceneGraph()
    for frame in _fusing_frames():
        expected = one_step.merge(frame)
        association = two_steps.associate(frame.objects)
        assert association.report.object_ids == expected.object_ids  # the keys the LVLM is asked with
        assert two_steps.merge(frame, association) == expected
        assert two_steps.dumps() == one_step.dumps()
    assert one_step.to_paper_dict() == {"countertop(ws_0)": ["cup(obj_1)"], "table(ws_1)": ["refrigerator(obj_0)"]}
    assert expected.fused_objects == {"obj_2": "obj_0"}


def test_an_association_of_other_objects_is_refused():
    graph = HierarchicalSceneGraph()
    frame = _fusing_frames()[0]
    association = graph.associate(frame.objects[:1])
    with pytest.raises(ValueError, match="an association of 1 objects for a frame of 2"):
        graph.merge(frame, association)
