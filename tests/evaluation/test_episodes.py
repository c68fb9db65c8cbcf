"""The zero-shot episode set: deterministic generation, every rule checked against the scene data
independently of the generator, the committed episode file, and load_episodes' errors."""

from __future__ import annotations

import gzip
import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hsgon_local.cli import main
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import (
    DROP_REASONS,
    EPISODES_FORMAT,
    HOUSE_DROP_REASONS,
    TARGETS_PER_SCENE,
    VISIBILITY_INTRINSICS,
    EpisodeFileError,
    EpisodeKindError,
    episode_set_max_steps,
    generate_episodes,
    house_candidates,
    load_episodes,
    scene_candidates,
    target_room,
    write_episodes,
)
from hsgon_local.evaluation.runner import SCAN_HORIZON, SUCCESS_DISTANCE
from hsgon_local.types import Pose
from hsgon_local.types.vocabulary import STRUCTURAL_TYPES, is_detectable
from hsgon_local.world.houses import house_file_content, room_of_object, write_house_file
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import Scene, SceneObject, SceneSet, load_scenes

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "benchmarks" / "episodes_ithor_v1.json"
SUBSET = ("FloorPlan1", "FloorPlan2", "FloorPlan301", "FloorPlan302")  # two kitchens, two bedrooms
COMMITTED_CHECKED_SCENES = 5  # the first scenes of the scene file, compared with the committed file


def subset(scenes: SceneSet, names: tuple[str, ...] | list[str]) -> SceneSet:
    return SceneSet([scenes[n] for n in names], scenes.source)


@pytest.fixture(scope="module")
def subset_scenes(ithor_scenes: SceneSet) -> SceneSet:
    return subset(ithor_scenes, SUBSET)


@pytest.fixture(scope="module")
def candidates(subset_scenes: SceneSet) -> tuple[dict[str, list[str]], Counter[str]]:
    """Each scene's candidates and the rules' drop counts, computed once."""
    drops: Counter[str] = Counter()
    return {name: scene_candidates(scene, drops) for name, scene in subset_scenes.items()}, drops


@pytest.fixture(scope="module")
def generated(subset_scenes: SceneSet) -> dict[str, Any]:
    return generate_episodes(subset_scenes)


# ---------------------------------------------------------------- generation


def test_generation_is_deterministic(subset_scenes: SceneSet, generated: dict[str, Any]) -> None:
    again = generate_episodes(subset_scenes)
    assert again == generated
    assert json.dumps(again, sort_keys=True) == json.dumps(generated, sort_keys=True)
    assert generated["format"] == EPISODES_FORMAT
    assert generated["episodes"], "the subset should give some episodes"


def test_another_seed_draws_from_the_same_candidates(subset_scenes: SceneSet, generated: dict[str, Any],
                                                     candidates: tuple[dict[str, list[str]], Counter[str]]) -> None:
    other = generate_episodes(subset_scenes, seed=7, per_scene=2)
    assert other["summary"]["dropped"] == generated["summary"]["dropped"]  # the rules don't depend on the seed
    assert other["generator"]["seed"] == 7 and other["generator"]["targets_per_scene"] == 2
    assert max(Counter(e["scene"] for e in other["episodes"]).values()) <= 2
    for e in other["episodes"]:
        assert e["target"] in candidates[0][e["scene"]]


def _visible_from_some_reachable_point(scene: Scene, indices: list[int]) -> bool:
    """Independent check of rule 6: 4 yaws x 90 deg FOV at the scan horizon, nearest points first."""
    renderer = Renderer(scene, VISIBILITY_INTRINSICS)
    centres = np.array([scene.objects[i].aabb_center for i in indices])[:, [0, 2]]
    nearest = np.hypot(scene.reachable[:, None, 0] - centres[None, :, 0],
                       scene.reachable[:, None, 1] - centres[None, :, 1]).min(axis=1)
    for k in np.argsort(nearest):
        x, z = scene.reachable[k]
        for yaw in (0.0, 90.0, 180.0, 270.0):
            frame = renderer.render(Pose(float(x), scene.agent_start.y, float(z), yaw, SCAN_HORIZON))
            if np.isin(frame.instance, indices).any():
                return True
    return False


