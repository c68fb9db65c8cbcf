"""The zero-shot episode set (docs/protocol.md section 2, "Episode filters"), generated from a scene file.

Rules, in the order they are applied to each (scene, object type):
1. structural types (walls, counters, cabinets, ...) are not targets;
2. detectable types (AI2-THOR types a COCO-80 detector can name) are the detector's
   vocabulary, so they are not zero-shot targets;
3. every instance shut inside a closed container -> dropped ("inside closed container");
4. no reachable grid point within 1.2 m of any instance -> dropped ("unreachable");
5. the start already within 1.2 m of an instance -> dropped ("too close to start");
6. no instance owns a pixel in any 360° scan (4 yaws x 90° FOV, the agent's 30° horizon) from any
   reachable point -> dropped ("invisible").
Then up to 3 targets per scene are drawn with a seeded generator. A target is small/movable when
any instance is pickupable, else large/stationary (AI2-THOR's flags, as in the paper's Tables 4-5).

Houses (``--kind house``: scenes composed by ``hsgon scenes compose``, :mod:`hsgon_local.world.houses`)
take the same rules with one more after rule 2: every instance of the target must lie in one room
of the house (its box centre within that room's bounds), else -> dropped ("in several rooms"). The
start is the own start pose of another room of the house (drawn with a seeded generator when there
are more than two rooms), so rule 5 measures from that start, and each episode records its
``target_room`` and ``start_room``. Room and house sets never mix: ``--kind room`` skips houses and
``--kind house`` everything else.

The protocol of a set is written with it (``protocol``: ``kind``, ``max_steps``): 5 movement steps for
rooms (the paper's), 10 for houses (issue 11, fixed before any ranker ran on the set); the success
distance and the constrained/unconstrained settings are the rooms'. The agent's map follows the kind unless the
file's ``protocol.map`` names one: ``given`` (the whole reachable grid) for rooms, ``observed`` (its own map from
depth, issue 21) for houses, where a given map would show the agent the rooms it has not seen.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hsgon_local.evaluation.runner import MAX_STEPS, SCAN_HORIZON, SUCCESS_DISTANCE, EpisodeSpec
from hsgon_local.types import Intrinsics, Pose
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import write_atomic
from hsgon_local.types.protocol import MAP_MODES
from hsgon_local.types.vocabulary import STRUCTURAL_TYPES, is_detectable
from hsgon_local.world.houses import room_of_object
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import Scene, SceneSet

EPISODES_FORMAT = "hsgon_episodes/v1"
TARGETS_PER_SCENE = 3
DEFAULT_SEED = 2024
VISIBILITY_INTRINSICS = Intrinsics(96, 96, 90.0)  # coarse but enough to tell seen from unseen
DROP_REASONS = ("structural", "detectable", "inside closed container", "unreachable", "too close to start", "invisible")
HOUSE_DROP_REASONS = (*DROP_REASONS[:2], "in several rooms", *DROP_REASONS[2:])
KINDS = ("room", "house")
MAX_STEPS_BY_KIND = {"room": MAX_STEPS, "house": 10}  # the house protocol: 10 movements (issue 11, item 7)
MAP_BY_KIND = {"room": "given", "house": "observed"}  # issue 21: a house's agent knows only the floor it has seen


def small_or_large(scene: Scene, target: str) -> str:
    return "small/movable" if any(o.pickupable for o in scene.objects_of_type(target)) else "large/stationary"


def _visible_somewhere(renderer: Renderer, scene: Scene, indices: list[int]) -> bool:
    """Whether any of the instances owns a pixel from some reachable point (nearest the instances first)."""
    wanted = set(indices)
    centres = np.array([scene.objects[i].aabb_center for i in indices])[:, [0, 2]]
    order = np.argsort(np.min(np.linalg.norm(scene.reachable[:, None, :] - centres[None], axis=2), axis=1),
                       kind="stable")
    for x, z in scene.reachable[order]:
        for yaw in (0.0, 90.0, 180.0, 270.0):
            pose = Pose(float(x), scene.agent_start.y, float(z), yaw, SCAN_HORIZON)
            if wanted & renderer.visible_pixel_counts(pose).keys():
                return True
    return False


def scene_candidates(scene: Scene, drops: Counter[str]) -> list[str]:
    """Target types that pass every rule, sorted; ``drops`` counts each rule's removals."""
    renderer = Renderer(scene, VISIBILITY_INTRINSICS)
    start = np.array(scene.agent_start.xz)
    kept = []
    for target in scene.types:
        reason = _drop_reason(scene, renderer, target, start)
        if reason:
            drops[reason] += 1
        else:
            kept.append(target)
    return kept


