"""Room segmentation: the composed rooms of every committed house come back, one room per real iTHOR room, and the
rules on small built grids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hsgon_local.mapping.grid import ReachableGrid
from hsgon_local.mapping.rooms import (
    MIN_DOOR_DEPTH,
    MIN_ROOM_AREA,
    RoomSegmentation,
    distance_transform,
    door_candidates,
    segment_grid,
    segment_rooms,
)
from hsgon_local.world.houses import ithor_rooms
from hsgon_local.world.scenes import Scene, SceneSet, load_scenes

ROOT = Path(__file__).resolve().parents[2]
HOUSES = ROOT / "benchmarks" / "houses_v1.json.gz"
DOOR_SLACK = 0.5  # metres: points this close to a doorway's passage may go to either room
GRID = 0.25


@pytest.fixture(scope="module")
def builtin() -> SceneSet:
    return load_scenes(None)


@pytest.fixture(scope="module")
def houses() -> SceneSet:
    return load_scenes(HOUSES)


def _keys(points: np.ndarray) -> list[tuple[int, int]]:
    return [(round(x / GRID), round(z / GRID)) for x, z in points]


def _own_keys(house: Scene, builtin: SceneSet) -> dict[str, set[tuple[int, int]]]:
    out = {}
    for room in house.house.rooms:  # type: ignore[union-attr]
        out[room.name] = set(_keys(builtin[room.name].reachable + np.array([room.offset[0], room.offset[2]])))
    return out


def _passage(house: Scene, own: dict[str, set[tuple[int, int]]]) -> np.ndarray:
    every = set().union(*own.values())
    return np.array([p for p, k in zip(house.reachable, _keys(house.reachable), strict=True) if k not in every])


def _segments_of_rooms(house: Scene, rooms: SceneSet) -> tuple[RoomSegmentation, dict[str, set[int]], np.ndarray]:
    """The house segmented, the segments each composed room's own cells fall in (away from the doorways), and the
    passage (the cells of no room's own grid)."""
    seg = segment_rooms(house.reachable, house.grid_size)
    own = _own_keys(house, rooms)
    passage = _passage(house, own)
    keys = _keys(house.reachable)
    near_door = np.hypot(house.reachable[:, None, 0] - passage[None, :, 0],
                         house.reachable[:, None, 1] - passage[None, :, 1]).min(axis=1) <= DOOR_SLACK + 1e-9
    segments = {name: set(seg.labels[np.array([k in cells for k in keys]) & ~near_door].tolist())
                for name, cells in own.items()}
    return seg, segments, passage


def test_every_composed_house_comes_back_room_by_room(houses: SceneSet, builtin: SceneSet) -> None:
    for house in houses.values():
        seg, segments, passage = _segments_of_rooms(house, builtin)
        found = {}
        for name, labels in segments.items():
            assert len(labels) == 1, f"{house.name}: {name} split into segments {sorted(labels)}"
            found[name] = min(labels)
        assert len(set(found.values())) == len(found), f"{house.name}: two rooms in one segment {found}"
        assert seg.count == len(segments), house.name
        # one segmented doorway per composed one, on its passage
        assert len(seg.doorways) == len(house.house.doorways), house.name  # type: ignore[union-attr]
        for door in seg.doorways:
            assert np.hypot(passage[:, 0] - door.point[0], passage[:, 1] - door.point[1]).min() < 1e-6
            assert door.depth >= MIN_DOOR_DEPTH


def test_each_real_ithor_room_is_one_room(builtin: SceneSet) -> None:
    rooms = ithor_rooms(builtin)
    assert len(rooms) == 60
    for scene in rooms:
        seg = segment_rooms(scene.reachable, scene.grid_size)
        assert seg.count == 1 and not seg.doorways, f"{scene.name}: {seg.count} rooms {seg.areas}"
        assert seg.areas[0] == pytest.approx(len(scene.reachable) * scene.grid_size ** 2)


def test_a_doorway_seen_from_one_side_joins_nothing(houses: SceneSet, builtin: SceneSet) -> None:
    """Observed: one room and the passage, not the room behind it: one room."""
    for house in list(houses.values())[:30]:
        own = _own_keys(house, builtin)
        first = house.house.rooms[0].name  # type: ignore[union-attr]
        others = set().union(*(cells for name, cells in own.items() if name != first))
        seen = np.array([p for p, k in zip(house.reachable, _keys(house.reachable), strict=True) if k not in others])
        assert segment_rooms(seen, house.grid_size).count == 1, house.name


def test_segment_grid_takes_the_observed_part_of_a_reachable_grid(houses: SceneSet) -> None:
    house = houses["House000"]
    grid = ReachableGrid(house.reachable, house.grid_size)
    whole = segment_grid(grid)
    assert whole.count == 2
    start = house.house.rooms[0].start  # type: ignore[union-attr]
    observed = np.hypot(grid.points[:, 0] - start.x, grid.points[:, 1] - start.z) <= 1.5
    part = segment_grid(grid, observed)
    assert len(part.labels) == int(observed.sum()) and part.count == 1
    with pytest.raises(ValueError, match="boolean mask"):
        segment_grid(grid, np.ones(3, dtype=bool))


def test_labels_do_not_depend_on_the_input_order(houses: SceneSet) -> None:
    house = houses["House000"]
    seg = segment_rooms(house.reachable, house.grid_size)
    order = np.random.default_rng(0).permutation(len(house.reachable))
    shuffled = segment_rooms(house.reachable[order], house.grid_size)
    assert np.array_equal(shuffled.labels, seg.labels[order])
    assert shuffled.areas == seg.areas and shuffled.doorways == seg.doorways
    assert sum(seg.areas) == pytest.approx(len(house.reachable) * GRID * GRID)


# ---------------------------------------------------------------- small built grids


def _grid(rows: list[str]) -> np.ndarray:
    """'#' = free; row k is z = k, column i is x = i (grid units)."""
    return np.array([(i * GRID, k * GRID) for k, row in enumerate(rows) for i, ch in enumerate(row) if ch == "#"])


def _two_rooms(passage: list[str]) -> np.ndarray:
    room = ["########"] * 8
    width = len(passage[0])
    return _grid([r + " " * width + r for r in room[:3]] + [room[0] + p + room[0] for p in passage]
                 + [r + " " * width + r for r in room[: 8 - len(passage) - 3]])


def test_a_one_point_wide_passage_two_cells_deep_is_a_doorway() -> None:
    seg = segment_rooms(_two_rooms(["##"]), GRID)
    assert seg.count == 2 and len(seg.doorways) == 1 and seg.doorways[0].depth == 2
    assert seg.areas == (pytest.approx(64 * GRID * GRID + 1 * GRID * GRID), pytest.approx(64 * GRID * GRID + GRID * GRID))


def test_a_single_pinch_or_a_wide_passage_is_no_doorway() -> None:
    assert segment_rooms(_two_rooms(["#"]), GRID).count == 1  # a gap between furniture
    assert segment_rooms(_two_rooms(["###", "###"]), GRID).count == 1  # two points wide: open floor


def test_a_small_nook_behind_a_passage_belongs_to_the_room() -> None:
    room = ["########"] * 8
    nook = ["###"] * 2  # 6 cells = 0.375 m^2 < MIN_ROOM_AREA
    assert 6 * GRID * GRID < MIN_ROOM_AREA
    points = _grid([r + "   " for r in room[:3]] + [room[0] + "##" + nook[0]] + [r + "  " + "###" for r in room[4:5]]
                   + [r for r in room[5:]])
    assert segment_rooms(points, GRID).count == 1


def test_a_strip_is_not_a_room() -> None:
    """A long corridor one or two points wide (no point 0.5 m from the edge) joins the room it leads from."""
    room = ["########"] * 8
    strip = "#" * 2 + "#" * 30
    rows = [r + " " * len(strip) for r in room[:3]] + [room[0] + "##" + "#" * 30, room[0] + "  " + "#" * 30] \
        + [r + " " * len(strip) for r in room[5:]]
    seg = segment_rooms(_grid(rows), GRID)
    assert seg.count == 1


def test_distance_transform_and_candidates_on_a_bar() -> None:
    free = np.zeros((5, 7), dtype=bool)
    free[1:4, 1:6] = True  # a 3 x 5 block
    free[2, 6] = True  # a one-point spur
    distance = distance_transform(free)
    assert distance[2, 3] == pytest.approx(2.0) and distance[1, 1] == pytest.approx(1.0)
    assert distance[0, 0] == 0.0
    candidates = door_candidates(free)
    assert candidates[2, 6] and candidates.sum() == 1


def test_empty_and_tiny_inputs() -> None:
    assert segment_rooms(np.zeros((0, 2)), GRID).count == 0
    one = segment_rooms(np.array([[1.0, 1.0]]), GRID)
    assert one.count == 1 and one.labels.tolist() == [0]
    line = segment_rooms(np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0]]), GRID)  # all passage
    assert line.count == 1
    apart = segment_rooms(np.array([[0.0, 0.0], [2.0, 0.0]]), GRID)  # two unconnected points
    assert apart.count == 2 and apart.labels.tolist() == [0, 1]