def test_every_episode_obeys_every_rule(subset_scenes: SceneSet, generated: dict[str, Any]) -> None:
    per_scene = Counter(e["scene"] for e in generated["episodes"])
    assert set(per_scene) <= set(SUBSET)
    assert max(per_scene.values()) <= TARGETS_PER_SCENE
    env = OfflineEnvironment(subset_scenes)
    ids = [e["episode_id"] for e in generated["episodes"]]
    assert len(ids) == len(set(ids))
    for e in generated["episodes"]:
        scene = subset_scenes[e["scene"]]
        target = e["target"]
        where = e["episode_id"]
        assert where == f"{scene.name}/{target}"
        assert target not in STRUCTURAL_TYPES, where
        assert not is_detectable(target), where
        instances = [i for i, o in enumerate(scene.objects) if o.type == target]
        assert instances, where
        hidden = Renderer(scene).hidden
        shown = [i for i in instances if i not in hidden]
        assert shown, f"{where}: every instance is shut inside a closed container"
        shown_xz = np.array([scene.objects[i].aabb_center for i in shown])[:, [0, 2]]
        gaps = np.hypot(scene.reachable[:, None, 0] - shown_xz[None, :, 0],
                        scene.reachable[:, None, 1] - shown_xz[None, :, 1])
        assert gaps.min() <= SUCCESS_DISTANCE, f"{where}: no reachable point within 1.2 m"
        # The start: the scene's default pose, farther than 1.2 m from EVERY instance (hidden ones too,
        # since run_episode's success test counts them), both as given and as snapped onto the grid.
        start = scene.agent_start
        assert e["start"] == {"x": start.x, "y": start.y, "z": start.z, "yaw": start.yaw}, where
        all_xz = np.array([scene.objects[i].aabb_center for i in instances])[:, [0, 2]]
        env.reset(scene.name, start)
        for sx, sz in (start.xz, env.pose.xz):
            assert np.hypot(all_xz[:, 0] - sx, all_xz[:, 1] - sz).min() > SUCCESS_DISTANCE, where
        assert _visible_from_some_reachable_point(scene, shown), f"{where}: invisible"
        pickupable = any(scene.objects[i].pickupable for i in instances)
        assert e["category"] == ("small/movable" if pickupable else "large/stationary"), where
        assert isinstance(e["seed"], int) and 0 <= e["seed"] < 2**32


def test_draw_takes_up_to_three_of_the_candidates(subset_scenes: SceneSet, generated: dict[str, Any],
                                                  candidates: tuple[dict[str, list[str]], Counter[str]]) -> None:
    for name, kept in candidates[0].items():
        assert kept == sorted(kept)
        chosen = [e["target"] for e in generated["episodes"] if e["scene"] == name]
        assert chosen == sorted(chosen)
        assert set(chosen) <= set(kept)
        assert len(chosen) == min(TARGETS_PER_SCENE, len(kept)), name


def test_summary_counts_add_up(subset_scenes: SceneSet, generated: dict[str, Any],
                               candidates: tuple[dict[str, list[str]], Counter[str]]) -> None:
    summary = generated["summary"]
    considered = sum(len(scene.types) for scene in subset_scenes.values())
    assert summary["types_considered"] == considered
    assert list(summary["dropped"]) == list(DROP_REASONS)
    kept = sum(len(c) for c in candidates[0].values())
    drops = candidates[1]
    assert considered == kept + sum(summary["dropped"].values())
    assert dict(drops) == {k: v for k, v in summary["dropped"].items() if v}
    # the first two rules need no rendering: count them straight from the scene data
    types = [t for scene in subset_scenes.values() for t in scene.types]
    assert summary["dropped"]["structural"] == sum(t in STRUCTURAL_TYPES for t in types)
    assert summary["dropped"]["detectable"] == sum(t not in STRUCTURAL_TYPES and is_detectable(t) for t in types)
    assert summary["scenes"] == len(SUBSET)
    assert summary["episodes"] == len(generated["episodes"])
    assert summary["by_category"] == dict(sorted(Counter(e["category"] for e in generated["episodes"]).items()))
    assert generated["scenes_source"] == Path(subset_scenes.source).name


