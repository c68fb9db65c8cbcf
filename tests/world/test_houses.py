"""Houses composed from the real iTHOR rooms: the committed set, the composition rules, the file format and the CLI."""

from __future__ import annotations

import gzip
import json
import math
import random
from pathlib import Path

import numpy as np
import pytest

from hsgon_local.cli import main
from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.types import Intrinsics, Pose
from hsgon_local.world.houses import (
    DOOR_HEIGHT,
    DOOR_WIDTH,
    HOUSE_ROOM_TYPE,
    JAMB,
    MIN_WALL,
    ComposeError,
    compose_house,
    compose_houses,
    house_file_content,
    hub_first,
    ithor_rooms,
    parse_room_range,
    room_of_object,
    write_house_file,
)
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import (
    ITHOR_LIVINGROOMS_BATHROOMS,
    ITHOR_SCENES,
    Scene,
    SceneError,
    SceneSet,
    largest_component,
    load_scenes,
    parse_scene_file,
    scene_to_json,
)

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "benchmarks" / "houses_v1.json.gz"
COMMITTED_COUNT, COMMITTED_SEED = 110, 2024  # benchmarks/houses_v1.json.gz: hsgon scenes compose --count 110 --seed 2024


@pytest.fixture(scope="module")
def builtin() -> SceneSet:
    return load_scenes(None)


@pytest.fixture(scope="module")
def houses() -> SceneSet:
    return load_scenes(COMMITTED)


def _cells(points: np.ndarray, grid: float) -> set[tuple[int, int]]:
    return {(round(x / grid), round(z / grid)) for x, z in points}


def _own_points(house: Scene, builtin: SceneSet, name: str) -> np.ndarray:
    room = next(r for r in house.house.rooms if r.name == name)  # type: ignore[union-attr]
    return builtin[name].reachable + np.array([room.offset[0], room.offset[2]])


# ---------------------------------------------------------------- the committed set


def test_the_committed_file_is_a_fresh_composition(builtin: SceneSet, tmp_path: Path) -> None:
    content = json.loads(gzip.decompress(COMMITTED.read_bytes()))
    assert content["generator"]["seed"] == COMMITTED_SEED and content["generator"]["count"] == COMMITTED_COUNT
    fresh = compose_houses(ithor_rooms(builtin), count=COMMITTED_COUNT, seed=COMMITTED_SEED)
    out = tmp_path / "houses.json.gz"
    write_house_file(house_file_content(fresh, content["generator"]), out)
    assert out.read_bytes() == COMMITTED.read_bytes()


def test_every_house_is_one_connected_grid_the_planner_crosses(houses: SceneSet) -> None:
    for house in houses.values():
        assert house.room_type == HOUSE_ROOM_TYPE and house.house is not None
        assert len(largest_component(house.reachable, house.grid_size)) == len(house.reachable), house.name
        grid = ReachableGrid(house.reachable, house.grid_size)
        assert np.isfinite(grid.geodesic_distances(house.agent_start.xz)).all(), house.name
        for room in house.house.rooms:  # the planner walks from each room's start to each other's
            for other in house.house.rooms:
                if other is not room:
                    path = grid.path(grid.nearest(*room.start.xz), grid.nearest(*other.start.xz))
                    assert house.house.room_at(*path[0]).name == room.name
                    assert house.house.room_at(*path[-1]).name == other.name


def test_houses_use_each_room_type_once_and_only_ithor_rooms(houses: SceneSet, builtin: SceneSet) -> None:
    seen = set()
    for house in houses.values():
        rooms = house.house.rooms  # type: ignore[union-attr]
        assert 2 <= len(rooms) <= 4
        assert len({r.room_type for r in rooms}) == len(rooms), house.name
        assert all(r.name.startswith("FloorPlan") and builtin[r.name].room_type == r.room_type for r in rooms)
        key = tuple(sorted(r.name for r in rooms))
        assert key not in seen, f"{house.name} repeats {key}"
        seen.add(key)
    assert len(seen) == COMMITTED_COUNT


