"""The ``support`` workspace namer: built depth frames (an object on a table, one on the floor),
furniture tops, the rate against the oracle on rendered frames of the real iTHOR scenes, CenterNet's
boxes on the real AI2-THOR frames with depth rendered from their poses, bad frames."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import SHARED, skip_or_fail
from hsgon_local.adapters.depth.support import FrameError, SupportWorkspaceNamer, name_surface, world_points
from hsgon_local.adapters.onnx.detectors import CenterNetDetector
from hsgon_local.adapters.oracle.perception import OracleDetector
from PIL import Image

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.types import CAMERA_HEIGHT, Detection, Intrinsics, Observation, Pose
from hsgon_local.types.errors import UserError
from hsgon_local.types.geometry import backproject
from hsgon_local.types.interfaces import WorkspaceLVLM
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import Scene, parse_scene

GROW = 0.05  # metres around the parent's box: the instance test of benchmarks/support_namer.py


def box_object(object_id: str, centre: tuple[float, float, float], size: tuple[float, float, float], parents=()):
    return {
        "id": object_id,
        "type": object_id.split("|")[0],
        "position": list(centre),
        "aabb": {"center": list(centre), "size": list(size)},
        "parent_receptacles": list(parents),
        "pickupable": object_id.startswith(("Mug", "Apple")),
        "receptacle": not object_id.startswith(("Mug", "Apple")),
    }


def built_scene(with_table: bool = True) -> Scene:
    """A 6 m room: a 0.75 m table 1.6 m in front of the agent with a mug on it, an apple on the floor."""
    objects = [box_object("Floor|0", (0.0, -0.05, 0.0), (6.0, 0.1, 6.0))]
    if with_table:
        objects.append(box_object("DiningTable|1", (0.0, 0.375, 1.6), (1.2, 0.75, 0.8), ["Floor|0"]))
        objects.append(box_object("Mug|2", (0.1, 0.8, 1.5), (0.1, 0.1, 0.1), ["DiningTable|1"]))
    objects.append(box_object("Apple|3", (-0.7, 0.04, 1.2), (0.08, 0.08, 0.08), ["Floor|0"]))
    reachable = [[x * 0.25, z * 0.25] for x in range(-4, 5) for z in range(-4, 1)]
    return parse_scene(
        {
            "scene": "Built",
            "room_type": "Kitchen",
            "scene_bounds": {"min": [-3, -0.1, -3], "max": [3, 2.6, 3]},
            "agent_start": {"position": [0.0, 0.9, 0.0], "rotation_y": 0.0, "horizon": 30.0},
            "reachable_positions": reachable,
            "objects": objects,
        },
        "built",
        0,
    )


def observe(scene: Scene, pose: Pose | None = None, size: int = 224) -> tuple[Observation, dict[str, Detection]]:
    """The rendered frame and a box per visible object (no masks: what a COCO detector gives)."""
    pose = pose or scene.agent_start
    frame = Renderer(scene, Intrinsics(size, size, 90.0)).render(pose)
    labels = {"DiningTable": "dining table", "Mug": "cup", "Apple": "apple"}
    detections = {}
    for index, obj in enumerate(scene.objects):
        mask = frame.instance == index
        if obj.type in labels and mask.sum() >= 10:
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            box = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
            detections[obj.type] = Detection(labels[obj.type], box)
    return Observation(frame.rgb, frame.depth, pose, Intrinsics(size, size, 90.0)), detections


def test_is_a_workspace_lvlm() -> None:
    assert isinstance(SupportWorkspaceNamer(), WorkspaceLVLM)
    assert SupportWorkspaceNamer().name == "support"


def test_object_on_a_detected_table_rests_on_its_top() -> None:
    observation, found = observe(built_scene())
    assert {"dining table", "cup", "apple"} <= {d.label for d in found.values()}
    detections = [found["DiningTable"], found["Mug"], found["Apple"]]
    supports = SupportWorkspaceNamer().support_of(observation, detections)
    mug = supports[1]
    assert (mug.name, mug.kind, mug.furniture) == ("dining table", "furniture", 0)
    assert mug.height == pytest.approx(0.75, abs=0.03)
    assert -0.6 - GROW <= mug.centre[0] <= 0.6 + GROW and 1.2 - GROW <= mug.centre[2] <= 2.0 + GROW
    apple = supports[2]
    assert (apple.name, apple.kind) == ("floor", "surface")
    assert apple.height == pytest.approx(0.0, abs=0.03)
    assert supports[0].name == "floor"  # the table itself stands on the floor
    assert SupportWorkspaceNamer().infer(observation, detections) == {0: "floor", 1: "dining table", 2: "floor"}


def test_without_the_table_detection_a_surface_is_fitted_at_table_height() -> None:
    observation, found = observe(built_scene())
    supports = SupportWorkspaceNamer().support_of(observation, [found["Mug"]])
    assert supports[0].kind == "surface"
    assert supports[0].height == pytest.approx(0.75, abs=0.03)
    # 0.75 m with no room cue in the frame: a table; the fitted patch is the table top's visible part
    assert supports[0].name == "table"
    assert supports[0].extent[0] <= 1.2 + 2 * GROW


def test_object_on_the_floor_is_on_the_floor() -> None:
    observation, found = observe(built_scene(with_table=False))
    assert SupportWorkspaceNamer().infer(observation, [found["Apple"]]) == {0: "floor"}


def test_surface_names_follow_the_documented_rule() -> None:
    assert name_surface(0.05, (3.0, 2.0), [], "unknown") == "floor"
    assert name_surface(0.92, (2.5, 0.6), [], "unknown") == "countertop"
    assert name_surface(0.92, (0.8, 0.5), ["toaster"], "kitchen") == "countertop"
    assert name_surface(0.75, (1.0, 0.8), [], "kitchen") == "dining table"
    assert name_surface(0.75, (0.9, 0.5), ["laptop"], "bedroom") == "desk"
    assert name_surface(0.65, (0.5, 0.4), ["clock"], "bedroom") == "side table"
    assert name_surface(0.95, (0.9, 0.5), [], "bedroom") == "dresser"
    assert name_surface(1.5, (0.8, 0.2), [], "kitchen") == "shelf"


def test_no_depth_under_an_object_gives_no_answer() -> None:
    observation, found = observe(built_scene())
    blind = replace(observation, depth=np.zeros_like(observation.depth))
    assert SupportWorkspaceNamer().infer(blind, list(found.values())) == {}


def test_a_depth_map_of_another_size_is_refused() -> None:
    observation, found = observe(built_scene())
    with pytest.raises(FrameError, match="depth"):
        SupportWorkspaceNamer().infer(replace(observation, depth=observation.depth[:100]), list(found.values()))


def test_same_frame_same_answer() -> None:
    observation, found = observe(built_scene())
    namer = SupportWorkspaceNamer()
    assert namer.support_of(observation, list(found.values())) == namer.support_of(observation, list(found.values()))


def test_same_support_instance_as_the_oracle_on_the_real_scenes(ithor_scenes) -> None:
    """Boxes only (masks dropped), 4 views of the start scan of every real scene: >= 70 % same instance."""
    env, detector, namer = OfflineEnvironment(ithor_scenes), OracleDetector(), SupportWorkspaceNamer()
    judged = same_instance = 0
    for name in ithor_scenes:
        scene = ithor_scenes[name]
        start = scene.agent_start
        for yaw in (0.0, 90.0, 180.0, 270.0):
            observation = env.reset(name, Pose(start.x, start.y, start.z, (start.yaw + yaw) % 360.0, 30.0))
            truth, detections = observation.ground_truth, detector.detect(observation)
            supports = namer.support_of(observation, [replace(d, mask=None) for d in detections])
            for i, detection in enumerate(detections):
                owner = int(np.bincount(truth.instance_mask[detection.mask]).argmax())
                parent = scene.furniture_parent(scene.object(truth.object_ids[owner]))
                if parent is None:
                    continue
                judged += 1
                if i in supports:
                    centre = np.asarray(supports[i].centre)
                    same_instance += bool(
                        np.all(centre >= parent.aabb_min - GROW) and np.all(centre <= parent.aabb_max + GROW)
                    )
    assert judged > 500
    assert same_instance / judged >= 0.70, f"same-instance rate {same_instance / judged:.3f} over {judged} detections"


def test_world_points_are_geometry_backproject_kept_image_shaped() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 5.0, (50, 60)).astype(np.float32)
    depth[3:7, 4:9] = 0.0
    depth[10, 10] = np.nan
    pose, intrinsics = Pose(1.0, 0.9, 2.0, 37.0, 25.0), Intrinsics(60, 50, 80.0)
    observation = Observation(np.zeros((50, 60, 3), np.uint8), depth, pose, intrinsics)
    points, valid = world_points(observation)
    assert valid.sum() == 50 * 60 - 21
    assert np.abs(points[valid] - backproject(depth, observation.pose, observation.intrinsics)).max() < 1e-9
    assert np.isnan(points[~valid]).all()


def test_cut_off_furniture_is_assumed_to_stand_on_the_floor() -> None:
    observation, found = observe(built_scene())
    x1, y1, x2, _ = found["DiningTable"].box
    cut = Detection("dining table", (x1, y1, x2, observation.depth.shape[0]))
    support = SupportWorkspaceNamer().support_of(observation, [cut])[0]
    assert (support.name, support.kind) == ("floor", "assumed")


def test_real_frames_with_centernet_boxes_and_rendered_depth(ithor_scenes) -> None:
    """Real pixels end to end: CenterNet on the real frames, depth rendered from each frame's pose."""
    try:
        detector = CenterNetDetector(threads=1)
    except UserError as exc:  # onnxruntime or the shared weights absent
        skip_or_fail(f"CenterNet is not available: {exc}")
    index = json.loads((SHARED / "ithor" / "frames" / "frames_index.json").read_text())
    names: dict[str, dict[str, set[str]]] = {}
    for entry in index:
        camera = entry["camera_position"]
        yaw, horizon = entry["camera_yaw_deg"], entry["camera_pitch_horizon_deg"]
        pose = Pose(camera["x"], camera["y"] - CAMERA_HEIGHT, camera["z"], yaw, horizon)
        intrinsics = Intrinsics(entry["width"], entry["height"], entry["vertical_fov_deg"])
        rgb = np.asarray(Image.open(SHARED / "ithor" / "frames" / entry["file"]).convert("RGB"))
        depth = Renderer(ithor_scenes[entry["scene"]], intrinsics).render(pose).depth
        observation = Observation(rgb, depth, pose, intrinsics)
        detections = detector.detect(observation)
        answers = SupportWorkspaceNamer().infer(observation, detections)
        names[entry["scene"]] = {}
        for i, detection in enumerate(detections):
            names[entry["scene"]].setdefault(detection.label, set()).add(answers.get(i, "-"))
    # the fridge and the bed stand on the floor (the fridge's box is cut off by the frame's bottom)
    assert names["FloorPlan1"]["refrigerator"] == {"floor"}
    assert names["FloorPlan301"]["bed"] == {"floor"}
    # every bowl and mug of FloorPlan2 is on its counter, and so are the ones CenterNet sees
    kitchen = ithor_scenes["FloorPlan2"]
    assert {kitchen.furniture_parent(o).type for t in ("Bowl", "Mug") for o in kitchen.objects_of_type(t)} == {"CounterTop"}
    assert names["FloorPlan2"]["bowl"] == names["FloorPlan2"]["cup"] == {"countertop"}