def target_room(scene: Scene, target: str) -> str | None:
    """The one house room holding every instance of ``target``; None when they lie in several (or none)."""
    rooms = {room_of_object(scene, obj) for obj in scene.objects_of_type(target)}
    return next(iter(rooms)) if len(rooms) == 1 and None not in rooms else None


def start_room(scene: Scene, target_room_name: str, seed: int, target: str) -> tuple[str, Pose]:
    """The room the episode starts in (another room than the target's) and its own start pose."""
    assert scene.house is not None
    others = [room for room in scene.house.rooms if room.name != target_room_name and room.start is not None]
    if not others:
        raise EpisodeFileError(f"house {scene.name}: no other room with a start pose besides {target_room_name}")
    room = random.Random(f"{seed}:{scene.name}:{target}:start").choice(others) if len(others) > 1 else others[0]
    assert room.start is not None
    return room.name, room.start


def house_candidates(scene: Scene, drops: Counter[str], seed: int) -> list[tuple[str, str, str, Pose]]:
    """(target, target room, start room, start pose) for every target type of a house that passes every rule."""
    renderer = Renderer(scene, VISIBILITY_INTRINSICS)
    kept = []
    for target in scene.types:
        reason = _kind_of_type(target)
        room = None
        if reason is None:
            room = target_room(scene, target)
            reason = "in several rooms" if room is None else None
        if reason is None and room is not None:
            start_name, start = start_room(scene, room, seed, target)
            reason = _drop_reason(scene, renderer, target, np.array(start.xz))
        if reason:
            drops[reason] += 1
        else:
            assert room is not None
            kept.append((target, room, start_name, start))
    return kept


def _kind_of_type(target: str) -> str | None:
    if target in STRUCTURAL_TYPES:
        return "structural"
    if is_detectable(target):
        return "detectable"
    return None


def _drop_reason(scene: Scene, renderer: Renderer, target: str, start: np.ndarray) -> str | None:
    reason = _kind_of_type(target)
    if reason:
        return reason
    indices = [i for i, o in enumerate(scene.objects) if o.type == target and i not in renderer.hidden]
    if not indices:
        return "inside closed container"
    centres = np.array([scene.objects[i].aabb_center for i in indices])[:, [0, 2]]
    gaps = np.linalg.norm(scene.reachable[:, None, :] - centres[None], axis=2)
    if gaps.min() > SUCCESS_DISTANCE:
        return "unreachable"
    every = np.array([o.aabb_center for o in scene.objects_of_type(target)])[:, [0, 2]]
    if np.linalg.norm(every - start, axis=1).min() <= SUCCESS_DISTANCE:  # success counts hidden instances too
        return "too close to start"
    if not _visible_somewhere(renderer, scene, indices):
        return "invisible"
    return None


class EpisodeKindError(UserError, ValueError):
    """The scene file holds no scene of the asked kind (rooms or houses)."""


