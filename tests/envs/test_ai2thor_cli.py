"""``hsgon episode --env ai2thor --thor-attach``: the command a user types, through the real ai2thor
Controller, answered by our fake Unity peer on loopback (no Unity)."""

from __future__ import annotations

import json

import pytest
from conftest import skip_or_fail
from fake_unity import FakeUnity, free_port, load_rooms

from hsgon_local.cli import EXIT_BAD_INPUT, main


@pytest.fixture(scope="module")
def rooms(ithor_path, ithor_scenes):
    try:
        import ai2thor.controller  # noqa: F401
    except ImportError as exc:
        skip_or_fail(f"ai2thor is not installed ({exc}): pip install 'hsgon-local[ai2thor]'")
    return load_rooms(ithor_path, ithor_scenes, ["FloorPlan301"])


def test_an_episode_through_the_cli_in_attach_mode(rooms, tmp_path, capsys) -> None:
    port = free_port()
    peer = FakeUnity(rooms, port, 64, 64).start()
    out = tmp_path / "episode.json"
    code = main(["episode", "--scene", "FloorPlan301", "--target", "Laptop", "--env", "ai2thor", "--thor-attach",
                 "--thor-port", str(port), "--thor-timeout", "30", "--width", "64", "--height", "64",
                 "--out", str(out)])
    captured = capsys.readouterr()
    peer.join(20)
    assert code == 0, captured.err
    assert peer.stopped.is_set() and not peer.errors, peer.errors  # the CLI let the simulator go
    record = json.loads(out.read_text())
    assert record["provenance"]["config"]["environment"]["type"] == "ai2thor"
    assert record["provenance"]["config"]["environment"]["thor_attach"] is True
    assert record["queries"]["frames"] >= 12 and record["num_steps"] >= 1
    sent = [a["action"] for a in peer.actions]
    assert "TeleportFull" in sent and "RotateRight" in sent and "GetReachablePositions" in sent
    assert "Looking for Laptop in FloorPlan301" in captured.out


def test_thor_options_without_the_ai2thor_environment_are_refused(capsys) -> None:
    assert main(["episode", "--scene", "FloorPlan301", "--target", "Laptop", "--thor-port", "9000"]) == EXIT_BAD_INPUT
    assert "--thor-port only applies when --env ai2thor" in capsys.readouterr().err