def test_committed_file_matches_a_fresh_generation(ithor_scenes: SceneSet) -> None:
    committed = json.loads(COMMITTED.read_text())
    assert committed["format"] == EPISODES_FORMAT
    names = list(ithor_scenes)[:COMMITTED_CHECKED_SCENES]
    fresh = generate_episodes(subset(ithor_scenes, names), seed=committed["generator"]["seed"],
                              per_scene=committed["generator"]["targets_per_scene"])
    assert fresh["generator"] == committed["generator"]
    assert fresh["scenes_source"] == committed["scenes_source"]
    assert fresh["episodes"] == [e for e in committed["episodes"] if e["scene"] in names]
    # whole-file summary facts that need no rendering
    summary = committed["summary"]
    assert summary["scenes"] == len(ithor_scenes)
    assert summary["episodes"] == len(committed["episodes"])
    assert summary["by_category"] == dict(sorted(Counter(e["category"] for e in committed["episodes"]).items()))
    types = [t for scene in ithor_scenes.values() for t in scene.types]
    assert summary["types_considered"] == len(types)
    assert summary["dropped"]["structural"] == sum(t in STRUCTURAL_TYPES for t in types)
    assert summary["dropped"]["detectable"] == sum(t not in STRUCTURAL_TYPES and is_detectable(t) for t in types)
    assert max(Counter(e["scene"] for e in committed["episodes"]).values()) <= TARGETS_PER_SCENE
    assert {e["scene"] for e in committed["episodes"]} <= set(ithor_scenes)
    assert all(not is_detectable(e["target"]) and e["target"] not in STRUCTURAL_TYPES for e in committed["episodes"])


