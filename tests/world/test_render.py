"""The box-world renderer on the real iTHOR scenes: geometry, visibility rules, formats, speed-neutral checks."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hsgon_local.types import CAMERA_HEIGHT, Intrinsics, Pose
from hsgon_local.types.geometry import backproject, camera_rotation, project_points
from hsgon_local.world import scene_prep
from hsgon_local.world.render import DEFAULT_INTRINSICS, Frame, Renderer, hidden_objects, is_closed_container, type_colour
from hsgon_local.world.scenes import Scene, SceneObject, load_scenes

YAWS = range(0, 360, 30)


def first(scene, object_type: str) -> int:
    return next(i for i, obj in enumerate(scene.objects) if obj.type == object_type)


def facing_pose(scene, index: int, min_distance: float = 0.75) -> Pose:
    """From the nearest reachable point at least ``min_distance`` away, looking straight at the object's centre."""
    centre = np.asarray(scene.objects[index].aabb_center)
    points = scene.reachable
    distance = np.hypot(points[:, 0] - centre[0], points[:, 1] - centre[2])
    distance[distance < min_distance] = np.inf
    x, z = points[int(np.argmin(distance))]
    y = scene.agent_start.y
    flat = math.hypot(centre[0] - x, centre[2] - z)
    yaw = math.degrees(math.atan2(centre[0] - x, centre[2] - z)) % 360.0
    horizon = math.degrees(math.atan2(y + CAMERA_HEIGHT - centre[1], flat))
    return Pose(float(x), y, float(z), yaw, horizon)