def _check_doorways_where_the_walls_were(houses: SceneSet, builtin: SceneSet) -> None:
    for house in houses.values():
        layout = house.house
        assert layout is not None and len(layout.doorways) == len(layout.rooms) - 1
        by_name = {r.name: r for r in layout.rooms}
        own = set().union(*(_cells(_own_points(house, builtin, r.name), house.grid_size) for r in layout.rooms))
        added = _cells(house.reachable, house.grid_size) - own
        for door in layout.doorways:
            a, b = by_name[door.rooms[0]], by_name[door.rooms[1]]
            u = 0 if door.normal == "x" else 2
            v = 2 - u
            # the wall between the rooms: from a's far wall to b's near wall, at least MIN_WALL thick
            assert door.wall == pytest.approx((a.bounds_max[u], b.bounds_min[u]))
            assert door.wall[1] - door.wall[0] >= MIN_WALL - 1e-9
            assert door.wall[0] < door.center[u // 2] < door.wall[1]
            c = door.center[v // 2]
            for room in (a, b):  # the opening lies within both walls, a jamb to spare
                assert room.bounds_min[v] + JAMB - 1e-9 <= c - DOOR_WIDTH / 2.0
                assert c + DOOR_WIDTH / 2.0 <= room.bounds_max[v] - JAMB + 1e-9
            assert (door.width, door.height) == (DOOR_WIDTH, DOOR_HEIGHT)
        # the only added grid points: on each doorway's row, between the two rooms' own points nearest the wall
        grid = house.grid_size
        expected: set[tuple[int, int]] = set()
        for door in layout.doorways:
            u = 0 if door.normal == "x" else 1
            row = round(door.center[1 - u] / grid)
            a_row = [p for p in _cells(_own_points(house, builtin, door.rooms[0]), grid) if p[1 - u] == row]
            b_row = [p for p in _cells(_own_points(house, builtin, door.rooms[1]), grid) if p[1 - u] == row]
            assert a_row and b_row, house.name
            for step in range(max(p[u] for p in a_row) + 1, min(p[u] for p in b_row)):
                expected.add((step, row) if u == 0 else (row, step))
            assert any((p[u] - door.center[u] / grid) * (p[u] - door.center[u] / grid) < 1.0 for p in expected)
        assert added == expected, house.name


def test_doorways_are_where_the_walls_were(houses: SceneSet, builtin: SceneSet) -> None:
    _check_doorways_where_the_walls_were(houses, builtin)


def test_objects_keep_their_room_relative_pose(houses: SceneSet, builtin: SceneSet) -> None:
    for house in list(houses.values())[:40]:
        layout = house.house
        assert layout is not None
        assert len(house.objects) == sum(len(builtin[r.name].objects) for r in layout.rooms)
        for room in layout.rooms:
            source = builtin[room.name]
            shift = np.array(room.offset)
            assert room.offset[0] / house.grid_size == pytest.approx(round(room.offset[0] / house.grid_size))
            assert room.offset[2] / house.grid_size == pytest.approx(round(room.offset[2] / house.grid_size))
            assert np.allclose(np.array(room.bounds_min) - shift, source.bounds_min)
            floors = [o for o in source.objects if o.type == "Floor"]
            assert floors and max(o.aabb_max[1] for o in floors) + room.offset[1] == pytest.approx(0.0, abs=1e-9)
            for obj in source.objects:
                moved = house.object(f"{room.name}/{obj.id}")
                assert moved.type == obj.type and moved.rotation == obj.rotation and moved.aabb_size == obj.aabb_size
                assert np.allclose(np.array(moved.position) - shift, obj.position, atol=1e-9)
                assert np.allclose(np.array(moved.aabb_center) - shift, obj.aabb_center, atol=1e-9)
                if obj.oobb is not None:
                    assert np.allclose(np.array(moved.oobb) - shift, obj.oobb, atol=1e-9)
                assert moved.parent_receptacles == tuple(f"{room.name}/{p}" for p in obj.parent_receptacles)
                assert (moved.pickupable, moved.receptacle, moved.openable, moved.is_open) == (
                    obj.pickupable, obj.receptacle, obj.openable, obj.is_open)
                assert room_of_object(house, moved) in (room.name, None)
            assert _cells(_own_points(house, builtin, room.name), house.grid_size) <= _cells(house.reachable,
                                                                                              house.grid_size)
            start = source.agent_start
            assert room.start is not None
            assert (room.start.x - shift[0], room.start.y - shift[1], room.start.z - shift[2]) == pytest.approx(
                (start.x, start.y, start.z))


def test_house_walls_hold_the_door_open_and_close_elsewhere(houses: SceneSet) -> None:
    """A ray along the doorway row crosses the wall; a ray 1 m beside it (same height) stops at the wall."""
    for house in list(houses.values())[:20]:
        renderer = Renderer(house)
        door = house.house.doorways[0]  # type: ignore[union-attr]
        u = 0 if door.normal == "x" else 1
        yaw = 90.0 if door.normal == "x" else 0.0
        before = door.wall[0] - 0.3  # 0.3 m in front of the wall, inside the first room
        wall_distance = door.wall[0] - before

        depths = []
        for offset in (0.0, -(DOOR_WIDTH / 2 + 0.3), DOOR_WIDTH / 2 + 0.3):
            point = [door.center[0], door.center[1]]
            point[u] = before
            point[1 - u] += offset
            frame = renderer.render(Pose(point[0], 0.9, point[1], yaw, 0.0))
            h, w = frame.depth.shape
            depths.append(float(frame.depth[h // 2, w // 2]))
        assert depths[0] > wall_distance + 0.2, house.name
        beside = depths[1:]
        assert min(beside) <= wall_distance + 1e-3, house.name


# ---------------------------------------------------------------- composition rules


def test_composition_is_deterministic_and_the_seed_matters(builtin: SceneSet) -> None:
    rooms = ithor_rooms(builtin)
    one = [scene_to_json(h) for h in compose_houses(rooms, count=5, seed=3)]
    assert one == [scene_to_json(h) for h in compose_houses(rooms, count=5, seed=3)]
    assert one != [scene_to_json(h) for h in compose_houses(rooms, count=5, seed=4)]


def test_more_room_types_give_bigger_houses(builtin: SceneSet) -> None:
    """A file with four room types: renamed copies of kitchens and bedrooms stand in for living rooms and bathrooms."""
    rooms = ithor_rooms(builtin)
    extra = []
    for kind, source in (("LivingRoom", "Kitchen"), ("Bathroom", "Bedroom")):
        for scene in [r for r in rooms if r.room_type == source][:6]:
            extra.append(Scene(f"{kind}{scene.name}", kind, scene.objects, scene.reachable, scene.grid_size,
                               scene.bounds_min, scene.bounds_max, scene.agent_start))
    made = compose_houses(rooms + extra, count=12, room_range=(4, 4), seed=1)
    assert sum(len(h.house.rooms) for h in made) == 48  # type: ignore[union-attr]
    for house in made:
        layout = house.house
        assert layout is not None and len(layout.rooms) == 4 and len(layout.doorways) == 3
        assert sorted(r.room_type for r in layout.rooms) == ["Bathroom", "Bedroom", "Kitchen", "LivingRoom"]
        assert len(largest_component(house.reachable, house.grid_size)) == len(house.reachable)
        assert layout.rooms[0].room_type == "LivingRoom"  # the hub (rule 2) ...
        for door, room in zip(layout.doorways, layout.rooms[1:], strict=True):  # ... or a room placed earlier
            assert room.name in door.rooms and (set(door.rooms) - {room.name}) <= {r.name for r in layout.rooms}
        renderer = Renderer(house, Intrinsics(48, 48))
        for door in layout.doorways:  # every door is open, also on a wall with two doors
            u = 0 if door.normal == "x" else 1
            point = [door.center[0], door.center[1]]
            point[u] = door.wall[0] - 0.3
            frame = renderer.render(Pose(point[0], 0.9, point[1], 90.0 if u == 0 else 0.0, 0.0))
            assert frame.depth[24, 24] > door.wall[1] - door.wall[0] + 0.35, (house.name, door)
        for k, a in enumerate(layout.rooms):  # rooms never overlap
            for b in layout.rooms[k + 1:]:
                assert any(a.bounds_max[i] + MIN_WALL - 1e-9 <= b.bounds_min[i] or
                           b.bounds_max[i] + MIN_WALL - 1e-9 <= a.bounds_min[i] for i in (0, 2))


def test_asking_for_more_houses_than_the_rooms_allow_names_count(builtin: SceneSet) -> None:
    two = [builtin["FloorPlan1"], builtin["FloorPlan301"]]  # one distinct house at most
    with pytest.raises(ComposeError, match="--count 10"):
        compose_houses(two, count=10)


def test_room_range_parsing() -> None:
    assert parse_room_range("2-4") == (2, 4)
    assert parse_room_range("3") == (3, 3)
    assert parse_room_range(" 2 - 3 ") == (2, 3)
    for bad in ("1", "5", "4-2", "2-5", "a-b", "", "2-", "-2", "2.5"):
        with pytest.raises(ComposeError, match="--rooms"):
            parse_room_range(bad)


# ---------------------------------------------------------------- the scene file keeps the house field


def test_house_field_round_trips(houses: SceneSet) -> None:
    house = houses["House000"]
    again = parse_scene_file({"format": "ithor_offline_scenes/v1", "scenes": [scene_to_json(house)]}, "<test>")
    assert again["House000"].house == house.house
    assert scene_to_json(again["House000"]) == scene_to_json(house)
    # a room scene has no house field, and none is written
    room = load_scenes(None)["FloorPlan1"]
    assert room.house is None and "house" not in scene_to_json(room)


@pytest.mark.parametrize(("change", "field"), [
    (lambda h: h.update(house=[1]), "house"),
    (lambda h: h["house"].update(rooms=[]), "house.rooms"),
    (lambda h: h["house"]["rooms"][0].pop("bounds"), "house.rooms[0].bounds"),
    (lambda h: h["house"]["rooms"][0]["bounds"].update(min=[9, 9, 9]), "house.rooms[0].bounds"),
    (lambda h: h["house"]["rooms"][1].update(name=h["house"]["rooms"][0]["name"]), "house.rooms"),
    (lambda h: h["house"]["rooms"][0].update(offset=[0, "up", 0]), "house.rooms[0].offset"),
    (lambda h: h["house"]["doorways"][0].update(rooms=["FloorPlan1", "Nowhere"]), "house.doorways[0].rooms"),
    (lambda h: h["house"]["doorways"][0].update(normal="y"), "house.doorways[0].normal"),
    (lambda h: h["house"]["doorways"][0].update(width=-1), "house.doorways[0].width"),
    (lambda h: h["house"]["doorways"][0].update(wall=[3, 1]), "house.doorways[0].wall"),
    (lambda h: h["house"]["doorways"][0].update(center=[1.0, math.nan]), "house.doorways[0].center"),
])
def test_bad_house_fields_name_the_field(houses: SceneSet, change, field: str) -> None:
    raw = scene_to_json(houses["House000"])
    change(raw)
    with pytest.raises(SceneError) as info:
        parse_scene_file({"format": "ithor_offline_scenes/v1", "scenes": [raw]}, "houses.json")
    assert "houses.json" in str(info.value) and "House000" in str(info.value) and field in str(info.value)


# ---------------------------------------------------------------- the CLI


def test_cli_compose_writes_loadable_houses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "houses.json.gz"
    assert main(["scenes", "compose", "--out", str(out), "--count", "3", "--seed", "5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    loaded = load_scenes(out)
    assert [row["scene"] for row in report["houses"]] == list(loaded) == ["House000", "House001", "House002"]
    fresh = compose_houses(ithor_rooms(load_scenes(None)), count=3, seed=5)
    assert [scene_to_json(h) for h in loaded.values()] == [scene_to_json(h) for h in fresh]
    again = tmp_path / "again.json.gz"
    assert main(["scenes", "compose", "--out", str(again), "--count", "3", "--seed", "5"]) == 0
    assert again.read_bytes() == out.read_bytes()
    plain = tmp_path / "houses.json"
    assert main(["scenes", "compose", "--out", str(plain), "--count", "1", "--rooms", "2"]) == 0
    assert list(load_scenes(plain)) == ["House000"]


def test_cli_compose_from_a_scene_file_never_uses_its_houses(tmp_path: Path, houses: SceneSet) -> None:
    mixed = tmp_path / "mixed.json"
    scenes = [scene_to_json(load_scenes(None)[n]) for n in ("FloorPlan6", "FloorPlan7", "FloorPlan301", "DemoKitchen")]
    mixed.write_text(json.dumps({"format": "ithor_offline_scenes/v1",
                                 "scenes": scenes + [scene_to_json(houses["House000"])]}))
    out = tmp_path / "h.json"
    assert main(["scenes", "compose", "--scenes", str(mixed), "--out", str(out), "--count", "2"]) == 0
    names = {tuple(r.name for r in h.house.rooms) for h in load_scenes(out).values()}  # type: ignore[union-attr]
    assert all(len(n) == 2 and "House000" not in n for n in names)
    only_houses = tmp_path / "only_houses.json"
    only_houses.write_text(json.dumps({"format": "ithor_offline_scenes/v1", "scenes": [scene_to_json(houses["House000"])]}))
    assert main(["scenes", "compose", "--scenes", str(only_houses), "--out", str(out)]) == 2


@pytest.mark.parametrize(("args", "named"), [
    (["--rooms", "1"], "--rooms"),
    (["--rooms", "5"], "--rooms"),
    (["--rooms", "3-4"], "--rooms"),  # two room types only
    (["--rooms", "two"], "--rooms"),
    (["--rooms", "4-2"], "--rooms"),
    (["--count", "0"], "--count"),
    (["--count", "-3"], "--count"),
    (["--count", "100000"], "--count"),
    (["--seed", str(2**70)], "--seed"),
    (["--scenes", "/nonexistent/scenes.json"], "scenes.json"),
])
def test_cli_compose_bad_options_exit_2_naming_the_option(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          args: list[str], named: str) -> None:
    out = tmp_path / "houses.json.gz"
    assert main(["scenes", "compose", "--out", str(out), *args]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()


def test_cli_compose_bad_output_paths(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for out in (tmp_path, tmp_path / "houses.txt", tmp_path / "a_file" / "houses.json"):
        (tmp_path / "a_file").write_text("x")
        assert main(["scenes", "compose", "--out", str(out), "--count", "1"]) == 2, out
        assert "--out" in capsys.readouterr().err


# ---------------------------------------------------------------- apartments of 3-4 rooms from the four real room types


@pytest.fixture(scope="module")
def four_types() -> SceneSet:
    return load_scenes(f"{ITHOR_SCENES},{ITHOR_LIVINGROOMS_BATHROOMS}")


@pytest.fixture(scope="module")
def apartments(four_types: SceneSet) -> SceneSet:
    made = compose_houses(list(four_types.values()), count=40, room_range=(3, 4), seed=7)
    return SceneSet(made, source="<apartments>")


def test_apartments_take_each_type_once_around_a_hub(apartments: SceneSet, four_types: SceneSet) -> None:
    sizes = set()
    onto_hub = 0
    for house in apartments.values():
        layout = house.house
        assert layout is not None and 3 <= len(layout.rooms) <= 4 and len(layout.doorways) == len(layout.rooms) - 1
        sizes.add(len(layout.rooms))
        types = [r.room_type for r in layout.rooms]
        assert len(set(types)) == len(types), house.name
        hub = layout.rooms[0]
        if "LivingRoom" in types:
            assert hub.room_type == "LivingRoom", house.name
        else:
            assert len(four_types[hub.name].reachable) == max(len(four_types[r.name].reachable) for r in layout.rooms)
        placed = set()
        for door, room in zip(layout.doorways, layout.rooms[1:], strict=True):  # each room joins a room before it
            placed.add(layout.rooms[0].name)
            assert room.name in door.rooms and next(iter(set(door.rooms) - {room.name})) in placed, house.name
            placed.add(room.name)
            onto_hub += hub.name in door.rooms
            assert (door.width, door.height) == (DOOR_WIDTH, DOOR_HEIGHT)
        assert house.notes and hub.name in house.notes[0]
    assert sizes == {3, 4}
    assert onto_hub >= 0.75 * sum(len(h.house.rooms) - 1 for h in apartments.values())  # type: ignore[union-attr]


def test_every_apartment_is_one_connected_grid_the_planner_crosses(apartments: SceneSet) -> None:
    test_every_house_is_one_connected_grid_the_planner_crosses(apartments)


def test_apartment_doorways_are_where_the_walls_were(apartments: SceneSet, four_types: SceneSet) -> None:
    _check_doorways_where_the_walls_were(apartments, four_types)


def test_two_room_houses_keep_the_chain(four_types: SceneSet) -> None:
    """Two rooms are laid out as drawn (the committed v1 set stays byte-identical): no hub reordering."""
    rooms = [four_types["FloorPlan301"], four_types["FloorPlan201"]]
    house = compose_house("H", rooms, random.Random(1))
    assert house is not None and [r.name for r in house.house.rooms] == ["FloorPlan301", "FloorPlan201"]  # type: ignore[union-attr]
    assert hub_first(rooms) == rooms
    three = rooms + [four_types["FloorPlan1"]]
    assert hub_first(three)[0].name == "FloorPlan201"


def test_cli_composes_apartments_from_both_room_sets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flats.json.gz"
    scenes = f"{ITHOR_SCENES},{ITHOR_LIVINGROOMS_BATHROOMS}"
    assert main(["scenes", "compose", "--rooms", "3-4", "--count", "3", "--seed", "5", "--scenes", scenes,
                 "--out", str(out), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert all(3 <= len(row["rooms"]) <= 4 for row in listed["houses"])
    content = json.loads(gzip.decompress(out.read_bytes()))
    assert content["generator"]["scenes_source"] == scenes
    assert len(load_scenes(out)) == 3


# ---------------------------------------------------------------- the committed house set v2 (3-4 room apartments)

V2 = ROOT / "benchmarks" / "houses_v2.json.gz"
V2_COUNT, V2_SEED = 110, 2025  # hsgon scenes compose --rooms 3-4 --count 110 --seed 2025 --scenes <both room files>


@pytest.fixture(scope="module")
def houses_v2() -> SceneSet:
    return load_scenes(V2)


def test_the_committed_v2_file_is_a_fresh_composition(four_types: SceneSet, tmp_path: Path) -> None:
    content = json.loads(gzip.decompress(V2.read_bytes()))
    assert content["generator"]["seed"] == V2_SEED and content["generator"]["count"] == V2_COUNT
    fresh = compose_houses(list(four_types.values()), count=V2_COUNT, room_range=(3, 4), seed=V2_SEED)
    out = tmp_path / "houses.json.gz"
    write_house_file(house_file_content(fresh, content["generator"]), out)
    assert out.read_bytes() == V2.read_bytes()


def test_every_v2_house_is_one_connected_grid_with_doorways_where_the_walls_were(houses_v2: SceneSet,
                                                                                 four_types: SceneSet) -> None:
    assert len(houses_v2) == V2_COUNT
    assert all(3 <= len(h.house.rooms) <= 4 for h in houses_v2.values())  # type: ignore[union-attr]
    test_every_house_is_one_connected_grid_the_planner_crosses(houses_v2)
    _check_doorways_where_the_walls_were(houses_v2, four_types)