def generate_episodes(
    scenes: SceneSet,
    seed: int = DEFAULT_SEED,
    per_scene: int = TARGETS_PER_SCENE,
    progress: Callable[[int, int], None] | None = None,
    kind: str = "room",
) -> dict[str, Any]:
    """The versioned episode file's content: episodes plus a summary of what each rule removed.

    ``kind`` "room" takes the scenes that are not houses; "house" the houses only.
    """
    if kind not in KINDS:
        raise EpisodeKindError(f"--kind {kind!r}: expected one of {', '.join(KINDS)}")
    chosen_scenes = [scene for scene in scenes.values() if (scene.house is not None) == (kind == "house")]
    if not chosen_scenes:
        hint = " (make houses with `hsgon scenes compose --out houses.json.gz`)" if kind == "house" else ""
        raise EpisodeKindError(f"--kind {kind}: {scenes.source} holds no {kind}s{hint}")
    reasons = HOUSE_DROP_REASONS if kind == "house" else DROP_REASONS
    drops: Counter[str] = Counter()
    episodes: list[dict[str, Any]] = []
    considered = 0
    for n, scene in enumerate(chosen_scenes):
        considered += len(scene.types)
        episodes.extend(_house_episodes(scene, drops, seed, per_scene) if kind == "house"
                        else _room_episodes(scene, drops, seed, per_scene))
        if progress:
            progress(n + 1, len(chosen_scenes))
    return {
        "format": EPISODES_FORMAT,
        "generator": {"seed": seed, "targets_per_scene": per_scene, "rules": list(reasons),
                      "success_distance": SUCCESS_DISTANCE, "scan_horizon": SCAN_HORIZON},
        "protocol": {"kind": kind, "max_steps": MAX_STEPS_BY_KIND[kind]},
        "scenes_source": scenes.source_names,
        "summary": {
            "scenes": len(chosen_scenes),
            "types_considered": considered,
            "dropped": {reason: drops.get(reason, 0) for reason in reasons},
            "episodes": len(episodes),
            "by_category": dict(sorted(Counter(e["category"] for e in episodes).items())),
        },
        "episodes": episodes,
    }


def _room_episodes(scene: Scene, drops: Counter[str], seed: int, per_scene: int) -> list[dict[str, Any]]:
    candidates = scene_candidates(scene, drops)
    rng = random.Random(f"{seed}:{scene.name}")
    chosen = sorted(rng.sample(candidates, min(per_scene, len(candidates))))
    return [_episode(scene, target, scene.agent_start, seed) for target in chosen]


def _house_episodes(scene: Scene, drops: Counter[str], seed: int, per_scene: int) -> list[dict[str, Any]]:
    candidates = {c[0]: c for c in house_candidates(scene, drops, seed)}
    rng = random.Random(f"{seed}:{scene.name}")
    chosen = sorted(rng.sample(sorted(candidates), min(per_scene, len(candidates))))
    episodes = []
    for target in chosen:
        _, room, start_name, start = candidates[target]
        episodes.append({**_episode(scene, target, start, seed), "target_room": room, "start_room": start_name})
    return episodes


def _episode(scene: Scene, target: str, start: Pose, seed: int) -> dict[str, Any]:
    return {
        "episode_id": f"{scene.name}/{target}",
        "scene": scene.name,
        "target": target,
        "category": small_or_large(scene, target),
        "start": {"x": start.x, "y": start.y, "z": start.z, "yaw": start.yaw},
        "seed": _episode_seed(seed, scene.name, target),
    }


def episode_set_map(path: Path) -> str:
    """The set's map mode (``protocol.map``, else by ``protocol.kind``: rooms ``given``, houses ``observed``)."""
    content = json.loads(Path(path).read_text())
    protocol = content.get("protocol") if isinstance(content, dict) else None
    if not isinstance(protocol, dict):
        return MAP_BY_KIND["room"]
    mode = protocol.get("map", MAP_BY_KIND.get(protocol.get("kind"), MAP_BY_KIND["room"]))
    if mode not in MAP_MODES:
        raise EpisodeFileError(f"{path}: protocol.map must be one of {', '.join(MAP_MODES)}, got {str(mode)[:40]!r}")
    return mode