def test_cli_episodes_writes_the_generated_file(ithor_path: Path, ithor_scenes: SceneSet, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    with gzip.open(ithor_path, "rt", encoding="utf-8") as handle:
        raw = json.load(handle)
    raw["scenes"] = [s for s in raw["scenes"] if s["scene"] in ("FloorPlan1", "FloorPlan301")]
    small = tmp_path / "two_scenes.json"
    small.write_text(json.dumps(raw))
    out = tmp_path / "episodes.json"
    assert main(["benchmark", "episodes", "--scenes", str(small), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    content = json.loads(out.read_text())
    assert summary == content["summary"]
    expected = generate_episodes(SceneSet([ithor_scenes["FloorPlan1"], ithor_scenes["FloorPlan301"]], str(small)))
    assert content == expected


# ---------------------------------------------------------------- a hidden instance next to the start


def _box(object_id: str, kind: str, centre: tuple[float, float, float], size: tuple[float, float, float],
         **flags: Any) -> SceneObject:
    return SceneObject(id=object_id, type=kind, position=centre, rotation=(0.0, 0.0, 0.0), aabb_center=centre,
                       aabb_size=size, **flags)


def _egg_scene(hidden_egg_near_start: bool) -> Scene:
    """A 6 m room: an Egg on the floor far from the start, and optionally a closed Fridge 1 m from
    the start holding a second Egg."""
    objects = [_box("Egg|far", "Egg", (5.0, 0.05, 5.0), (0.06, 0.08, 0.06), pickupable=True)]
    if hidden_egg_near_start:
        objects += [
            _box("Fridge|1", "Fridge", (1.0, 0.9, 2.0), (0.7, 1.8, 0.7), receptacle=True, openable=True),
            _box("Egg|in", "Egg", (1.0, 0.9, 2.0), (0.06, 0.08, 0.06), pickupable=True,
                 parent_receptacles=("Fridge|1",)),
        ]
    axis = np.arange(0.5, 5.51, 0.25)
    reachable = np.array([(x, z) for x in axis for z in axis if not (0.6 < x < 1.4 and 1.6 < z < 2.4)])
    return Scene("Synthetic", "Kitchen", tuple(objects), reachable, 0.25, (0.0, 0.0, 0.0), (6.0, 3.0, 6.0),
                 Pose(1.0, 0.9, 1.0, 0.0, 0.0))


def test_synthetic_far_egg_passes_every_rule() -> None:
    drops: Counter[str] = Counter()
    assert scene_candidates(_egg_scene(False), drops) == ["Egg"]
    assert not drops


def test_hidden_instance_near_the_start_drops_the_target() -> None:
    scene = _egg_scene(True)
    assert Renderer(scene).hidden == frozenset({2})
    drops: Counter[str] = Counter()
    assert "Egg" not in scene_candidates(scene, drops)
    assert drops["too close to start"] == 1


# ---------------------------------------------------------------- load_episodes


def test_load_round_trip(generated: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "sub" / "episodes.json"
    write_episodes(generated, path)
    specs = load_episodes(path)
    assert len(specs) == len(generated["episodes"])
    for spec, entry in zip(specs, generated["episodes"], strict=True):
        assert (spec.scene, spec.target, spec.episode_id, spec.category, spec.seed) == (
            entry["scene"], entry["target"], entry["episode_id"], entry["category"], entry["seed"])
        assert spec.start is not None
        assert (spec.start.x, spec.start.y, spec.start.z, spec.start.yaw) == tuple(
            entry["start"][k] for k in ("x", "y", "z", "yaw"))


def test_load_committed_file() -> None:
    specs = load_episodes(COMMITTED)
    content = json.loads(COMMITTED.read_text())
    assert len(specs) == len(content["episodes"]) == content["summary"]["episodes"]
    assert [s.episode_id for s in specs] == [e["episode_id"] for e in content["episodes"]]


def _good_content() -> dict[str, Any]:
    def start() -> dict[str, float]:
        return {"x": -1.0, "y": 0.9, "z": 1.0, "yaw": 90.0}

    return {"format": EPISODES_FORMAT, "episodes": [
        {"episode_id": "A/Egg", "scene": "A", "target": "Egg", "category": "small/movable", "start": start(),
         "seed": 1},
        {"episode_id": "A/Bread", "scene": "A", "target": "Bread", "category": "small/movable", "start": start(),
         "seed": 2},
    ]}


def _expect_error(path: Path, *fragments: str) -> None:
    with pytest.raises(EpisodeFileError) as info:
        load_episodes(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "episodes.json"
    _expect_error(path, "no such episode file")

    path.write_text("")
    _expect_error(path, "not valid JSON")
    path.write_text('{"format": "hsgon_episodes/v1", "episodes": [')
    _expect_error(path, "not valid JSON")

    for bad_format in ({"format": "hsgon_episodes/v0", "episodes": _good_content()["episodes"]},
                       {"episodes": _good_content()["episodes"]}, [1, 2], "text"):
        path.write_text(json.dumps(bad_format))
        _expect_error(path, "format")

    for empty in ({"format": EPISODES_FORMAT, "episodes": []}, {"format": EPISODES_FORMAT}):
        path.write_text(json.dumps(empty))
        _expect_error(path, "no episodes")

    for field in ("scene", "target", "episode_id", "start"):
        content = _good_content()
        del content["episodes"][1][field]
        path.write_text(json.dumps(content))
        _expect_error(path, "episodes[1]", field)

    content = _good_content()
    del content["episodes"][0]["start"]["yaw"]
    path.write_text(json.dumps(content))
    _expect_error(path, "episodes[0]")

    content = _good_content()
    content["episodes"][1]["start"]["x"] = "west"
    path.write_text(json.dumps(content))
    _expect_error(path, "episodes[1]")

    content = _good_content()
    content["episodes"][0] = "A/Egg"
    path.write_text(json.dumps(content))
    _expect_error(path, "episodes[0]")

    path.write_text(json.dumps(_good_content()))
    assert [s.target for s in load_episodes(path)] == ["Egg", "Bread"]


def test_load_binary_file_is_an_episode_file_error(tmp_path: Path) -> None:
    path = tmp_path / "episodes.json.gz"
    path.write_bytes(gzip.compress(json.dumps(_good_content()).encode()))
    _expect_error(path)


# ---------------------------------------------------------------- houses (--kind house)

HOUSES = ROOT / "benchmarks" / "houses_v1.json.gz"
HOUSE_EPISODES = ROOT / "benchmarks" / "episodes_houses_v1.json"
HOUSE_CHECKED_SCENES = 4  # the first houses of the house file, regenerated and compared with the committed file


@pytest.fixture(scope="module")
def houses() -> SceneSet:
    return load_scenes(HOUSES)


def test_committed_house_set_follows_the_house_rules(houses: SceneSet) -> None:
    content = json.loads(HOUSE_EPISODES.read_text())
    assert content["protocol"] == {"kind": "house", "max_steps": 10}
    assert episode_set_max_steps(HOUSE_EPISODES) == 10
    assert content["generator"]["rules"] == list(HOUSE_DROP_REASONS)
    assert content["scenes_source"] == HOUSES.name
    episodes = content["episodes"]
    assert len(episodes) >= 300 and content["summary"]["episodes"] == len(episodes)
    assert content["summary"]["scenes"] == len(houses)
    for e in episodes:
        house = houses[e["scene"]]
        layout = house.house
        assert layout is not None
        rooms = {r.name: r for r in layout.rooms}
        assert e["target_room"] in rooms and e["start_room"] in rooms and e["target_room"] != e["start_room"]
        instances = house.objects_of_type(e["target"])
        assert instances and {room_of_object(house, o) for o in instances} == {e["target_room"]}, e["episode_id"]
        start = rooms[e["start_room"]].start
        assert e["start"] == {"x": start.x, "y": start.y, "z": start.z, "yaw": start.yaw}
        assert layout.room_at(start.x, start.z).name == e["start_room"]
        assert target_room(house, e["target"]) == e["target_room"]
        assert e["target"] not in STRUCTURAL_TYPES and not is_detectable(e["target"])
        xz = np.array([o.aabb_center for o in instances])[:, [0, 2]]
        assert np.hypot(xz[:, 0] - start.x, xz[:, 1] - start.z).min() > SUCCESS_DISTANCE
    assert len(load_episodes(HOUSE_EPISODES)) == len(episodes)


def test_committed_house_set_matches_a_fresh_generation(houses: SceneSet) -> None:
    committed = json.loads(HOUSE_EPISODES.read_text())
    names = list(houses)[:HOUSE_CHECKED_SCENES]
    fresh = generate_episodes(subset(houses, names), seed=committed["generator"]["seed"],
                              per_scene=committed["generator"]["targets_per_scene"], kind="house")
    assert fresh["generator"] == committed["generator"] and fresh["protocol"] == committed["protocol"]
    assert fresh["episodes"] == [e for e in committed["episodes"] if e["scene"] in names]
    assert generate_episodes(subset(houses, names), kind="house") == fresh  # deterministic


def test_a_target_in_two_rooms_is_dropped(houses: SceneSet) -> None:
    house = houses["House000"]
    drops: Counter[str] = Counter()
    kept = house_candidates(house, drops, seed=1)
    in_two = [t for t in house.types if len({room_of_object(house, o) for o in house.objects_of_type(t)}) > 1
              and t not in STRUCTURAL_TYPES and not is_detectable(t)]
    assert in_two, "House000 should share some type between its rooms"
    assert drops["in several rooms"] == len(in_two)
    assert not {t for t, *_ in kept} & set(in_two)


def test_room_sets_record_their_protocol_and_skip_houses(subset_scenes: SceneSet, houses: SceneSet,
                                                         generated: dict[str, Any]) -> None:
    assert generated["protocol"] == {"kind": "room", "max_steps": 5}
    assert episode_set_max_steps(COMMITTED) == 5  # written before the field existed: rooms' 5
    mixed = SceneSet([subset_scenes["FloorPlan1"], houses["House000"]], "mixed.json")
    rooms_only = generate_episodes(mixed)
    assert {e["scene"] for e in rooms_only["episodes"]} == {"FloorPlan1"} and rooms_only["summary"]["scenes"] == 1
    with pytest.raises(EpisodeKindError, match="--kind house"):
        generate_episodes(subset_scenes, kind="house")
    with pytest.raises(EpisodeKindError, match="--kind"):
        generate_episodes(subset_scenes, kind="flat")


def test_bad_protocol_field_is_an_episode_file_error(tmp_path: Path) -> None:
    path = tmp_path / "episodes.json"
    for steps in (0, 101, "ten", True, None):
        path.write_text(json.dumps({**_good_content(), "protocol": {"kind": "house", "max_steps": steps}}))
        with pytest.raises(EpisodeFileError, match="protocol.max_steps"):
            episode_set_max_steps(path)


@pytest.mark.parametrize(("args", "named"), [
    (["--kind", "flat"], "--kind"),
    (["--kind", "house"], "--kind house"),  # the built-in scenes hold no houses
    (["--per-scene", "0"], "--per-scene"),
    (["--per-scene", "-2"], "--per-scene"),
])
def test_cli_episodes_bad_options_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str],
                                         named: str) -> None:
    out = tmp_path / "episodes.json"
    assert main(["benchmark", "episodes", "--out", str(out), *args]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()
    assert main(["benchmark", "episodes", "--out", str(tmp_path), "--kind", "house", "--scenes", str(HOUSES)]) == 2
    assert "--out" in capsys.readouterr().err


def test_cli_house_episodes(tmp_path: Path, houses: SceneSet, capsys: pytest.CaptureFixture[str]) -> None:
    small = tmp_path / "two_houses.json.gz"
    write_house_file(house_file_content([houses["House000"], houses["House001"]], {"seed": 2024}), small)
    out = tmp_path / "episodes.json"
    assert main(["benchmark", "episodes", "--kind", "house", "--scenes", str(small), "--out", str(out), "--json"]) == 0
    content = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == content["summary"]
    committed = json.loads(HOUSE_EPISODES.read_text())
    assert content["episodes"] == [e for e in committed["episodes"] if e["scene"] in ("House000", "House001")]


# ---------------------------------------------------------------- doorway starts (--kind house --starts doorway)

DOORWAY_HOUSES = 6  # 3-4 room apartments from the four real room types, composed here


@pytest.fixture(scope="module")
def apartments() -> SceneSet:
    from hsgon_local.world.houses import compose_houses
    from hsgon_local.world.scenes import ITHOR_LIVINGROOMS_BATHROOMS, ITHOR_SCENES

    rooms = load_scenes(f"{ITHOR_SCENES},{ITHOR_LIVINGROOMS_BATHROOMS}")
    return SceneSet(compose_houses(list(rooms.values()), count=DOORWAY_HOUSES, room_range=(3, 4), seed=7), "flats")


@pytest.fixture(scope="module")
def doorway_set(apartments: SceneSet) -> dict[str, Any]:
    return generate_episodes(apartments, seed=1, kind="house", starts="doorway")


def test_every_doorway_episode_passes_its_filters_rechecked(apartments: SceneSet, doorway_set: dict[str, Any]) -> None:
    episodes = doorway_set["episodes"]
    assert len(episodes) >= 2 * DOORWAY_HOUSES and len(episodes) == doorway_set["summary"]["episodes"]
    for e in episodes:
        recheck_doorway_episode(apartments[e["scene"]], e, render=True)


def recheck_doorway_episode(house: Scene, e: dict[str, Any], render: bool) -> None:
    """Every filter of a doorway episode, from the built house (``render``: the start scan too, a fresh renderer)."""
    from hsgon_local.evaluation.episodes import DOOR_START_RANGE, MIN_WORKSPACE_PIXELS, other_room_workspaces

    layout = house.house
    assert layout is not None
    instances = house.objects_of_type(e["target"])
    assert instances and {room_of_object(house, o) for o in instances} == {e["target_room"]}, e["episode_id"]
    assert e["target"] not in STRUCTURAL_TYPES and not is_detectable(e["target"])
    start = e["start"]
    x, z, yaw = start["x"], start["z"], start["yaw"]
    assert layout.room_at(x, z).name == e["start_room"] != e["target_room"]  # another room
    assert np.hypot(house.reachable[:, 0] - x, house.reachable[:, 1] - z).min() < 1e-6  # on the grid
    # 0.75-1.75 m from a doorway of the start room, facing its centre
    door = next(d for d in layout.doorways if tuple(d.center) == tuple(e["start_doorway"]))
    assert e["start_room"] in door.rooms
    gap = math.hypot(door.center[0] - x, door.center[1] - z)
    assert DOOR_START_RANGE[0] - 1e-9 <= gap <= DOOR_START_RANGE[1] + 1e-9, e["episode_id"]
    bearing = math.degrees(math.atan2(door.center[0] - x, door.center[1] - z)) % 360.0
    assert abs((yaw - bearing + 180.0) % 360.0 - 180.0) < 0.01, e["episode_id"]
    xz = np.array([o.aabb_center for o in instances])[:, [0, 2]]
    assert np.hypot(xz[:, 0] - x, xz[:, 1] - z).min() > SUCCESS_DISTANCE
    if not render:
        return
    # the start scan (a fresh renderer): no target pixel, a workspace of another room through the door
    renderer = Renderer(house, VISIBILITY_INTRINSICS)
    seen: Counter[int] = Counter()
    for k in range(4):
        seen.update(renderer.visible_pixel_counts(Pose(x, start["y"], z, (yaw + 90.0 * k) % 360.0, SCAN_HORIZON)))
    wanted = {i for i, o in enumerate(house.objects) if o.type == e["target"]}
    assert not wanted & seen.keys(), e["episode_id"]
    assert any(seen.get(i, 0) >= MIN_WORKSPACE_PIXELS for i in other_room_workspaces(house, e["start_room"]))


def test_a_start_faces_a_doorway_within_the_stated_distance(apartments: SceneSet) -> None:
    from hsgon_local.evaluation.episodes import DOOR_START_RANGE, doorway_starts

    house = next(iter(apartments.values()))
    assert house.house is not None
    for room in house.house.rooms:
        starts = doorway_starts(house, room.name)
        assert starts, room.name  # every room has a doorway, so starts before it
        for pose, (cx, cz) in starts:
            assert house.house.room_at(pose.x, pose.z).name == room.name
            assert DOOR_START_RANGE[0] - 1e-9 <= math.hypot(cx - pose.x, cz - pose.z) <= DOOR_START_RANGE[1] + 1e-9
            # facing it: half a metre along the yaw (yaw 0 looks +z, 90 +x) comes half a metre closer to the door
            ahead = (pose.x + 0.5 * math.sin(math.radians(pose.yaw)), pose.z + 0.5 * math.cos(math.radians(pose.yaw)))
            assert abs(math.hypot(cx - ahead[0], cz - ahead[1]) - (math.hypot(cx - pose.x, cz - pose.z) - 0.5)) < 1e-4


def test_doorway_sets_record_their_rules_and_v1_stays(doorway_set: dict[str, Any], apartments: SceneSet) -> None:
    from hsgon_local.evaluation.episodes import DOORWAY_DROP_REASONS

    generator = doorway_set["generator"]
    assert generator["starts"] == "doorway" and generator["rules"] == list(DOORWAY_DROP_REASONS)
    assert list(doorway_set["summary"]["dropped"]) == list(DOORWAY_DROP_REASONS)
    assert doorway_set["protocol"] == {"kind": "house", "max_steps": 10}
    v1 = generate_episodes(SceneSet([next(iter(apartments.values()))], "one"), seed=1, kind="house")
    assert "starts" not in v1["generator"] and all("start_doorway" not in e for e in v1["episodes"])
    with pytest.raises(EpisodeKindError, match="--starts"):
        generate_episodes(apartments, kind="room", starts="doorway")
    with pytest.raises(EpisodeKindError, match="--starts"):
        generate_episodes(apartments, kind="house", starts="hall")


@pytest.mark.parametrize("argv, needle", [(["--starts", "doorway"], "--starts doorway: only house"),
                                          (["--kind", "house", "--starts", "hall"], "--starts 'hall'")])
def test_cli_starts_option_is_checked(argv: list[str], needle: str, tmp_path: Path, capsys) -> None:
    assert main(["benchmark", "episodes", "--out", str(tmp_path / "e.json"), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


# ---------------------------------------------------------------- the committed house set v2 (doorway starts)

HOUSES_V2 = ROOT / "benchmarks" / "houses_v2.json.gz"
EPISODES_V2 = ROOT / "benchmarks" / "episodes_houses_v2.json"
V2_RENDER_EVERY = 10  # the start scans of every 10th episode are rendered again (all of them take minutes)


@pytest.fixture(scope="module")
def houses_v2() -> SceneSet:
    return load_scenes(HOUSES_V2)


def test_committed_v2_set_is_the_frozen_protocol_with_every_filter_rechecked(houses_v2: SceneSet) -> None:
    from hsgon_local.evaluation.episodes import DOORWAY_DROP_REASONS, episode_set_map

    content = json.loads(EPISODES_V2.read_text())
    assert content["protocol"] == {"kind": "house", "max_steps": 10}  # docs/protocol.md, "The house protocol"
    assert episode_set_map(EPISODES_V2) == "observed" and episode_set_max_steps(EPISODES_V2) == 10
    generator = content["generator"]
    assert generator["starts"] == "doorway" and generator["seed"] == 2025
    assert generator["rules"] == list(DOORWAY_DROP_REASONS)
    assert content["scenes_source"] == HOUSES_V2.name
    episodes = content["episodes"]
    assert len(houses_v2) >= 100 and len(episodes) >= 300 and content["summary"]["episodes"] == len(episodes)
    for n, e in enumerate(episodes):  # the geometry of every episode; the start scan of every 10th
        recheck_doorway_episode(houses_v2[e["scene"]], e, render=n % V2_RENDER_EVERY == 0)
    assert len(load_episodes(EPISODES_V2)) == len(episodes)


def test_committed_v2_set_matches_a_fresh_generation(houses_v2: SceneSet) -> None:
    committed = json.loads(EPISODES_V2.read_text())
    names = list(houses_v2)[:2]
    fresh = generate_episodes(subset(houses_v2, names), seed=committed["generator"]["seed"],
                              per_scene=committed["generator"]["targets_per_scene"], kind="house", starts="doorway")
    assert fresh["generator"] == committed["generator"] and fresh["protocol"] == committed["protocol"]
    assert fresh["episodes"] == [e for e in committed["episodes"] if e["scene"] in names]