# --------------------------------------------------------------------------------------------- fitted surfaces


def table_instance(scene: Scene) -> np.ndarray:
    frame = Renderer(scene, Intrinsics(224, 224, 90.0)).render(scene.agent_start)
    return frame.instance == next(i for i, o in enumerate(scene.objects) if o.type == "DiningTable")


def test_the_fitted_surface_of_the_last_frame_is_the_table_top() -> None:
    scene = built_scene()
    observation, found = observe(scene)
    namer = SupportWorkspaceNamer()
    assert namer.surfaces_of_last_frame() == []  # nothing measured yet
    assert namer.infer(observation, [found["Mug"]]) == {0: "table"}
    (surface,) = namer.surfaces_of_last_frame()
    assert (surface.name, surface.detections, surface.score) == ("table", (0,), 1.0)
    assert surface.height == pytest.approx(0.75, abs=0.03)
    heights = backproject(observation.depth, observation.pose, observation.intrinsics, surface.mask)[:, 1]
    assert np.abs(heights - surface.height).max() <= SupportWorkspaceNamer.PLANE_TOLERANCE + 1e-6
    table = table_instance(scene)
    table_heights = np.full(table.shape, np.nan)
    table_heights[table] = backproject(observation.depth, observation.pose, observation.intrinsics, table)[:, 1]
    top_face = table & (np.abs(np.nan_to_num(table_heights, nan=-9.0) - 0.75) <= 0.01)
    assert (surface.mask & table).sum() >= 0.99 * surface.mask.sum()  # the table, not the floor, mug or wall
    assert (surface.mask & top_face).sum() >= 0.85 * top_face.sum()