def episode_set_max_steps(path: Path) -> int:
    """The set's movement budget (``protocol.max_steps``); files written before the field existed are rooms: 5."""
    content = json.loads(Path(path).read_text())
    protocol = content.get("protocol") if isinstance(content, dict) else None
    if protocol is None:
        return MAX_STEPS
    steps = protocol.get("max_steps") if isinstance(protocol, dict) else None
    if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 100:
        raise EpisodeFileError(f"{path}: protocol.max_steps must be a whole number 1..100, got {steps!r}")
    return steps


def _episode_seed(seed: int, scene: str, target: str) -> int:
    # A per-episode seed that does not depend on which process runs it or in which order.
    return int.from_bytes(hashlib.sha256(f"{seed}:{scene}:{target}".encode()).digest()[:4], "big")


def write_episodes(content: dict[str, Any], path: Path) -> None:
    write_atomic(path, json.dumps(content, indent=1, sort_keys=True) + "\n")


class EpisodeFileError(UserError, ValueError):
    """An episode file that can't be used; the message names the file and the entry."""


def load_episodes(path: Path) -> list[EpisodeSpec]:
    try:
        content = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise EpisodeFileError(
            f"{path}: no such episode file (make one with `hsgon benchmark episodes --out FILE`)"
        ) from None
    except json.JSONDecodeError as exc:
        raise EpisodeFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    except (UnicodeDecodeError, OSError) as exc:
        raise EpisodeFileError(f"{path}: not a UTF-8 JSON episode file ({exc.__class__.__name__})") from exc
    if not isinstance(content, dict) or content.get("format") != EPISODES_FORMAT:
        raise EpisodeFileError(f"{path}: field 'format' must be {EPISODES_FORMAT!r}")
    specs = []
    seen: dict[str, int] = {}
    for i, entry in enumerate(content.get("episodes") or []):
        spec = _episode_from(entry, f"{path}: episodes[{i}]")
        if spec.episode_id in seen:
            raise EpisodeFileError(f"{path}: episodes[{i}].episode_id {spec.episode_id[:80]!r} repeats episodes"
                                   f"[{seen[spec.episode_id]}]: every episode needs its own id")
        seen[spec.episode_id] = i
        specs.append(spec)
    if not specs:
        raise EpisodeFileError(f"{path}: holds no episodes")
    return specs


MAX_COORDINATE = 1000.0  # metres: no room is larger; a bigger number is a unit or sign mistake


def _episode_from(entry: Any, where: str) -> EpisodeSpec:
    if not isinstance(entry, dict):
        raise EpisodeFileError(f"{where} must be an object with scene, target, episode_id and start")
    for key in ("scene", "target", "episode_id"):
        value = entry.get(key)
        if not isinstance(value, str) or not value.strip() or len(value) > 200:
            raise EpisodeFileError(f"{where}.{key} must be a non-empty string of at most 200 characters")
    start = entry.get("start")
    if not isinstance(start, dict):
        raise EpisodeFileError(f"{where}.start must be an object with x, y, z, yaw")
    values = {}
    for key in ("x", "y", "z", "yaw"):
        value = start.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise EpisodeFileError(f"{where}.start.{key} must be a finite number, got {value!r}")
        if key != "yaw" and abs(value) > MAX_COORDINATE:
            raise EpisodeFileError(f"{where}.start.{key} = {value} m is outside any room (|value| <= {MAX_COORDINATE})")
        values[key] = float(value)
    seed = entry.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise EpisodeFileError(f"{where}.seed must be a whole number, got {seed!r}")
    category = entry.get("category", "")
    if not isinstance(category, str):
        raise EpisodeFileError(f"{where}.category must be a string")
    return EpisodeSpec(scene=entry["scene"], target=entry["target"], episode_id=entry["episode_id"],
                       start=Pose(values["x"], values["y"], values["z"], values["yaw"] % 360.0, 0.0),
                       category=category, seed=seed)
