"""``hsgon scenes export --from-ai2thor``: against our fake Unity peer through the real ai2thor
Controller (attach mode), the exported file loads and equals the source scenes; bad input is exit 2
with the option named, before anything connects."""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "envs"))  # the fake Unity peer lives beside the env tests
from fake_unity import FakeUnity, free_port, load_rooms  # noqa: E402

from hsgon_local.cli import main  # noqa: E402
from hsgon_local.world.scenes import load_scenes  # noqa: E402

ROOMS = ["FloorPlan1", "FloorPlan301"]


@pytest.fixture(scope="module")
def rooms(ithor_path, ithor_scenes):
    return load_rooms(ithor_path, ithor_scenes, ROOMS)


@pytest.fixture
def peer(thor, rooms):
    unity = FakeUnity(rooms, free_port(), 64, 64).start()
    yield unity
    unity.join(10)
    assert unity.stopped.is_set() and not unity.errors, unity.errors


def attach(peer: FakeUnity) -> list[str]:
    return ["--thor-attach", "--thor-port", str(peer.port), "--thor-timeout", "30"]


def assert_same_scene(exported, source) -> None:
    assert exported.objects == source.objects  # ids, types, poses, boxes, parents, flags
    np.testing.assert_array_equal(exported.reachable, source.reachable)
    assert exported.agent_start == source.agent_start and exported.grid_size == source.grid_size
    assert (exported.bounds_min, exported.bounds_max) == (source.bounds_min, source.bounds_max)
    assert exported.room_type == source.room_type
    assert [exported.furniture_parent(o) for o in exported.objects] == [source.furniture_parent(o) for o in source.objects]


def test_export_writes_a_file_that_loads_and_equals_the_source(peer, ithor_scenes, tmp_path, capsys):
    out = tmp_path / "live.json.gz"
    assert main(["scenes", "export", "--from-ai2thor", *ROOMS, "--out", str(out), *attach(peer), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [row["scene"] for row in report["scenes"]] == ROOMS and report["out"] == str(out)
    exported = load_scenes(out)
    assert list(exported) == ROOMS
    for name in ROOMS:
        assert_same_scene(exported[name], ithor_scenes[name])
    resets = [a["sceneName"] for a in peer.actions if a["action"] == "Reset"]
    assert resets == [f"{name}_physics" for name in ROOMS]
    assert "ChangeFOV" not in {a["action"] for a in peer.actions}


def test_export_of_a_procthor_house_sends_it_to_create_house(peer, ithor_scenes, tmp_path, capsys):
    # the peer has no ProcTHOR: the test house names the iTHOR room that stands in for the built house
    house = {"rooms": [{"id": "room|1", "roomType": "Bedroom"}], "objects": [], "walls": [], "_fake_scene": "FloorPlan301"}
    house_file = tmp_path / "house_7.json"
    house_file.write_text(json.dumps(house))
    out = tmp_path / "house.json"
    assert main(["scenes", "export", "--house", str(house_file), "--out", str(out), *attach(peer)]) == 0
    assert "wrote 1 scene(s)" in capsys.readouterr().out
    created = [a for a in peer.actions if a["action"] == "CreateHouse"]
    assert len(created) == 1 and created[0]["house"] == house
    assert [a["sceneName"] for a in peer.actions if a["action"] == "Reset"] == ["Procedural"]
    exported = load_scenes(out)["house_7"]
    assert exported.objects == ithor_scenes["FloorPlan301"].objects
    assert json.loads(out.read_text())["scenes"][0]["from_house"] is True


def test_a_failed_export_leaves_an_earlier_file_untouched(peer, tmp_path, capsys):
    out = tmp_path / "scenes.json.gz"
    out.write_bytes(gzip.compress(b"earlier"))
    assert main(["scenes", "export", "--from-ai2thor", "FloorPlan1", "FloorPlan999", "--out", str(out), *attach(peer)]) == 2
    assert "FloorPlan999_physics' not contained in build" in capsys.readouterr().err
    assert gzip.decompress(out.read_bytes()) == b"earlier" and list(tmp_path.iterdir()) == [out]


@pytest.mark.parametrize("argv,needle", [
    ([], "nothing to export"),
    (["--from-ai2thor", "Floor Plan 1"], "--from-ai2thor 'Floor Plan 1'"),
    (["--from-ai2thor", "FloorPlan1", "FloorPlan1"], "exported once"),
    (["--from-ai2thor", "FloorPlan1", "--thor-port", "70000"], "--thor-port"),
    (["--from-ai2thor", "FloorPlan1", "--thor-platform", "Amiga"], "--thor-platform 'Amiga'"),
    (["--from-ai2thor", "FloorPlan1", "--thor-build", "no-such-build"], "--thor-build 'no-such-build'"),
    (["--from-ai2thor", "FloorPlan1", "--thor-attach", "--thor-build", "0" * 40], "--thor-attach"),
    (["--from-ai2thor", "FloorPlan1", "--thor-timeout", "0"], "--thor-timeout"),
])
def test_bad_options_are_exit_2_naming_the_option(argv, needle, tmp_path, capsys):
    assert main(["scenes", "export", *argv, "--out", str(tmp_path / "x.json.gz")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not (tmp_path / "x.json.gz").exists()


@pytest.mark.parametrize("out,needle", [
    ("scenes.txt", "must end in .json or .json.gz"),
    ("missing/scenes.json.gz", "does not exist"),
    (".", "is a folder"),
])
def test_bad_output_paths_are_refused_before_any_work(out, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "dir.json").mkdir()
    target = "dir.json" if out == "." else out
    # --thor-attach to a port nobody serves: were the path checked late, this would wait for Unity
    argv = ["scenes", "export", "--from-ai2thor", "FloorPlan1", "--out", target, "--thor-attach",
            "--thor-port", str(free_port()), "--thor-timeout", "30"]
    assert main(argv) == 2
    assert (needle if out != "." else "is a folder") in capsys.readouterr().err


@pytest.mark.parametrize("content,needle", [
    (None, "no such file"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a ProcTHOR house object"),
    ('{"rooms": []}', "no 'objects' list"),
])
def test_bad_house_files_name_the_option(content, needle, tmp_path, capsys):
    house = tmp_path / "house.json"
    if content is not None:
        house.write_text(content)
    assert main(["scenes", "export", "--house", str(house), "--out", str(tmp_path / "x.json"), "--thor-attach",
                 "--thor-port", str(free_port()), "--thor-timeout", "30"]) == 2
    err = capsys.readouterr().err
    assert f"--house {house}" in err and needle in err


def test_nobody_attached_is_exit_2_naming_the_port(thor, tmp_path, capsys):
    port = free_port()
    argv = ["scenes", "export", "--from-ai2thor", "FloorPlan1", "--out", str(tmp_path / "x.json.gz"), "--thor-attach",
            "--thor-port", str(port), "--thor-timeout", "1"]
    assert main(argv) == 2
    assert f"no Unity connected to 127.0.0.1:{port}" in capsys.readouterr().err


def test_no_build_to_download_is_exit_2_naming_the_way_out(thor, tmp_path, capsys):
    """The real ai2thor build lookup (a commit with no build: the same answer with or without network)."""
    argv = ["scenes", "export", "--from-ai2thor", "FloorPlan1", "--out", str(tmp_path / "x.json.gz"),
            "--thor-build", "0" * 40, "--thor-platform", "CloudRendering"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "no AI2-THOR Unity build" in err and "--thor-build" in err and "--thor-attach" in err
    assert not (tmp_path / "x.json.gz").exists()
