"""``hsgon scenes list | show SCENE | render SCENE | export --from-ai2thor SCENE... --out FILE | compose --out FILE``."""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from pathlib import Path

from hsgon_local.bench.viz import depth_image, instance_image, scene_map
from hsgon_local.cli.common import add_common, camera, emit_json, parse_pose, scenes_from
from hsgon_local.envs.ai2thor import Ai2ThorError, Ai2ThorOptions
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.types import Pose
from hsgon_local.world.scenes import Scene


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
    export = actions.add_parser("export", help="write our scene file from a live AI2-THOR (iTHOR rooms, ProcTHOR houses)")
    export.add_argument("--from-ai2thor", dest="from_ai2thor", nargs="*", default=[], metavar="SCENE",
                        help="iTHOR scene names to read from the simulator, e.g. FloorPlan1 FloorPlan301")
    export.add_argument("--house", action="append", default=[], type=Path, metavar="HOUSE.json",
                        help="a ProcTHOR house file, exported as a scene named after the file (repeatable)")
    export.add_argument("--out", required=True, type=Path, help="the scene file to write (.json or .json.gz)")
    add_thor_options(export)
    export.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    export.set_defaults(handler=export_scenes_command)
    compose = actions.add_parser("compose", help="multi-room houses from the rooms of a scene file (doorways through "
                                 "shared walls)")
    compose.add_argument("--out", required=True, type=Path, help="the house file to write (.json or .json.gz)")
    compose.add_argument("--rooms", default="2-4", metavar="A-B",
                         help="rooms per house, 2..4, each room type at most once (default 2-4, capped by the types)")
    compose.add_argument("--count", type=int, default=10, metavar="N", help="houses to compose (default 10)")
    compose.add_argument("--seed", type=int, default=2024, metavar="S", help="random seed (default 2024)")
    add_common(compose)
    compose.set_defaults(handler=compose_houses_command)


def add_thor_options(parser: argparse.ArgumentParser) -> None:
    """The ``--thor-*`` controller options (the same as ``--env ai2thor``'s)."""
    group = parser.add_argument_group("AI2-THOR controller")
    group.add_argument("--thor-attach", action="store_true",
                       help="wait for a Unity editor/player you started to connect (no build is started)")
    group.add_argument("--thor-port", type=int, default=None, metavar="P",
                       help="port the controller listens on (attach: the port Unity connects to, default 8200)")
    group.add_argument("--thor-platform", default=None, metavar="NAME",
                       help="CloudRendering (headless, needs libvulkan1) or Linux64 (X server); default ai2thor's choice")
    group.add_argument("--thor-build", default=None, metavar="PATH|COMMIT",
                       help="a local Unity executable or an ai2thor commit id (default: the package's build)")
    group.add_argument("--thor-timeout", type=float, default=300.0, metavar="S",
                       help="seconds to wait for Unity to start or connect (default 300)")


def thor_options(args: argparse.Namespace, width: int = 224, height: int = 224, fov: float = 90.0) -> Ai2ThorOptions:
    """Ai2ThorOptions from the --thor-* arguments; a bad value is a user error naming the option."""
    return Ai2ThorOptions(platform=args.thor_platform, build=args.thor_build, attach=args.thor_attach,
                          port=args.thor_port, width=width, height=height, fov=fov, start_timeout=args.thor_timeout)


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


def export_scenes_command(args: argparse.Namespace) -> int:
    """Validate everything first (options, output path, houses), then read the scenes from the simulator.
    Every problem is an ``Ai2ThorError`` (a UserError: one line, exit 2) naming the option."""
    from hsgon_local.envs.ai2thor import Ai2ThorEnvironment
    from hsgon_local.envs.ai2thor_export import check_output_path, export_scenes, house_name, read_house, write_scene_file

    if not args.from_ai2thor and not args.house:
        raise Ai2ThorError("nothing to export: name scenes after --from-ai2thor (e.g. FloorPlan1) or give --house FILE")
    bad = [name for name in args.from_ai2thor if not name or not name.replace("_", "").isalnum()]
    if bad:
        raise Ai2ThorError(f"--from-ai2thor {bad[0]!r} is not an AI2-THOR scene name (e.g. FloorPlan1, FloorPlan301)")
    options = thor_options(args, width=64, height=64)  # export reads metadata only: the smallest frames do
    out = check_output_path(args.out)
    houses = {house_name(path): read_house(path) for path in args.house}
    if len(houses) != len(args.house) or set(houses) & set(args.from_ai2thor):
        raise Ai2ThorError("--house: two scenes would get the same name; rename a house file")
    names = [*args.from_ai2thor, *houses]
    if len(set(names)) != len(names):
        raise Ai2ThorError("--from-ai2thor: each scene can be exported once; drop the repeated names")
    with Ai2ThorEnvironment(options, houses=houses) as env:
        data = export_scenes(env, names)
    write_scene_file(data, out)
    rows = [{"scene": s["scene"], "objects": len(s["objects"]), "reachable": len(s["reachable_positions"])}
            for s in data["scenes"]]
    if args.json:
        emit_json({"out": str(out), "scenes": rows})
    else:
        print(f"wrote {len(rows)} scene(s) to {out}")
        for row in rows:
            print(f"  {row['scene']:<16}{row['objects']:>5} objects{row['reachable']:>6} reachable points")
    return 0


def compose_houses_command(args: argparse.Namespace) -> int:
    """Check every option and the output path, then compose. With no --scenes (and no $HSGON_ITHOR_SCENES) the
    houses use only the built-in iTHOR rooms, never the demo rooms."""
    from hsgon_local.cli.common import check_output_file
    from hsgon_local.world.houses import (
        MAX_COUNT,
        ComposeError,
        compose_houses,
        house_file_content,
        ithor_rooms,
        parse_room_range,
        write_house_file,
    )
    from hsgon_local.world.scenes import default_scenes_path

    room_range = parse_room_range(args.rooms)
    if not 1 <= args.count <= MAX_COUNT:
        raise ComposeError(f"--count {args.count}: must be 1..{MAX_COUNT} houses")
    if not -(2**63) <= args.seed < 2**63:
        raise ComposeError(f"--seed {args.seed}: must fit in 64 bits")
    if not (args.out.name.endswith(".json") or args.out.name.endswith(".json.gz")):
        raise ComposeError(f"--out {args.out}: the house file must end in .json or .json.gz")
    out = check_output_file(args.out, "--out")
    scenes = scenes_from(args)
    builtin = args.scenes is None and default_scenes_path() is None
    rooms = ithor_rooms(scenes) if builtin else [scene for scene in scenes.values() if scene.house is None]
    if not rooms:
        raise ComposeError(f"--scenes {scenes.source}: holds no rooms to compose (only houses)")
    houses = compose_houses(rooms, count=args.count, room_range=room_range, seed=args.seed)
    generator = {"seed": args.seed, "rooms": list(room_range), "count": args.count,
                 "scenes_source": scenes.source_names, "command": "hsgon scenes compose"}
    write_house_file(house_file_content(houses, generator), out)
    rows = [{"scene": h.name, "rooms": [r.name for r in h.house.rooms] if h.house else [], "objects": len(h.objects),
             "reachable": len(h.reachable)} for h in houses]
    if args.json:
        emit_json({"out": str(out), "houses": rows})
    else:
        print(f"wrote {len(rows)} house(s) to {out}")
        for row in rows:
            print(f"  {row['scene']:<10}{' + '.join(row['rooms']):<28}{row['objects']:>5} objects"
                  f"{row['reachable']:>6} reachable points")
    return 0
