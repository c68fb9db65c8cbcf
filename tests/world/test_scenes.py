"""Scene loading: the 60 real iTHOR scenes, malformed input, demo scenes, ai2thor dumps, round trips."""

from __future__ import annotations

import copy
import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hsgon_local.world.scenes import (
    SCENES_FORMAT,
    SUSPECT_REACHABLE_BIT,
    Scene,
    SceneError,
    load_scenes,
    parse_scene_file,
    scene_from_ai2thor_metadata,
    scene_to_json,
)

EXPECTED_NAMES = [f"FloorPlan{i}" for i in range(1, 31)] + [f"FloorPlan{i}" for i in range(301, 331)]
GRID = 0.25


@pytest.fixture(scope="module")
def raw_file(ithor_path: Path) -> dict[str, Any]:
    """The scene file read directly, without the project's loader."""
    with gzip.open(ithor_path, "rt", encoding="utf-8") as handle:
        return json.load(handle)


@pytest.fixture(scope="module")
def raw_scenes(raw_file: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {raw["scene"]: raw for raw in raw_file["scenes"]}


def _xyz(d: dict[str, float]) -> tuple[float, float, float]:
    return (d["x"], d["y"], d["z"])


def _independent_reachable(raw: dict[str, Any]) -> tuple[set[tuple[int, int]], int, int]:
    """(cells kept, suspect count, stray count): drop bit-64 points, keep the largest 4-connected component."""
    cells = set()
    suspect = 0
    for (x, z), bits in zip(raw["reachable_positions"], raw["reachable_src"], strict=True):
        if bits & SUSPECT_REACHABLE_BIT:
            suspect += 1
            continue
        cells.add((round(x / GRID), round(z / GRID)))
    left = set(cells)
    best: set[tuple[int, int]] = set()
    while left:
        seed = left.pop()
        component, queue = {seed}, [seed]
        while queue:
            i, j = queue.pop(0)
            for n in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if n in left:
                    left.remove(n)
                    component.add(n)
                    queue.append(n)
        if len(component) > len(best):
            best = component
    return best, suspect, len(cells) - len(best)


def _cells(scene: Scene) -> set[tuple[int, int]]:
    return {(round(x / GRID), round(z / GRID)) for x, z in scene.reachable}


# ---------------------------------------------------------------- the real file


def test_all_sixty_scenes_load_in_order(ithor_scenes, ithor_path):
    assert list(ithor_scenes) == EXPECTED_NAMES
    assert len(ithor_scenes) == 60
    assert ithor_scenes.source == str(ithor_path)
    for name, scene in ithor_scenes.items():
        number = int(name.removeprefix("FloorPlan"))
        assert scene.name == name
        assert scene.room_type == ("Kitchen" if number <= 30 else "Bedroom")
        assert scene.grid_size == GRID


def test_object_counts_and_fields_match_raw_file(ithor_scenes, raw_scenes):
    for name, scene in ithor_scenes.items():
        raw_objects = raw_scenes[name]["objects"]
        assert len(scene.objects) == len(raw_objects), name
        for obj, raw in zip(scene.objects, raw_objects, strict=True):
            assert obj.id == raw["id"]
            assert obj.type == raw["type"]
            assert obj.position == _xyz(raw["position"])
            assert obj.rotation == _xyz(raw["rotation"])
            assert obj.aabb_center == _xyz(raw["aabb"]["center"])
            assert obj.aabb_size == _xyz(raw["aabb"]["size"])
            assert obj.parent_receptacles == tuple(raw["parent_receptacles"])
            if raw["oobb"] is None:
                assert obj.oobb is None
            else:
                assert obj.oobb == tuple(tuple(c) for c in raw["oobb"])
            for flag in ("receptacle", "pickupable", "moveable", "openable", "is_open"):
                assert getattr(obj, flag) == raw[flag], (obj.id, flag)
            assert scene.object(obj.id) is obj


def test_reachable_points_match_independent_computation(ithor_scenes, raw_scenes):
    total_suspect = 0
    for name, scene in ithor_scenes.items():
        raw = raw_scenes[name]
        expected, suspect, stray = _independent_reachable(raw)
        total_suspect += suspect
        assert len(scene.reachable) == len(raw["reachable_positions"]) - suspect - stray, name
        assert _cells(scene) == expected, name
        assert scene.reachable.shape == (len(expected), 2)
        notes = " ".join(scene.notes)
        if suspect:
            assert "suspect" in notes and str(suspect) in notes, (name, scene.notes)
        else:
            assert "suspect" not in notes, (name, scene.notes)
        if stray:
            assert "dropped" in notes and f"({stray} unconnected" in notes, (name, scene.notes)
        else:
            assert "unconnected" not in notes, (name, scene.notes)
        if not suspect:  # the file's own component sizes were computed before any suspect drop
            assert len(expected) == raw["reachable_components"][0], name
    assert total_suspect == 5  # README: 5 suspect points in the kitchens + bedrooms


def test_some_scenes_actually_drop_points(ithor_scenes):
    """Guards the checks above from passing vacuously."""
    assert any("suspect" in " ".join(s.notes) for s in ithor_scenes.values())
    assert any("unconnected" in " ".join(s.notes) for s in ithor_scenes.values())


def test_agent_start_is_on_the_reachable_grid(ithor_scenes, raw_scenes):
    for name, scene in ithor_scenes.items():
        raw_start = raw_scenes[name]["agent_start"]
        start = scene.agent_start
        assert (start.x, start.y, start.z) == _xyz(raw_start["position"])
        assert start.yaw == raw_start["rotation_y"] % 360
        assert (round(start.x / GRID), round(start.z / GRID)) in _cells(scene), name


# ---------------------------------------------------------------- malformed input


def _one_scene_file(raw_file: dict[str, Any], name: str = "FloorPlan1") -> dict[str, Any]:
    scene = next(s for s in raw_file["scenes"] if s["scene"] == name)
    return {"format": raw_file["format"], "scenes": [copy.deepcopy(scene)]}


def _write(tmp_path: Path, data: Any, suffix: str) -> Path:
    path = tmp_path / f"scenes{suffix}"
    text = data if isinstance(data, str) else json.dumps(data)
    if suffix.endswith(".gz"):
        with gzip.open(path, "wt", encoding="utf-8") as handle:
            handle.write(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def _break_aabb(data):
    del data["scenes"][0]["objects"][3]["aabb"]
    return "objects[3] (" + data["scenes"][0]["objects"][3]["id"] + ").aabb"


def _break_position(data):
    data["scenes"][0]["objects"][0]["position"]["x"] = "abc"
    return "objects[0] (" + data["scenes"][0]["objects"][0]["id"] + ").position.x"


def _break_duplicate(data):
    objects = data["scenes"][0]["objects"]
    objects[1]["id"] = objects[0]["id"]
    return "objects[1].id"


def _break_reachable(data):
    data["scenes"][0]["reachable_positions"] = []
    data["scenes"][0]["reachable_src"] = []
    return "reachable_positions"


@pytest.mark.parametrize("suffix", [".json", ".json.gz"])
@pytest.mark.parametrize(
    ("breaker", "extra"),
    [
        (_break_aabb, "axis-aligned box"),
        (_break_position, "'abc'"),
        (_break_duplicate, "duplicate"),
        (_break_reachable, "empty"),
    ],
    ids=["missing-aabb", "non-numeric-position", "duplicate-id", "empty-reachable"],
)
def test_malformed_scene_names_file_scene_and_field(raw_file, tmp_path, suffix, breaker, extra):
    data = _one_scene_file(raw_file)
    field_path = breaker(data)
    path = _write(tmp_path, data, suffix)
    with pytest.raises(SceneError) as info:
        load_scenes(path)
    message = str(info.value)
    assert str(path) in message
    assert "'FloorPlan1'" in message
    assert f"'{field_path}'" in message
    assert extra in message


def test_duplicate_id_message_names_the_id(raw_file, tmp_path):
    data = _one_scene_file(raw_file)
    _break_duplicate(data)
    with pytest.raises(SceneError, match="duplicate object id") as info:
        load_scenes(_write(tmp_path, data, ".json"))
    assert data["scenes"][0]["objects"][0]["id"] in str(info.value)


@pytest.mark.parametrize("suffix", [".json", ".json.gz"])
def test_missing_format_names_file_and_field(raw_file, tmp_path, suffix):
    data = _one_scene_file(raw_file)
    del data["format"]
    path = _write(tmp_path, data, suffix)
    with pytest.raises(SceneError) as info:
        load_scenes(path)
    message = str(info.value)
    assert str(path) in message and "'format'" in message and SCENES_FORMAT in message


@pytest.mark.parametrize("suffix", [".json", ".json.gz"])
def test_non_json_file(tmp_path, suffix):
    path = _write(tmp_path, "this is { not json", suffix)
    with pytest.raises(SceneError, match="not valid JSON") as info:
        load_scenes(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.json.gz"
    with pytest.raises(SceneError, match="no such scene file") as info:
        load_scenes(path)
    assert str(path) in str(info.value)


def test_not_a_gzip_file_named_gz(tmp_path):
    path = tmp_path / "scenes.json.gz"
    path.write_text("{}", encoding="utf-8")
    with pytest.raises(SceneError) as info:
        load_scenes(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("kind", ["binary.json", "gzip-named.json", "binary.json.gz"])
def test_binary_file_gives_scene_error(raw_file, tmp_path, kind):
    path = tmp_path / kind
    binary = b"\x89PNG\r\n\x1a\n\x00\xff\xfe"
    if kind == "binary.json":
        path.write_bytes(binary)
    elif kind == "gzip-named.json":
        path.write_bytes(gzip.compress(json.dumps(_one_scene_file(raw_file)).encode()))
    else:
        path.write_bytes(gzip.compress(binary))
    with pytest.raises(SceneError) as info:
        load_scenes(path)
    assert str(path) in str(info.value)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("grid_size", ["abc", 0])
def test_bad_grid_size_gives_scene_error(raw_file, grid_size):
    data = _one_scene_file(raw_file)
    data["scenes"][0]["grid_size"] = grid_size
    with pytest.raises(SceneError, match="grid_size"):
        parse_scene_file(data, source="bad.json")


def test_bad_reachable_src_gives_scene_error(raw_file):
    data = _one_scene_file(raw_file)
    scene = data["scenes"][0]
    scene["reachable_src"] = ["a"] * len(scene["reachable_positions"])
    with pytest.raises(SceneError, match="reachable_src"):
        parse_scene_file(data, source="bad.json")


def test_parse_scene_file_rejects_non_objects():
    with pytest.raises(SceneError, match="x.json"):
        parse_scene_file([1, 2], source="x.json")
    with pytest.raises(SceneError, match="'scenes'"):
        parse_scene_file({"format": SCENES_FORMAT, "scenes": []}, source="x.json")


def test_duplicate_scene_name(raw_file):
    data = _one_scene_file(raw_file)
    data["scenes"].append(copy.deepcopy(data["scenes"][0]))
    with pytest.raises(SceneError, match="duplicate scene name") as info:
        parse_scene_file(data, source="dup.json")
    assert "dup.json" in str(info.value) and "FloorPlan1" in str(info.value)


def test_unknown_scene_names_it(ithor_scenes):
    with pytest.raises(SceneError, match="'FloorPlan999'"):
        ithor_scenes["FloorPlan999"]
    with pytest.raises(SceneError, match="Did you mean 'FloorPlan1'"):
        ithor_scenes["floorplan1"]


# ---------------------------------------------------------------- built-in demo scenes


def test_demo_scenes_load():
    scenes = load_scenes(None)
    assert len(scenes) >= 2
    room_types = {scene.room_type for scene in scenes.values()}
    assert {"Kitchen", "Bedroom"} <= room_types
    for scene in scenes.values():
        assert len(scene.objects) > 0
        assert len(scene.reachable) > 0
        cells = (
            _cells(scene)
            if scene.grid_size == GRID
            else {(round(x / scene.grid_size), round(z / scene.grid_size)) for x, z in scene.reachable}
        )
        start = scene.agent_start
        assert (round(start.x / scene.grid_size), round(start.z / scene.grid_size)) in cells, scene.name
        assert np.allclose(scene.reachable / scene.grid_size, np.round(scene.reachable / scene.grid_size))


def test_demo_scenes_round_trip():
    scenes = load_scenes(None)
    data = {"format": SCENES_FORMAT, "scenes": [scene_to_json(s) for s in scenes.values()]}
    again = parse_scene_file(json.loads(json.dumps(data)), source="demo-roundtrip")
    for name, scene in scenes.items():
        _assert_same_scene(again[name], scene)


# ---------------------------------------------------------------- ai2thor metadata dumps


def _corners(lo, hi) -> list[list[float]]:
    return [[(lo, hi)[a][0], (lo, hi)[b][1], (lo, hi)[c][2]] for a in (0, 1) for b in (0, 1) for c in (0, 1)]


def _metadata_from_raw(raw: dict[str, Any]) -> dict[str, Any]:
    """Turn a scene of the file back into an ai2thor ``event.metadata``-shaped dict."""
    objects = []
    for obj in raw["objects"]:
        center, size = obj["aabb"]["center"], obj["aabb"]["size"]
        lo = [center[k] - size[k] / 2 for k in "xyz"]
        hi = [center[k] + size[k] / 2 for k in "xyz"]
        objects.append(
            {
                "objectId": obj["id"],
                "name": obj["name"],
                "objectType": obj["type"],
                "position": dict(obj["position"]),
                "rotation": dict(obj["rotation"]),
                "axisAlignedBoundingBox": {"center": dict(center), "size": dict(size), "cornerPoints": _corners(lo, hi)},
                "objectOrientedBoundingBox": {"cornerPoints": obj["oobb"]} if obj["oobb"] is not None else None,
                "parentReceptacles": list(obj["parent_receptacles"]) or None,  # ai2thor gives null for none
                "receptacleObjectIds": list(obj["receptacle_object_ids"]) or None,
                "receptacle": obj["receptacle"],
                "pickupable": obj["pickupable"],
                "moveable": obj["moveable"],
                "openable": obj["openable"],
                "isOpen": obj["is_open"],
                "toggleable": obj["toggleable"],
                "isToggled": obj["is_toggled"],
                "visible": obj["visible_at_start"],
            }
        )
    start = raw["agent_start"]
    bounds = raw["scene_bounds"]
    return {
        "sceneName": raw["scene"],
        "objects": objects,
        "agent": {
            "position": dict(start["position"]),
            "rotation": {"x": 0.0, "y": start["rotation_y"], "z": 0.0},
            "cameraHorizon": start["horizon"],
            "isStanding": start["standing"],
        },
        "sceneBounds": {
            "center": bounds["center"],
            "size": bounds["size"],
            "cornerPoints": _corners(bounds["min"], bounds["max"]),
        },
    }


def _assert_same_scene(got: Scene, want: Scene) -> None:
    assert got.name == want.name
    assert got.room_type == want.room_type
    assert got.objects == want.objects
    np.testing.assert_array_equal(got.reachable, want.reachable)
    assert got.agent_start == want.agent_start
    assert got.grid_size == want.grid_size
    np.testing.assert_allclose(got.bounds_min, want.bounds_min, atol=1e-9)
    np.testing.assert_allclose(got.bounds_max, want.bounds_max, atol=1e-9)


@pytest.mark.parametrize("name", ["FloorPlan1", "FloorPlan8", "FloorPlan301"])
def test_ai2thor_metadata_matches_file(ithor_scenes, raw_scenes, name):
    raw = raw_scenes[name]
    assert not any(bits & SUSPECT_REACHABLE_BIT for bits in raw["reachable_src"])  # a dump has no suspect bits
    metadata = _metadata_from_raw(raw)
    y = raw["agent_start"]["position"]["y"]
    reachable = [{"x": x, "y": y, "z": z} for x, z in raw["reachable_positions"]]
    scene = scene_from_ai2thor_metadata(metadata, reachable)
    _assert_same_scene(scene, ithor_scenes[name])
    assert any(o.oobb is None for o in scene.objects) and any(o.oobb is not None for o in scene.objects)
    assert any(not o.parent_receptacles for o in scene.objects)


def test_ai2thor_metadata_accepts_list_points_and_scene_name(ithor_scenes, raw_scenes):
    raw = raw_scenes["FloorPlan1"]
    metadata = _metadata_from_raw(raw)
    del metadata["sceneName"]
    scene = scene_from_ai2thor_metadata(
        metadata, [[x, 0.9, z] for x, z in raw["reachable_positions"]], scene_name="FloorPlan1"
    )
    _assert_same_scene(scene, ithor_scenes["FloorPlan1"])


def test_ai2thor_metadata_without_scene_bounds(raw_scenes):
    raw = raw_scenes["FloorPlan1"]
    metadata = _metadata_from_raw(raw)
    del metadata["sceneBounds"]
    with pytest.raises(SceneError) as info:
        scene_from_ai2thor_metadata(metadata, raw["reachable_positions"], source="dump.json")
    message = str(info.value)
    assert "dump.json" in message and "'FloorPlan1'" in message and "sceneBounds" in message


def test_ai2thor_metadata_bad_object(raw_scenes):
    raw = raw_scenes["FloorPlan1"]
    metadata = _metadata_from_raw(raw)
    metadata["objects"][2]["axisAlignedBoundingBox"] = None
    with pytest.raises(SceneError, match=r"objects\[2\].*aabb") as info:
        scene_from_ai2thor_metadata(metadata, raw["reachable_positions"], source="dump.json")
    assert "dump.json" in str(info.value) and "FloorPlan1" in str(info.value)
    metadata = _metadata_from_raw(raw)
    del metadata["objects"]
    with pytest.raises(SceneError, match="'objects'"):
        scene_from_ai2thor_metadata(metadata, raw["reachable_positions"])


def test_ai2thor_metadata_empty_reachable(raw_scenes):
    metadata = _metadata_from_raw(raw_scenes["FloorPlan1"])
    with pytest.raises(SceneError, match="reachable_positions"):
        scene_from_ai2thor_metadata(metadata, [])


# ---------------------------------------------------------------- round trip


def test_scene_to_json_round_trips(ithor_scenes):
    data = {"format": SCENES_FORMAT, "scenes": [scene_to_json(s) for s in ithor_scenes.values()]}
    again = parse_scene_file(json.loads(json.dumps(data)), source="roundtrip.json")
    assert list(again) == list(ithor_scenes)
    for name, scene in ithor_scenes.items():
        _assert_same_scene(again[name], scene)
        assert again[name].notes == []  # nothing left to drop the second time


def test_round_trip_through_a_file(ithor_scenes, tmp_path):
    scene = ithor_scenes["FloorPlan301"]
    path = _write(tmp_path, {"format": SCENES_FORMAT, "scenes": [scene_to_json(scene)]}, ".json.gz")
    _assert_same_scene(load_scenes(path)["FloorPlan301"], scene)


# ---------------------------------------------------------------- furniture_parent


def test_apple_on_floorplan1_counter(ithor_scenes):
    scene = ithor_scenes["FloorPlan1"]
    (apple,) = scene.objects_of_type("Apple")
    parent = scene.furniture_parent(apple)
    assert parent is not None and parent.type == "CounterTop"
    assert parent.id == "CounterTop|-00.08|+01.15|00.00"


def test_mug_on_coffee_machine_on_table(ithor_scenes):
    scene = ithor_scenes["FloorPlan4"]
    mug = scene.object("Mug|-00.38|+01.09|+03.19")
    assert {scene.object(p).type for p in mug.parent_receptacles} == {"CoffeeMachine", "DiningTable"}
    assert scene.furniture_parent(mug).type == "DiningTable"


@pytest.mark.parametrize(
    ("name", "mug_id"), [("FloorPlan9", "Mug|+01.43|+00.97|-00.56"), ("FloorPlan15", "Mug|-03.38|+00.95|+03.27")]
)
def test_mug_on_coffee_machine_on_counter(ithor_scenes, name, mug_id):
    scene = ithor_scenes[name]
    mug = scene.object(mug_id)
    machine = next(scene.object(p) for p in mug.parent_receptacles if scene.object(p).type == "CoffeeMachine")
    assert any(scene.object(p).type == "CounterTop" for p in machine.parent_receptacles)
    assert scene.furniture_parent(mug).type == "CounterTop"


def test_object_on_floor_only(ithor_scenes):
    scene = ithor_scenes["FloorPlan301"]
    ball = scene.object("BasketBall|+00.24|+00.13|-01.24")
    assert ball.parent_receptacles == ("Floor|+00.00|+00.00|+00.00",)
    assert scene.furniture_parent(ball).type == "Floor"
    for name in ("FloorPlan1", "FloorPlan301", "FloorPlan310"):
        scene = ithor_scenes[name]
        on_floor = [
            o
            for o in scene.objects
            if o.parent_receptacles and all(scene.object(p).type == "Floor" for p in o.parent_receptacles)
        ]
        assert on_floor
        for obj in on_floor:
            assert scene.furniture_parent(obj).type == "Floor", (name, obj.id)


def test_every_floor_only_object_gets_floor(ithor_scenes):
    checked = 0
    for scene in ithor_scenes.values():
        for obj in scene.objects:
            parents = [scene.object(p) for p in obj.parent_receptacles if scene.has_object(p)]
            if parents and len(parents) == len(obj.parent_receptacles) and all(p.type == "Floor" for p in parents):
                assert scene.furniture_parent(obj).type == "Floor", (scene.name, obj.id)
                checked += 1
    assert checked > 100


def test_object_without_parents_has_none(ithor_scenes):
    scene = ithor_scenes["FloorPlan1"]
    floor = scene.objects_of_type("Floor")[0]
    assert not floor.parent_receptacles
    assert scene.furniture_parent(floor) is None


def test_furniture_parent_is_never_pickupable(ithor_scenes):
    for scene in ithor_scenes.values():
        for obj in scene.objects:
            parent = scene.furniture_parent(obj)
            if parent is not None:
                assert not parent.pickupable, (scene.name, obj.id, parent.id)


def test_furniture_parent_is_never_the_object_itself(ithor_scenes):
    selfish = [
        (scene.name, obj.id)
        for scene in ithor_scenes.values()
        for obj in scene.objects
        if (parent := scene.furniture_parent(obj)) is not None and parent.id == obj.id
    ]
    assert selfish == []


# ---------------------------------------------------------------- several scene files (the second room set)

FOUR_TYPES = {"Kitchen": 30, "Bedroom": 30, "LivingRoom": 15, "Bathroom": 15}


def test_both_packaged_room_sets_load_together(ithor_path):
    from hsgon_local.world.scenes import ITHOR_LIVINGROOMS_BATHROOMS, scene_file_paths

    second = scene_file_paths(ITHOR_LIVINGROOMS_BATHROOMS)[0]
    assert second.is_file() and second.parent == ithor_path.parent  # packaged beside the first
    both = load_scenes(f"{ithor_path},{ITHOR_LIVINGROOMS_BATHROOMS}")
    assert len(both) == 90 and len(set(both)) == 90
    counts: dict[str, int] = {}
    for scene in both.values():
        counts[scene.room_type] = counts.get(scene.room_type, 0) + 1
    assert counts == FOUR_TYPES
    assert list(both)[:60] == EXPECTED_NAMES  # the files' order is kept
    assert list(both)[60:] == [f"FloorPlan{i}" for i in range(201, 216)] + [f"FloorPlan{i}" for i in range(401, 416)]
    for name in ("FloorPlan210", "FloorPlan405"):
        assert len(both[name].reachable) > 0 and both[name].objects


def test_builtin_scenes_stay_kitchens_and_bedrooms():
    names = list(load_scenes())
    assert not any(200 <= int(n.removeprefix("FloorPlan")) < 300 or int(n.removeprefix("FloorPlan")) >= 400
                   for n in names if n.startswith("FloorPlan"))


@pytest.mark.parametrize("spec, problem", [("{a},", "empty file name"), ("{a},{a}", "twice"),
                                           ("{a},{tmp}/nope.json", "no such scene file")])
def test_bad_scene_file_lists(ithor_path, tmp_path, spec, problem):
    with pytest.raises(SceneError, match=problem):
        load_scenes(spec.format(a=ithor_path, tmp=tmp_path))


def test_a_scene_in_two_files_is_refused(raw_file, ithor_path, tmp_path):
    other = tmp_path / "one.json"
    other.write_text(json.dumps({**raw_file, "scenes": raw_file["scenes"][:1]}))
    with pytest.raises(SceneError, match="FloorPlan1.*also in an earlier"):
        load_scenes(f"{ithor_path},{other}")


def test_cli_lists_both_room_sets_and_refuses_a_missing_one(ithor_path, tmp_path, capsys):
    from hsgon_local.cli import main

    assert main(["scenes", "list", "--json", "--scenes", f"{ithor_path},ithor_livingrooms_bathrooms_v1.json.gz"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert len(listed["scenes"]) == 90
    assert main(["scenes", "list", "--scenes", f"{ithor_path},{tmp_path / 'gone.json'}"]) == 2
    assert "gone.json: no such scene file" in capsys.readouterr().err


def test_provenance_pins_every_scene_file(ithor_path):
    from hsgon_local.bench.provenance import provenance
    from hsgon_local.config.run_config import make_run_config

    config = make_run_config(scenes=f"{ithor_path},ithor_livingrooms_bathrooms_v1.json.gz")
    record = provenance(config)
    assert [f["file"] for f in record["scenes"]["files"]] == [ithor_path.name, "ithor_livingrooms_bathrooms_v1.json.gz"]
    assert record["config"]["environment"]["scenes"] == f"{ithor_path.name},ithor_livingrooms_bathrooms_v1.json.gz"