def test_apartments_come_back_room_by_room() -> None:
    """3-4 room apartments from the four real room types: no segment spans two composed rooms, and the house has
    the segments its rooms have on their own (three real living rooms, FloorPlan201, 209 and 212, are two rooms on
    their own grid: a furniture-narrowed alcove or half) plus one segmented doorway per composed one."""
    from hsgon_local.world.houses import compose_houses

    rooms = four_room_types()
    alone = {name: segment_rooms(scene.reachable, scene.grid_size) for name, scene in rooms.items()}
    assert sorted(name for name, seg in alone.items() if seg.count != 1) == ["FloorPlan201", "FloorPlan209", "FloorPlan212"]
    check_room_by_room(compose_houses(list(rooms.values()), count=40, room_range=(3, 4), seed=7), rooms, alone)


def test_every_house_of_the_committed_v2_set_comes_back_room_by_room() -> None:
    """The same on every house of benchmarks/houses_v2.json.gz: each composed room is the segments it is on its own
    grid (one, or two for FloorPlan201/209/212: compared with the room's own segmentation, not with one)."""
    rooms = four_room_types()
    alone = {name: segment_rooms(scene.reachable, scene.grid_size) for name, scene in rooms.items()}
    houses = load_scenes(ROOT / "benchmarks" / "houses_v2.json.gz")
    assert len(houses) >= 100
    check_room_by_room(list(houses.values()), rooms, alone)


