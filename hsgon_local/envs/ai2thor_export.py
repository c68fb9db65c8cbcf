"""Scene export from a live AI2-THOR: our scene file (``ithor_offline_scenes/v1``) written from the simulator.

For each iTHOR room or ProcTHOR house it records what the controller reports at the scene's default
state: every object with its boxes and parent receptacles, every position ``GetReachablePositions``
returns (the loader keeps the largest connected part, as for the shipped file), the agent's start
and the scene bounds. The file loads back through ``hsgon_local.world.scenes.load_scenes`` unchanged.

It refuses to write half a file: the output path and every house are checked before the simulator
starts, and the file appears (atomically) only when every scene was read.
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hsgon_local.envs.ai2thor import Ai2ThorEnvironment, Ai2ThorError
from hsgon_local.types.files import write_atomic
from hsgon_local.world.scenes import SCENES_FORMAT, scene_to_json


def check_output_path(path: Path) -> Path:
    """A writable ``.json`` or ``.json.gz`` file path in an existing folder (checked before any work)."""
    if not (path.name.endswith(".json") or path.name.endswith(".json.gz")):
        raise Ai2ThorError(f"--out {path}: the scene file must end in .json or .json.gz")
    if path.is_dir():
        raise Ai2ThorError(f"--out {path}: is a folder; give a file name ending in .json.gz")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise Ai2ThorError(f"--out {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise Ai2ThorError(f"--out {path}: not writable")
    return path


HOUSE_LIMIT_BYTES = 256 * 1024 * 1024  # unpacked; a ProcTHOR house is about 1 MB


def read_house(path: Path) -> dict[str, Any]:
    """A ProcTHOR house (the JSON dict ``controller.reset(house)`` takes), minimally checked."""
    from hsgon_local.types.files import UserFileError, read_user_json

    if not path.exists():
        raise Ai2ThorError(f"--house {path}: no such file")
    try:
        house = read_user_json(path, HOUSE_LIMIT_BYTES, "--house")
    except UserFileError as exc:
        raise Ai2ThorError(str(exc)) from None
    if not isinstance(house, dict):
        raise Ai2ThorError(f"--house {path}: expected a ProcTHOR house object, got {type(house).__name__}")
    missing = [key for key in ("rooms", "objects") if not isinstance(house.get(key), list)]
    if missing:
        raise Ai2ThorError(f"--house {path}: not a ProcTHOR house (no {' or '.join(repr(k) for k in missing)} list)")
    return house


def house_name(path: Path) -> str:
    """The scene name a house is exported under: its file name without .json/.json.gz."""
    name = path.name
    for suffix in (".gz", ".json"):
        name = name.removesuffix(suffix)
    return name or "house"


def export_scenes(env: Ai2ThorEnvironment, names: Sequence[str]) -> dict[str, Any]:
    """Read each scene from the live simulator; the whole scene file as a dict."""
    if len(set(names)) != len(names):
        raise Ai2ThorError("each scene can be exported once: drop the repeated names")
    scenes = [_export_one(env, name) for name in names]
    return {
        "format": SCENES_FORMAT,
        "description": "exported from a live AI2-THOR by `hsgon scenes export --from-ai2thor`",
        "scenes": scenes,
    }


def _export_one(env: Ai2ThorEnvironment, name: str) -> dict[str, Any]:
    scene = env.load(name)
    record = scene_to_json(scene)
    # Every point the simulator reported, not only the largest component: the loader picks it (and
    # says so), exactly as for the shipped iTHOR file.
    record["reachable_positions"] = [[float(p["x"]), float(p["z"])] for p in env.reported_reachable]
    record["agent_start"]["standing"] = True
    record["source_objects"] = "live AI2-THOR controller: event.metadata after reset(scene)"
    record["from_house"] = name in env.houses
    return record


def write_scene_file(data: dict[str, Any], path: Path) -> None:
    """Write atomically: a failed run leaves any earlier file untouched."""
    payload = json.dumps(data, indent=None, separators=(",", ":"), sort_keys=False).encode("utf-8")
    write_atomic(path, gzip.compress(payload, mtime=0) if path.name.endswith(".gz") else payload)