def test_objects_on_one_surface_share_one_fitted_surface() -> None:
    observation, found = observe(built_scene())
    mug = found["Mug"]
    twin = Detection("cup", mug.box, 0.4)  # a second cup (no room cue) in the same place
    namer = SupportWorkspaceNamer()
    namer.infer(observation, [replace(mug, score=0.6), twin])
    (surface,) = namer.surfaces_of_last_frame()
    assert (surface.name, surface.detections, surface.score) == ("table", (0, 1), 0.6)


def test_an_object_on_detected_furniture_fits_no_surface() -> None:
    observation, found = observe(built_scene())
    namer = SupportWorkspaceNamer()
    assert namer.infer(observation, [found["Mug"], found["DiningTable"]]) == {0: "dining table", 1: "floor"}
    # the mug's workspace is the table detection's box (the segmenter cuts it); the table's own, a fitted floor
    surfaces = namer.surfaces_of_last_frame()
    assert [(s.name, s.detections) for s in surfaces] == [("floor", (1,))]
    floor_heights = backproject(observation.depth, observation.pose, observation.intrinsics, surfaces[0].mask)[:, 1]
    assert np.abs(floor_heights).max() <= 0.03


def test_surfaces_in_measures_a_frame_once() -> None:
    observation, found = observe(built_scene())

    class Counting(SupportWorkspaceNamer):
        calls = 0

        def support_of(self, observation, detections):
            Counting.calls += 1
            return super().support_of(observation, detections)

    namer = Counting()
    detections = [found["Mug"]]
    namer.infer(observation, detections)
    first = namer.surfaces_in(observation, detections)
    assert Counting.calls == 1  # the frame the namer just measured
    # another frame object (even with the same pixels) or other detections: measured again, same answer
    again = namer.surfaces_in(replace(observation), [replace(found["Mug"])])
    assert Counting.calls == 2
    assert [(s.name, s.height) for s in again] == [(s.name, s.height) for s in first]
    assert all((a.mask == b.mask).all() for a, b in zip(again, first, strict=True))