def four_room_types() -> SceneSet:
    from hsgon_local.world.scenes import ITHOR_LIVINGROOMS_BATHROOMS, ITHOR_SCENES

    return load_scenes(f"{ITHOR_SCENES},{ITHOR_LIVINGROOMS_BATHROOMS}")


def check_room_by_room(houses: list[Scene], rooms: SceneSet, alone: dict) -> None:
    for house in houses:
        seg, segments, passage = _segments_of_rooms(house, rooms)
        owner: dict[int, str] = {}
        for name, labels in segments.items():
            assert len(labels) == alone[name].count, f"{house.name}: {name} in segments {sorted(labels)}"
            for label in labels:
                assert owner.setdefault(label, name) == name, f"{house.name}: {name} and {owner[label]} share a segment"
        assert seg.count == sum(alone[name].count for name in segments), house.name
        own_doors = sum(len(alone[name].doorways) for name in segments)
        assert len(seg.doorways) == len(house.house.doorways) + own_doors, house.name  # type: ignore[union-attr]
        on_passage = [d for d in seg.doorways
                      if np.hypot(passage[:, 0] - d.point[0], passage[:, 1] - d.point[1]).min() < 1e-6]
        assert len(on_passage) == len(house.house.doorways), house.name  # type: ignore[union-attr]