def reference_box(obj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The object's box from the data alone: AABB, or for an oriented box the frame of its corner 0 edges."""
    if obj.oobb is None:
        return np.asarray(obj.aabb_center), np.eye(3), np.asarray(obj.aabb_size) / 2.0
    corners = np.asarray(obj.oobb)
    centre = corners.mean(axis=0)
    # the three shortest mutually orthogonal edges from corner 0 are the box edges
    vectors = sorted(corners[1:] - corners[0], key=np.linalg.norm)
    axes: list[np.ndarray] = []
    for v in vectors:
        unit = v / np.linalg.norm(v)
        if all(abs(unit @ a) < 0.05 for a in axes):
            axes.append(unit)
        if len(axes) == 3:
            break
    frame = np.stack(axes, axis=1)
    return centre, frame, np.abs((corners - centre) @ frame).max(axis=0)


def ray_box_depth(box, pose: Pose, intrinsics: Intrinsics, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Forward depth of the first hit of the rays through pixel centres (us, vs) with the box; inf for a miss."""
    centre, axes, half = box
    cam = np.stack(
        [
            (us + 0.5 - intrinsics.cx) / intrinsics.fx,
            -(vs + 0.5 - intrinsics.cy) / intrinsics.fy,
            np.ones(len(us)),
        ],
        axis=1,
    )
    world = cam @ camera_rotation(pose.yaw, pose.horizon).T
    local_dirs = world @ axes
    local_origin = (np.asarray(pose.camera_position) - centre) @ axes
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - local_origin) / local_dirs
        t2 = (half - local_origin) / local_dirs
    t_near = np.minimum(t1, t2).max(axis=1)
    t_far = np.maximum(t1, t2).min(axis=1)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def distance_to_box(points: np.ndarray, box) -> np.ndarray:
    centre, axes, half = box
    local = (points - centre) @ axes
    return np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=1)


@pytest.fixture(scope="module")
def renderers(ithor_scenes):
    cache: dict[tuple[str, Intrinsics], Renderer] = {}

    def get(name: str, intrinsics: Intrinsics = DEFAULT_INTRINSICS) -> Renderer:
        key = (name, intrinsics)
        if key not in cache:
            cache[key] = Renderer(ithor_scenes[name], intrinsics)
        return cache[key]

    return get


# ------------------------------------------------------------------ geometry

# (scene, object type): world-aligned and oriented boxes, kitchens and bedrooms, big and small
CENTRE_CASES = [
    ("FloorPlan1", "Fridge"),
    ("FloorPlan1", "Microwave"),
    ("FloorPlan1", "Apple"),
    ("FloorPlan1", "Book"),
    ("FloorPlan1", "Stool"),
    ("FloorPlan7", "Chair"),
    ("FloorPlan15", "Bread"),
    ("FloorPlan24", "Toaster"),
    ("FloorPlan301", "Laptop"),
    ("FloorPlan301", "AlarmClock"),
    ("FloorPlan318", "ArmChair"),
    ("FloorPlan318", "Painting"),
]


@pytest.mark.parametrize(("scene_name", "object_type"), CENTRE_CASES)
def test_depth_and_instance_at_the_projected_box_centre(ithor_scenes, renderers, scene_name, object_type):
    scene = ithor_scenes[scene_name]
    renderer = renderers(scene_name)
    index = first(scene, object_type)
    obj = scene.objects[index]
    assert index not in renderer.clipped and index not in renderer.carved  # drawn as its own box
    pose = facing_pose(scene, index)
    frame = renderer.render(pose)
    uv, _ = project_points(np.array([obj.aabb_center]), pose, renderer.intrinsics)
    u, v = int(uv[0, 0]), int(uv[0, 1])
    assert frame.instance[v, u] == index, f"{object_type}: pixel ({u}, {v}) shows {frame.instance[v, u]}"
    box = reference_box(obj)
    expected = ray_box_depth(box, pose, renderer.intrinsics, np.array([u]), np.array([v]))[0]
    assert abs(float(frame.depth[v, u]) - expected) < 0.02

    # the pixels the object owns lie on its box, at the analytic depth (a pixel or two on an
    # oriented box's outline may graze the reference box, whose edges aren't quite orthogonal)
    vs, us = np.nonzero(frame.instance == index)
    analytic = ray_box_depth(box, pose, renderer.intrinsics, us, vs)
    hit = np.isfinite(analytic)
    assert hit.mean() > 0.99
    error = np.abs(frame.depth[vs, us][hit] - analytic[hit])
    assert np.quantile(error, 0.99) < 0.01 and error.max() < 0.05


def test_the_cases_include_truly_oriented_boxes(ithor_scenes, renderers):
    tilted = 0
    for scene_name, object_type in CENTRE_CASES:
        index = first(ithor_scenes[scene_name], object_type)
        (box,) = renderers(scene_name).drawn_boxes(index)
        tilted += not np.allclose(box[1], np.eye(3))
    assert tilted >= 3


def test_oriented_boxes_are_rebuilt_from_their_corners(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan301"]
    renderer = renderers("FloorPlan301")
    checked = 0
    for index, obj in enumerate(scene.objects):
        boxes = renderer.drawn_boxes(index)
        if obj.oobb is None or len(boxes) != 1 or index in renderer.clipped or np.allclose(boxes[0][1], np.eye(3)):
            continue
        centre, axes, half = boxes[0]
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        rebuilt = centre + (signs * np.maximum(half, 0.005)) @ axes.T
        corners = np.asarray(obj.oobb)
        gap = np.linalg.norm(corners[:, None] - rebuilt[None], axis=2).min(axis=1).max()
        assert gap < 0.011, obj.id
        checked += 1
    assert checked >= 5


def test_back_projected_instance_pixels_lie_on_the_object(ithor_scenes, renderers):
    for scene_name, object_type, pose_of in [
        ("FloorPlan1", "Fridge", lambda scene, i: scene.agent_start),
        ("FloorPlan301", "Laptop", facing_pose),
        ("FloorPlan1", "Stool", facing_pose),
    ]:
        scene = ithor_scenes[scene_name]
        renderer = renderers(scene_name)
        index = first(scene, object_type)
        pose = pose_of(scene, index)
        frame = renderer.render(pose)
        mask = frame.instance == index
        assert mask.sum() > 50, object_type
        points = backproject(frame.depth, pose, renderer.intrinsics, mask=mask)
        assert len(points) == mask.sum()
        assert distance_to_box(points, reference_box(scene.objects[index])).max() < 0.02, object_type


def test_walls_floor_and_ceiling_sit_where_the_scene_says(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan301"]
    intrinsics = Intrinsics(65, 65)  # odd: the centre pixel's ray is the optical axis
    renderer = renderers("FloorPlan301", intrinsics)
    floor_top = float(scene.objects[first(scene, "Floor")].aabb_max[1])
    assert scene.bounds_min[1] < floor_top - 0.1  # the bounds reach well below the floor
    start = scene.agent_start
    camera_y = start.y + CAMERA_HEIGHT
    down = renderer.render(Pose(start.x, start.y, start.z, 0.0, 90.0))
    assert down.instance[32, 32] == -1
    assert down.depth[32, 32] == pytest.approx(camera_y - floor_top, abs=1e-3)
    up = renderer.render(Pose(start.x, start.y, start.z, 0.0, -90.0))
    assert up.instance[32, 32] == -1
    assert up.depth[32, 32] == pytest.approx(scene.bounds_max[1] - camera_y, abs=1e-3)
    # every shell pixel of a scan back-projects onto the shell box: floor, ceiling or a wall
    lo = np.array([scene.bounds_min[0], floor_top, scene.bounds_min[2]])
    hi = np.array(scene.bounds_max)
    for yaw in (0.0, 90.0, 180.0, 270.0):
        pose = Pose(start.x, start.y, start.z, yaw, 30.0)
        frame = renderer.render(pose)
        points = backproject(frame.depth, pose, intrinsics, mask=frame.instance == -1)
        assert len(points) > 100
        inside = np.all((points > lo - 1e-3) & (points < hi + 1e-3), axis=1)
        on_face = np.min(np.minimum(np.abs(points - lo), np.abs(points - hi)), axis=1) < 1e-3
        assert np.all(inside & on_face)


# ------------------------------------------------------------------ visibility rules


def test_the_egg_in_floorplan1s_closed_fridge_is_never_seen(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan1"]
    egg, fridge = first(scene, "Egg"), first(scene, "Fridge")
    assert is_closed_container(scene.objects[fridge])
    assert scene.object(scene.objects[egg].parent_receptacles[0]).type == "Fridge"
    intrinsics = Intrinsics(48, 48)
    renderer = renderers("FloorPlan1", intrinsics)
    assert egg in renderer.hidden and renderer.drawn_boxes(egg) == []
    egg_corners = np.asarray(scene.objects[egg].oobb)
    in_view = 0
    for x, z in scene.reachable:
        for horizon in (0.0, 30.0):
            for yaw in YAWS:
                pose = Pose(float(x), scene.agent_start.y, float(z), float(yaw), horizon)
                uv, depth = project_points(egg_corners, pose, intrinsics)
                inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 48) & (uv[:, 1] >= 0) & (uv[:, 1] < 48)
                if not inside.any():
                    continue  # the egg's box is out of this frame whatever is drawn
                in_view += 1
                frame = renderer.render(pose)
                assert not np.any(frame.instance == egg)
                # something nearer (the fridge's box, mostly) owns the egg's pixels
                u, v = uv[inside].astype(int).T
                assert np.all(frame.depth[v, u] < depth[inside])
    assert in_view > 200


def test_the_apple_on_floorplan1s_counter_is_seen_from_the_start(ithor_scenes, renderers):
    # FloorPlan1 starts facing the fridge (yaw 270); the apple on the island counter is behind
    # and to the right: it shows at yaws 90 to 180, at horizon 0 and 30
    scene = ithor_scenes["FloorPlan1"]
    renderer = renderers("FloorPlan1")
    apple = first(scene, "Apple")
    counter = scene.object(scene.objects[apple].parent_receptacles[0])
    assert counter.type == "CounterTop"
    start = scene.agent_start
    seen = {}
    for horizon in (0.0, 30.0):
        for yaw in YAWS:
            counts = renderer.visible_pixel_counts(Pose(start.x, start.y, start.z, float(yaw), horizon))
            seen[(yaw, horizon)] = counts.get(apple, 0)
    assert {yaw for (yaw, _), n in seen.items() if n >= 50} >= {90, 120, 150, 180}
    assert all(n == 0 for (yaw, _), n in seen.items() if 210 <= yaw <= 330 or yaw <= 30)
    # and the counter itself shows around it
    frame = renderer.render(Pose(start.x, start.y, start.z, 150.0, 30.0))
    assert np.any(frame.instance == scene.objects.index(counter))


def test_things_in_and_on_receptacles_are_visible_from_the_nearest_point(ithor_scenes, renderers):
    # every pickupable object that isn't shut away, seen from its nearest reachable point
    seen = total = 0
    for name in ("FloorPlan1", "FloorPlan6", "FloorPlan17", "FloorPlan301", "FloorPlan311", "FloorPlan320"):
        scene = ithor_scenes[name]
        renderer = renderers(name, Intrinsics(96, 96))
        for index, obj in enumerate(scene.objects):
            if obj.pickupable and index not in renderer.hidden:
                total += 1
                seen += renderer.visible_pixel_counts(facing_pose(scene, index, 0.5)).get(index, 0) > 0
    assert total > 100
    assert seen / total >= 0.95


def test_surfaces_open_up_and_vessels_keep_their_shape(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan1"]
    renderer = renderers("FloorPlan1", Intrinsics(8, 8))
    clipped = {scene.objects[i].type for i in renderer.clipped}
    assert {"Sink", "SinkBasin", "ShelvingUnit", "Shelf"} <= clipped
    assert not any(scene.objects[i].pickupable for i in renderer.clipped)
    for i, obj in enumerate(scene.objects):
        if obj.type == "Shelf":
            (box,) = renderer.drawn_boxes(i)
            assert 2 * box[2][1] <= 0.0201  # a board, not the compartment above it
    # what stands on the shelving unit's boards is above the unit's (clipped) box
    unit = first(scene, "ShelvingUnit")
    (box,) = renderer.drawn_boxes(unit)
    top = box[0][1] + box[2][1]
    for obj in scene.objects:
        if obj.parent_receptacles and scene.object(obj.parent_receptacles[0]).type == "Shelf":
            assert obj.aabb_min[1] >= top - 1e-6, obj.id


def test_the_sponge_in_floorplan1s_sink_shows_through_the_cabinet_below(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan1"]
    renderer = renderers("FloorPlan1")
    sponge = first(scene, "DishSponge")
    hosts = {scene.objects[i].type for i in renderer.xray[sponge]}
    assert "Cabinet" in hosts
    assert any(scene.objects[i].type == "CounterTop" for i in renderer.carved)  # the hole over the basin
    assert renderer.visible_pixel_counts(facing_pose(scene, sponge)).get(sponge, 0) > 20


def test_closed_container_rule_needs_the_container_to_hold_the_object(ithor_scenes):
    # FloorPlan19's fridge lists cabinets and a drawer as parents; it isn't inside them
    scene = ithor_scenes["FloorPlan19"]
    fridge = first(scene, "Fridge")
    parents = [scene.object(p) for p in scene.objects[fridge].parent_receptacles]
    assert any(is_closed_container(p) for p in parents)
    assert fridge not in Renderer(scene, Intrinsics(8, 8)).hidden


def test_hidden_objects_over_all_scenes(ithor_scenes):
    by_type: dict[str, int] = {}
    for scene in ithor_scenes.values():
        for i in hidden_objects(scene):
            obj = scene.objects[i]
            # a closed container up its parent chain holds it
            chain, seen, containers = list(obj.parent_receptacles), set(), []
            while chain:  # (FloorPlan310's wall cabinets are each other's parents)
                parent_id = chain.pop()
                if parent_id in seen:
                    continue
                seen.add(parent_id)
                parent = scene.object(parent_id)
                containers += [parent] if is_closed_container(parent) else []
                chain += list(parent.parent_receptacles)
            assert any(np.all(np.abs(np.asarray(obj.aabb_center) - c.aabb_center) <= np.asarray(c.aabb_size) / 2 + 0.02)
                       for c in containers), obj.id
            by_type[obj.type] = by_type.get(obj.type, 0) + 1
    assert by_type.get("Egg", 0) >= 10  # eggs start in the fridge in many kitchens
    assert sum(by_type.values()) > 80
    assert not {"Fridge", "Cabinet", "CounterTop", "Drawer"} & set(by_type)


def test_floor_objects_are_not_drawn(ithor_scenes, renderers):
    for name in ("FloorPlan1", "FloorPlan309"):  # FloorPlan309's bounds reach 1.2 m below its floor
        scene = ithor_scenes[name]
        renderer = renderers(name, Intrinsics(8, 8))
        assert renderer.hidden == hidden_objects(scene)
        assert renderer.drawn_boxes(first(scene, "Floor")) == []


def test_floor_cells_the_agent_can_stand_on_are_free(ithor_scenes, renderers):
    # L- and U-shaped counters and desks come as one box over the corner: carving keeps the floor free
    for name in ("FloorPlan2", "FloorPlan316"):
        scene = ithor_scenes[name]
        renderer = renderers(name, Intrinsics(9, 9))
        assert renderer.carved
        free = 0
        for x, z in scene.reachable:  # looking straight down from every point: the centre ray meets the floor
            frame = renderer.render(Pose(float(x), scene.agent_start.y, float(z), 0.0, 90.0))
            free += frame.instance[4, 4] == -1
        assert free / len(scene.reachable) >= 0.97, name


def test_room_spanning_corner_windows_become_wall_slabs(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan320"]
    renderer = renderers("FloorPlan320", Intrinsics(8, 8))
    windows = [i for i, obj in enumerate(scene.objects) if obj.type == "Window"]
    assert set(windows) <= renderer.flattened
    for i in windows:
        (box,) = renderer.drawn_boxes(i)
        assert min(box[2][0], box[2][2]) * 2 <= 0.3


# ------------------------------------------------------------------ formats


def test_frame_shapes_and_types_for_a_non_square_camera(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan1"]
    renderer = renderers("FloorPlan1", Intrinsics(width=300, height=200))
    frame = renderer.render(scene.agent_start)
    assert isinstance(frame, Frame)
    assert frame.rgb.shape == (200, 300, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (200, 300) and frame.depth.dtype == np.float32
    assert frame.instance.shape == (200, 300) and frame.instance.dtype == np.int32
    assert np.all(np.isfinite(frame.depth)) and np.all(frame.depth > 0)
    shell = frame.instance == -1
    assert shell.any() and (~shell).any()
    assert frame.instance.max() < len(scene.objects)
    # the fridge fills the middle of FloorPlan1's start view
    assert scene.objects[frame.instance[100, 150]].type == "Fridge"


def test_odd_image_sizes_have_rays_parallel_to_walls(ithor_scenes):
    # 201 x 201 has a centre column and row whose rays run exactly along world axes
    scene = ithor_scenes["FloorPlan301"]
    frame = Renderer(scene, Intrinsics(201, 201)).render(scene.agent_start.with_yaw(90.0))
    assert np.all(np.isfinite(frame.depth)) and np.all(frame.depth > 0)


def test_rendering_is_deterministic(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan301"]
    pose = Pose(scene.agent_start.x, scene.agent_start.y, scene.agent_start.z, 200.0, 30.0)
    a = renderers("FloorPlan301").render(pose)
    b = renderers("FloorPlan301").render(pose)
    c = Renderer(scene).render(pose)
    for x, y in ((a, b), (a, c)):
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth)
        assert np.array_equal(x.instance, y.instance)


def test_small_world_aligned_boxes_drawn_alone_give_the_batchs_frame(ithor_scenes, monkeypatch):
    """Renderer.small_boxes_alone changes no bit: scans of kitchens and bedrooms, from their starts, looking down
    and level, with and without it (some of these frames have only world-aligned small boxes, some oriented ones)."""
    alone = batched = 0
    for name in ("FloorPlan1", "FloorPlan2", "FloorPlan19", "FloorPlan301", "FloorPlan310", "FloorPlan320"):
        scene = ithor_scenes[name]
        renderer = Renderer(scene)
        for yaw in range(0, 360, 45):
            for horizon in (0.0, 30.0):
                pose = Pose(scene.agent_start.x, scene.agent_start.y, scene.agent_start.z, float(yaw), horizon)
                monkeypatch.setattr(Renderer, "small_boxes_alone", True)
                fast = renderer.render(pose)
                monkeypatch.setattr(Renderer, "small_boxes_alone", False)
                batch = renderer.render(pose)
                for a, b in ((fast.rgb, batch.rgb), (fast.depth, batch.depth), (fast.instance, batch.instance)):
                    assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), (name, yaw, horizon)
                parts, bounds, _ = renderer._screen_rects(pose, np.asarray(pose.camera_position, dtype=float))
                small = (bounds[:, 2] - bounds[:, 0]) * (bounds[:, 3] - bounds[:, 1]) <= 256
                small &= ~renderer._part_is_guest[parts]
                oriented = (small & renderer._part_obb_array[parts]).any()
                alone += small.any() and not oriented
                batched += bool(oriented)
    assert alone > 10 and batched > 10  # both paths were compared


def test_pixel_counts_match_the_instance_mask(ithor_scenes, renderers):
    scene = ithor_scenes["FloorPlan301"]
    renderer = renderers("FloorPlan301")
    pose = scene.agent_start
    frame = renderer.render(pose)
    counts = renderer.visible_pixel_counts(pose)
    ids, n = np.unique(frame.instance[frame.instance >= 0], return_counts=True)
    assert counts == dict(zip(ids.tolist(), n.tolist(), strict=True))
    assert scene.objects[max(counts, key=counts.get)].type == "Bed"


def test_colours_come_per_type_and_faces_are_shaded(ithor_scenes, renderers):
    types = sorted({obj.type for scene in ithor_scenes.values() for obj in scene.objects})
    colours = [type_colour(t) for t in types]
    assert all(0 <= c <= 255 for colour in colours for c in colour)
    assert len(set(colours)) == len(types)
    code = "from hsgon_local.world.render import type_colour; print(type_colour('Apple'), type_colour('Fridge'))"
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.strip() == f"{type_colour('Apple')} {type_colour('Fridge')}"

    scene = ithor_scenes["FloorPlan1"]
    frame = renderers("FloorPlan1").render(scene.agent_start)
    fridge = frame.instance == first(scene, "Fridge")
    # the fridge shows one face from straight ahead: one shade of its colour, darker than the top's
    shades = {tuple(int(c) for c in p) for p in frame.rgb[fridge]}
    assert len(shades) == 1
    assert all(s <= c for s, c in zip(shades.pop(), type_colour("Fridge"), strict=True))
    bedroom = ithor_scenes["FloorPlan301"]
    frame = renderers("FloorPlan301").render(bedroom.agent_start)
    # the shell shows walls, floor and ceiling in different shades, and so does the bed's box
    assert len({tuple(p) for p in frame.rgb[frame.instance == -1]}) >= 4
    assert len({tuple(p) for p in frame.rgb[frame.instance == first(bedroom, "Bed")]}) >= 2


# ------------------------------------------------------------------ scene preparation, one rule at a time (built scenes)


def _box_object(object_id: str, kind: str, centre, size, **flags) -> SceneObject:
    return SceneObject(id=object_id, type=kind, position=tuple(centre), rotation=(0.0, 0.0, 0.0),
                       aabb_center=tuple(centre), aabb_size=tuple(size), **flags)


def _built_scene(objects, reachable=None) -> Scene:
    axis = np.arange(0.5, 3.51, 0.25)
    points = np.array([(x, z) for x in axis for z in axis]) if reachable is None else np.asarray(reachable, float)
    return Scene("Built", "Kitchen", tuple(objects), points, 0.25, (0.0, 0.0, 0.0), (4.0, 2.5, 4.0),
                 Pose(2.0, 0.9, 2.0, 0.0, 0.0))


def test_rule_1_a_closed_container_hides_what_it_holds():
    fridge = _box_object("Fridge|1", "Fridge", (1.0, 0.9, 1.0), (0.7, 1.8, 0.7), receptacle=True, openable=True)
    egg = _box_object("Egg|1", "Egg", (1.0, 0.9, 1.0), (0.06, 0.08, 0.06), pickupable=True,
                      parent_receptacles=("Fridge|1",))
    outside = _box_object("Egg|2", "Egg", (3.0, 0.9, 3.0), (0.06, 0.08, 0.06), pickupable=True,
                          parent_receptacles=("Fridge|1",))  # a bogus parent link: not inside the fridge
    assert scene_prep.hidden_objects(_built_scene([fridge, egg, outside])) == frozenset({1})
    opened = _box_object("Fridge|1", "Fridge", (1.0, 0.9, 1.0), (0.7, 1.8, 0.7), receptacle=True, openable=True,
                         is_open=True)
    assert scene_prep.hidden_objects(_built_scene([opened, egg])) == frozenset()
    # parent links in a cycle end
    a = _box_object("Cabinet|a", "Cabinet", (1.0, 1.5, 1.0), (0.5, 0.5, 0.5), receptacle=True, openable=True,
                    parent_receptacles=("Cabinet|b",))
    b = _box_object("Cabinet|b", "Cabinet", (1.0, 1.5, 1.0), (0.5, 0.5, 0.5), receptacle=True, openable=True,
                    parent_receptacles=("Cabinet|a",))
    assert scene_prep.hidden_objects(_built_scene([a, b])) == frozenset()


def test_rule_2_a_table_top_comes_down_to_what_stands_on_it():
    table = _box_object("DiningTable|1", "DiningTable", (2.0, 0.5, 2.0), (1.0, 1.0, 1.0), receptacle=True)
    apple = _box_object("Apple|1", "Apple", (2.0, 0.8, 2.0), (0.1, 0.1, 0.1), pickupable=True,
                        parent_receptacles=("DiningTable|1",))
    scene = _built_scene([table, apple], reachable=[(0.5, 0.5)])
    boxes = {i: scene_prep.object_box(o) for i, o in enumerate(scene.objects)}
    clipped = scene_prep.clip_receptacles(scene, boxes, [0, 1])
    assert clipped == {0: pytest.approx(0.25)}  # top 1.0 -> the apple's bottom 0.75
    centre, _, half = boxes[0]
    assert centre[1] + half[1] == pytest.approx(0.75)
    assert 1 not in clipped  # the apple is pickupable: it keeps its shape


def test_rule_3_a_sponge_in_a_sink_is_its_guest():
    sink = _box_object("Sink|1", "Sink", (2.0, 0.8, 2.0), (0.6, 0.3, 0.5), receptacle=True)
    sponge = _box_object("DishSponge|1", "DishSponge", (2.0, 0.8, 2.0), (0.1, 0.04, 0.06), pickupable=True)
    prepared = scene_prep.prepare_scene(_built_scene([sink, sponge], reachable=[(0.5, 0.5)]))
    assert prepared.xray == {1: frozenset({0})}
    assert [i for i, _ in prepared.parts] == [0, 1]  # the host first (biggest first: rule 6)


def test_rule_4_a_corner_counter_over_the_walkway_is_carved():
    counter = _box_object("CounterTop|1", "CounterTop", (2.0, 0.45, 2.0), (3.0, 0.9, 3.0), receptacle=True)
    scene = _built_scene([counter], reachable=[(2.0, 2.0), (2.25, 2.0), (2.5, 2.0)])
    pieces = scene_prep.carve(scene, scene_prep.object_box(counter), 0.0, [])
    assert pieces is not None and len(pieces) >= 2
    for x, z in scene.reachable:  # the cell of every reachable point is left free
        for centre, _, half in pieces:
            assert not (abs(x - centre[0]) < half[0] - 0.125 + 1e-9 and abs(z - centre[2]) < half[2] - 0.125 + 1e-9)
    high = _box_object("Cabinet|1", "Cabinet", (2.0, 2.2, 2.0), (3.0, 0.5, 3.0), receptacle=True)
    assert scene_prep.carve(scene, scene_prep.object_box(high), 0.0, []) is None  # above the agent: whole


def test_rule_5_a_deep_window_box_becomes_a_slab_on_its_wall():
    window = _box_object("Window|1", "Window", (2.0, 1.5, 2.0), (2.0, 1.0, 4.0))
    window = type(window)(**{**window.__dict__, "position": (2.0, 1.5, 0.0)})  # it sits on the z = 0 wall
    boxes = {0: scene_prep.object_box(window)}
    assert scene_prep.flatten_to_wall(boxes, 0, window)
    centre, _, half = boxes[0]
    assert centre[2] - half[2] == pytest.approx(0.0) and 2.0 * half[2] <= scene_prep.WALL_SLAB + 1e-9


# ------------------------------------------------------------------ houses (rule 7)


@pytest.fixture(scope="module")
def houses():
    return load_scenes(Path(__file__).resolve().parents[2] / "benchmarks" / "houses_v1.json.gz")


def _room_of_instance(house, index: int) -> str:
    return house.objects[index].id.split("/")[0]


def test_a_render_at_a_doorway_shows_both_rooms(houses):
    for name in list(houses)[:15]:
        house = houses[name]
        renderer = Renderer(house, Intrinsics(96, 96))
        door = house.house.doorways[0]
        points = house.reachable
        x, z = points[int(np.argmin(np.hypot(points[:, 0] - door.center[0], points[:, 1] - door.center[1])))]
        towards_high = 90.0 if door.normal == "x" else 0.0
        seen = {}
        for yaw, room in ((towards_high, door.rooms[1]), ((towards_high + 180.0) % 360.0, door.rooms[0])):
            frame = renderer.render(Pose(float(x), 0.9, float(z), yaw, 15.0))
            rooms = {_room_of_instance(house, int(i)) for i in np.unique(frame.instance) if i >= 0}
            seen[room] = rooms
            assert room in rooms, f"{name}: from the doorway, facing {room}, saw {rooms}"
        # one frame from a room, facing the door, sees into the other room too
        low = next(r for r in house.house.rooms if r.name == door.rooms[0])
        u = 0 if door.normal == "x" else 1
        back = [door.center[0], door.center[1]]
        back[u] = door.wall[0] - 0.6
        frame = renderer.render(Pose(back[0], low.start.y, back[1], towards_high, 10.0))
        rooms = {_room_of_instance(house, int(i)) for i in np.unique(frame.instance) if i >= 0}
        assert door.rooms[1] in rooms, f"{name}: {rooms}"


def test_house_walls_are_shell_and_rooms_render_as_before(houses, ithor_scenes):
    house = houses["House000"]
    renderer = Renderer(house, Intrinsics(64, 64))
    n = len(house.objects)
    shell = [i for i, _ in renderer._parts if i >= n]
    walls_and_ceilings = 5 * len(house.house.rooms)  # at least 4 walls + 1 ceiling per room
    assert len(shell) >= walls_and_ceilings
    for room in house.house.rooms:  # looking at a wall from a room's start: shell pixels, instance -1
        frame = renderer.render(Pose(room.start.x, room.start.y, room.start.z, 0.0, -60.0))
        assert (frame.instance == -1).any()
        assert frame.instance.min() >= -1 and frame.instance.max() < n
    # a single room has no shell parts: its frames are the analytic shell's
    single = Renderer(ithor_scenes["FloorPlan1"], Intrinsics(8, 8))
    assert all(i < len(ithor_scenes["FloorPlan1"].objects) for i, _ in single._parts)


def test_house_objects_render_where_their_room_put_them(houses, ithor_scenes):
    """A room's object seen in its house from the moved pose is the same pixels as in the room alone, wherever the
    other room can't be seen (looking away from the door)."""
    house = houses["House001"]
    room = house.house.rooms[0]
    source = ithor_scenes[room.name]
    intrinsics = Intrinsics(48, 48)
    alone, together = Renderer(source, intrinsics), Renderer(house, intrinsics)
    offset = np.array(room.offset)
    matched = 0
    for yaw in range(0, 360, 30):
        s = source.agent_start
        a = alone.render(Pose(s.x, s.y, s.z, float(yaw), 30.0))
        b = together.render(Pose(s.x + offset[0], s.y + offset[1], s.z + offset[2], float(yaw), 30.0))
        ids_a = np.where(a.instance >= 0, a.instance, -1)
        mapped = np.array([-1] + [source.objects.index(source.object(house.objects[i].id.split("/", 1)[1]))
                                  if house.objects[i].id.startswith(room.name + "/") else -2
                                  for i in range(len(house.objects))])
        ids_b = mapped[b.instance + 1]
        same = ids_a == ids_b
        matched += int(same.sum())
        assert same.mean() > 0.9, yaw
    assert matched > 0
