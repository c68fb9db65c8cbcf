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

Doorway starts (``--kind house --starts doorway``; the default ``--starts room`` is the v1 rule above, so
``benchmarks/episodes_houses_v1.json`` regenerates byte for byte) make the first choice a real one. The target
rules are the same up to rule 6, without rule 5 (there is no start yet); then the start is drawn among the
reachable points of the other rooms, and these filters apply in order (docs/protocol.md, "Doorway starts"):
7. no reachable point of another room lies ``DOOR_START_RANGE`` (0.75-1.75 m) from the centre of one of that
   room's doorways -> dropped ("no doorway start"); the start faces that doorway's centre (its yaw);
8. every such start is within 1.2 m of an instance -> dropped ("too close to start");
9. from every remaining start a target pixel is in view in the start scan (4 yaws from the start's, the scan
   horizon, 96x96, any depth) -> dropped ("target in view at start");
10. from no remaining start does the start scan show a workspace (``world.receptacles.workspace_children``) of a
   room other than the start's, at least ``MIN_WORKSPACE_PIXELS`` pixels, any depth (the unconstrained setting; only
   a doorway lets it through the walls) -> dropped ("no other room in view").
The start is the first that passes, in an order drawn with a seeded generator from at most
``MAX_DOOR_STARTS`` candidates per target; the episode records ``start_room``, ``target_room`` and
``start_doorway`` (the door's centre, x and z).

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
from hsgon_local.world.receptacles import workspace_children
from hsgon_local.world.render import Renderer
from hsgon_local.world.scenes import Scene, SceneSet

EPISODES_FORMAT = "hsgon_episodes/v1"
TARGETS_PER_SCENE = 3
DEFAULT_SEED = 2024
VISIBILITY_INTRINSICS = Intrinsics(96, 96, 90.0)  # coarse but enough to tell seen from unseen
DROP_REASONS = ("structural", "detectable", "inside closed container", "unreachable", "too close to start", "invisible")
HOUSE_DROP_REASONS = (*DROP_REASONS[:2], "in several rooms", *DROP_REASONS[2:])
KINDS = ("room", "house")
START_RULES = ("room", "doorway")  # how a house episode's start is chosen: v1 (another room's own start) or doorway
DOOR_START_RANGE = (0.75, 1.75)  # metres from a doorway's centre
MIN_WORKSPACE_PIXELS = 4  # of VISIBILITY_INTRINSICS' 96x96: a workspace seen through a door, not a sliver
MAX_DOOR_STARTS = 12  # candidate starts tried per target, in seeded order
DOORWAY_DROP_REASONS = (*DROP_REASONS[:2], "in several rooms", *DROP_REASONS[2:4], "invisible", "no doorway start",
                        "too close to start", "target in view at start", "no other room in view")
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
        room, reason = _target_room_or_reason(scene, target)
        if reason is None and room is not None:
            start_name, start = start_room(scene, room, seed, target)
            reason = _drop_reason(scene, renderer, target, np.array(start.xz))
        if reason:
            drops[reason] += 1
        else:
            assert room is not None
            kept.append((target, room, start_name, start))
    return kept


def _target_room_or_reason(scene: Scene, target: str) -> tuple[str | None, str | None]:
    """The one room a house's target type stands in, or why the type is dropped (its kind, or several rooms)."""
    reason = _kind_of_type(target)
    if reason is not None:
        return None, reason
    room = target_room(scene, target)
    return (None, "in several rooms") if room is None else (room, None)


def _kind_of_type(target: str) -> str | None:
    if target in STRUCTURAL_TYPES:
        return "structural"
    if is_detectable(target):
        return "detectable"
    return None


def _drop_reason(scene: Scene, renderer: Renderer, target: str, start: np.ndarray | None) -> str | None:
    """Rules 1-6 (rule 5 only with a start)."""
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
    if start is not None and np.linalg.norm(every - start, axis=1).min() <= SUCCESS_DISTANCE:  # hidden ones count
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
    starts: str = "room",
) -> dict[str, Any]:
    """The versioned episode file's content: episodes plus a summary of what each rule removed.

    ``kind`` "room" takes the scenes that are not houses; "house" the houses only. ``starts`` (houses only):
    "room" another room's own start (v1), "doorway" a start facing a doorway (rules 7-10).
    """
    if kind not in KINDS:
        raise EpisodeKindError(f"--kind {kind!r}: expected one of {', '.join(KINDS)}")
    if starts not in START_RULES:
        raise EpisodeKindError(f"--starts {starts!r}: expected one of {', '.join(START_RULES)}")
    if starts != "room" and kind != "house":
        raise EpisodeKindError(f"--starts {starts}: only house episodes (--kind house) start at a doorway")
    chosen_scenes = [scene for scene in scenes.values() if (scene.house is not None) == (kind == "house")]
    if not chosen_scenes:
        hint = " (make houses with `hsgon scenes compose --out houses.json.gz`)" if kind == "house" else ""
        raise EpisodeKindError(f"--kind {kind}: {scenes.source} holds no {kind}s{hint}")
    reasons = (DOORWAY_DROP_REASONS if starts == "doorway" else HOUSE_DROP_REASONS) if kind == "house" else DROP_REASONS
    drops: Counter[str] = Counter()
    episodes: list[dict[str, Any]] = []
    considered = 0
    for n, scene in enumerate(chosen_scenes):
        considered += len(scene.types)
        if kind == "room":
            episodes.extend(_room_episodes(scene, drops, seed, per_scene))
        else:
            episodes.extend(_house_episodes(scene, drops, seed, per_scene, starts))
        if progress:
            progress(n + 1, len(chosen_scenes))
    generator: dict[str, Any] = {"seed": seed, "targets_per_scene": per_scene, "rules": list(reasons),
                                 "success_distance": SUCCESS_DISTANCE, "scan_horizon": SCAN_HORIZON}
    if starts == "doorway":  # recorded only when not v1's, so v1 files regenerate byte for byte
        generator.update(starts=starts, door_start_range=list(DOOR_START_RANGE),
                         min_workspace_pixels=MIN_WORKSPACE_PIXELS, max_door_starts=MAX_DOOR_STARTS)
    return {
        "format": EPISODES_FORMAT,
        "generator": generator,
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


def _house_episodes(scene: Scene, drops: Counter[str], seed: int, per_scene: int,
                    starts: str = "room") -> list[dict[str, Any]]:
    if starts == "doorway":
        found = doorway_candidates(scene, drops, seed)
        candidates = {c[0]: c[:4] for c in found}
        doors = {c[0]: c[4] for c in found}
    else:
        candidates = {c[0]: c for c in house_candidates(scene, drops, seed)}
        doors = {}
    rng = random.Random(f"{seed}:{scene.name}")
    chosen = sorted(rng.sample(sorted(candidates), min(per_scene, len(candidates))))
    episodes = []
    for target in chosen:
        _, room, start_name, start = candidates[target]
        episode = {**_episode(scene, target, start, seed), "target_room": room, "start_room": start_name}
        if target in doors:
            episode["start_doorway"] = list(doors[target])
        episodes.append(episode)
    return episodes


# ---------------------------------------------------------------- doorway starts (rules 7-10)


def doorway_starts(scene: Scene, room_name: str) -> list[tuple[Pose, tuple[float, float]]]:
    """Rule 7: (start pose facing the door, door centre) for every reachable point of a room 0.75-1.75 m from the
    centre of one of its doorways, in grid order, doors in house order."""
    assert scene.house is not None
    y = scene.agent_start.y
    inside = [(float(x), float(z)) for x, z in scene.reachable
              if (room := scene.house.room_at(float(x), float(z))) is not None and room.name == room_name]
    out = []
    for door in scene.house.doorways:
        if room_name not in door.rooms:
            continue
        cx, cz = door.center
        for x, z in inside:
            if DOOR_START_RANGE[0] - 1e-9 <= math.hypot(cx - x, cz - z) <= DOOR_START_RANGE[1] + 1e-9:
                yaw = round(math.degrees(math.atan2(cx - x, cz - z)) % 360.0, 3)  # yaw 0 looks +z, 90 looks +x
                out.append((Pose(x, y, z, yaw, 0.0), (float(cx), float(cz))))
    return out


class _StartScans:
    """The start scan's visible pixels per pose (shared by every target of a house: renders are the cost)."""

    def __init__(self, scene: Scene, renderer: Renderer) -> None:
        self.scene, self.renderer = scene, renderer
        self._seen: dict[tuple[float, float, float], dict[int, int]] = {}

    def pixels(self, pose: Pose) -> dict[int, int]:
        key = (pose.x, pose.z, pose.yaw)
        if key not in self._seen:
            total: Counter[int] = Counter()
            for k in range(4):
                total.update(self.renderer.visible_pixel_counts(
                    Pose(pose.x, pose.y, pose.z, (pose.yaw + 90.0 * k) % 360.0, SCAN_HORIZON)))
            self._seen[key] = dict(total)
        return self._seen[key]


def other_room_workspaces(scene: Scene, room_name: str) -> set[int]:
    """Object indices of the workspaces that stand in a room other than ``room_name``."""
    index = {obj.id: i for i, obj in enumerate(scene.objects)}
    return {index[ws] for ws in workspace_children(scene)
            if (room := room_of_object(scene, scene.objects[index[ws]])) is not None and room != room_name}


def doorway_candidates(scene: Scene, drops: Counter[str],
                       seed: int) -> list[tuple[str, str, str, Pose, tuple[float, float]]]:
    """(target, target room, start room, start pose, door centre) for every target type passing rules 1-4, 6-10."""
    assert scene.house is not None
    renderer = Renderer(scene, VISIBILITY_INTRINSICS)
    scans = _StartScans(scene, renderer)
    others = {room.name: other_room_workspaces(scene, room.name) for room in scene.house.rooms}
    starts = {room.name: doorway_starts(scene, room.name) for room in scene.house.rooms}
    kept = []
    for target in scene.types:
        room, reason = _target_room_or_reason(scene, target)
        if reason is None:
            reason = _drop_reason(scene, renderer, target, None)
        found = None
        if reason is None and room is not None:
            found, reason = _doorway_start(scene, scans, target, room, starts, others, seed)
        if reason:
            drops[reason] += 1
        else:
            assert room is not None and found is not None
            kept.append((target, room, found[0], found[1], found[2]))
    return kept


def _doorway_start(scene: Scene, scans: _StartScans, target: str, room: str,
                   starts: dict[str, list[tuple[Pose, tuple[float, float]]]], others: dict[str, set[int]],
                   seed: int) -> tuple[tuple[str, Pose, tuple[float, float]] | None, str | None]:
    """Rules 7-10 for one target: the first seeded candidate start that passes them all, or the rule that left none."""
    pool = [(name, pose, door) for name, options in starts.items() if name != room for pose, door in options]
    if not pool:
        return None, "no doorway start"
    rng = random.Random(f"{seed}:{scene.name}:{target}:doorway")
    pool = rng.sample(pool, min(MAX_DOOR_STARTS, len(pool)))
    every = np.array([o.aabb_center for o in scene.objects_of_type(target)])[:, [0, 2]]
    pool = [c for c in pool if np.linalg.norm(every - np.array(c[1].xz), axis=1).min() > SUCCESS_DISTANCE]
    if not pool:
        return None, "too close to start"
    wanted = {i for i, o in enumerate(scene.objects) if o.type == target}
    pool = [c for c in pool if not wanted & scans.pixels(c[1]).keys()]
    if not pool:
        return None, "target in view at start"
    for name, pose, door in pool:
        if any(scans.pixels(pose).get(i, 0) >= MIN_WORKSPACE_PIXELS for i in others[name]):
            return (name, pose, door), None
    return None, "no other room in view"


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
    content = read_episode_file(path)
    protocol = content.get("protocol")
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


EPISODE_FILE_LIMIT_BYTES = 64 * 1024 * 1024  # the shipped episode sets are 40-100 kB


def read_episode_file(path: Path) -> dict[str, Any]:
    """The JSON object of an episode file, read within its bound; its format is checked, its entries are not."""
    from hsgon_local.types.files import UserFileError, read_user_file

    if not Path(path).expanduser().exists():
        raise EpisodeFileError(f"{path}: no such episode file (make one with `hsgon benchmark episodes --out FILE`)")
    try:
        content = json.loads(read_user_file(path, EPISODE_FILE_LIMIT_BYTES, "episode file").decode("utf-8"))
    except UserFileError as exc:
        raise EpisodeFileError(str(exc)) from None
    except json.JSONDecodeError as exc:
        raise EpisodeFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    except (UnicodeDecodeError, OSError) as exc:
        raise EpisodeFileError(f"{path}: not a UTF-8 JSON episode file ({exc.__class__.__name__})") from exc
    if not isinstance(content, dict) or content.get("format") != EPISODES_FORMAT:
        raise EpisodeFileError(f"{path}: field 'format' must be {EPISODES_FORMAT!r}")
    return content


def load_episodes(path: Path) -> list[EpisodeSpec]:
    content = read_episode_file(path)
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
