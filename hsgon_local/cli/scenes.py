"""``hsgon scenes list | show SCENE | render SCENE``."""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from pathlib import Path

from hsgon_local.cli.common import add_common, camera, emit_json, parse_pose, scenes_from
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.scenes import Scene
from hsgon_local.types import Pose
from hsgon_local.viz import depth_image, instance_image, scene_map


def register(subparsers: argparse._SubParsersAction) -> None:
    scenes = subparsers.add_parser("scenes", help="list, inspect and render scenes")
    actions = scenes.add_subparsers(dest="scenes_command", metavar="ACTION", required=True)
    listing = actions.add_parser("list", help="the scenes in the scene file")
    add_common(listing)
    listing.set_defaults(handler=list_scenes)
    show = actions.add_parser("show", help="a scene's objects by workspace, with counts")
    show.add_argument("scene")
    add_common(show)
    show.set_defaults(handler=show_scene)
    render = actions.add_parser("render", help="write RGB, depth, instance mask and a top-down map as PNGs")
    render.add_argument("scene")
    render.add_argument("--pose", type=parse_pose, default=None, help="x,z[,yaw[,horizon]] (default: the scene's start)")
    render.add_argument("--width", type=int, default=300)
    render.add_argument("--height", type=int, default=300)
    render.add_argument("--fov", type=float, default=90.0, help="vertical field of view, degrees")
    render.add_argument("--out", required=True, type=Path, help="output folder")
    add_common(render)
    render.set_defaults(handler=render_scene)


def list_scenes(args: argparse.Namespace) -> int:
    scenes = scenes_from(args)
    rows = [
        {"scene": s.name, "room_type": s.room_type, "objects": len(s.objects), "reachable": len(s.reachable)}
        for s in scenes.values()
    ]
    if args.json:
        emit_json({"source": scenes.source, "scenes": rows})
        return 0
    print(f"{len(rows)} scenes from {scenes.source}")
    print(f"{'scene':<16}{'room':<12}{'objects':>8}{'reachable':>10}")
    for row in rows:
        print(f"{row['scene']:<16}{row['room_type']:<12}{row['objects']:>8}{row['reachable']:>10}")
    return 0


def workspace_table(scene: Scene) -> dict[str, list[str]]:
    """Object types grouped under their furniture-level receptacle ("(none)" for free-standing ones)."""
    groups: dict[str, list[str]] = defaultdict(list)
    for obj in scene.objects:
        parent = scene.furniture_parent(obj)
        groups[f"{parent.type} {parent.id}" if parent else "(none)"].append(obj.type)
    return {key: sorted(value) for key, value in sorted(groups.items())}


def show_scene(args: argparse.Namespace) -> int:
    scene = scenes_from(args)[args.scene]
    counts = Counter(obj.type for obj in scene.objects)
    table = workspace_table(scene)
    if args.json:
        emit_json({"scene": scene.name, "room_type": scene.room_type, "objects": len(scene.objects),
                   "reachable": len(scene.reachable), "start": scene.agent_start.to_dict(), "notes": scene.notes,
                   "type_counts": dict(sorted(counts.items())), "by_workspace": table})
        return 0
    print(f"{scene.name} ({scene.room_type}): {len(scene.objects)} objects, {len(scene.reachable)} reachable points")
    start = scene.agent_start
    print(f"start: x={start.x:.2f} z={start.z:.2f} yaw={start.yaw:.0f} horizon={start.horizon:.0f}")
    for note in scene.notes:
        print(f"note: {note}")
    for workspace, types in table.items():
        print(f"  {workspace}: {', '.join(types)}")
    print("counts: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0


def render_scene(args: argparse.Namespace) -> int:
    scenes = scenes_from(args)
    scene = scenes[args.scene]
    env = OfflineEnvironment(scenes, camera(args.width, args.height, args.fov))
    pose = args.pose
    if pose is not None:
        pose = Pose(pose.x, scene.agent_start.y, pose.z, pose.yaw, pose.horizon)
    observation = env.reset(scene.name, pose)
    args.out.mkdir(parents=True, exist_ok=True)
    files = {
        "rgb": args.out / f"{scene.name}_rgb.png",
        "depth": args.out / f"{scene.name}_depth_mm.png",
        "instance": args.out / f"{scene.name}_instance.png",
        "map": args.out / f"{scene.name}_map.png",
    }
    from PIL import Image

    Image.fromarray(observation.rgb).save(files["rgb"])
    depth_image(observation.depth).save(files["depth"])
    instance_image(observation.ground_truth.instance_mask).save(files["instance"])  # type: ignore[union-attr]
    scene_map(scene, start=env.pose).save(files["map"])
    if args.json:
        emit_json({"scene": scene.name, "pose": env.pose.to_dict(), "files": {k: str(v) for k, v in files.items()},
                   "intrinsics": observation.intrinsics.matrix().tolist()})
    else:
        print(f"{scene.name} from x={env.pose.x:.2f} z={env.pose.z:.2f} yaw={env.pose.yaw:.0f}:")
        for kind, path in files.items():
            print(f"  {kind:<9}{path}")
    return 0
