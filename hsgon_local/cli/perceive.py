"""``hsgon perceive IMAGE``: the run's perception roles on one frame, printed and drawn for a person to check.

It runs what the agent runs on each frame (``perception.pipeline``: detect, name the workspaces, segment
them) and prints the detections (label, score, box, workspace name), the workspace segments (name, pixel
count, box), the world position of each (``geometry.backproject``'s median point) when the frame has
depth and a pose, and the wall time of each role. ``--out DIR`` writes ``DIR/<image>_perceive.png``: the
frame with the segments tinted, the boxes and the names drawn.

Depth, in order of precedence: ``--depth FILE`` (an (H, W) ``.npy`` of metres, or a 16-bit PNG of
millimetres, 0 = no reading), or ``--scene S`` with ``--pose``: the depth the offline renderer sees
from that pose in that scene of the run's scene file (the agent's height is ``scene.agent_start.y``),
for real frames whose pose is known (``shared/ithor/frames/frames_index.json``) and frames of the
offline world. With ``--scene`` the oracle roles get the rendered frame's instance masks. Without a
scene the agent stands at y = 0.901 (AI2-THOR's default: the camera 1.576 m above a floor at y = 0).

The perception preset defaults to ``models``. The setting's depth range applies only when
``--setting`` is given (the agent perceives within it; a person checking a frame wants all of it).

What it refuses, before any model loads (exit 2, the option named): a missing, unreadable or huge
image; a depth map of another size, another type, or with non-finite or negative readings; a bad
pose; ``--pose`` with no depth to place; ``--scene`` without ``--pose`` or with ``--depth``; a model file
that is missing or damaged; ``--width``/``--height`` (the frame's size is
the image's); an output folder that can't be written.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.cli.common import camera, check_output_dir, emit_json, parse_pose
from hsgon_local.cli.run_options import add_run_options, episode_config
from hsgon_local.config.run_config import MAX_FRAME_SIDE, MIN_FRAME_SIDE, RunConfig, ground_truth_roles
from hsgon_local.types import CAMERA_HEIGHT, Detection, GroundTruth, Observation, Pose, Segment
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import replacing
from hsgon_local.types.geometry import backproject, box_mask, depth_mm_problem, depth_problem

DEFAULT_AGENT_Y = 1.576 - CAMERA_HEIGHT  # AI2-THOR's default: the camera 1.576 m above a floor at y = 0
PALETTE = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240),
           (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128))


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("perceive", help="run the perception roles on one image and show what they found")
    parser.add_argument("image", type=Path, help="an RGB image (PNG, JPEG)")
    parser.add_argument("--depth", type=Path, metavar="DEPTH.png|.npy",
                        help="depth of the image: .npy in metres or a 16-bit PNG in millimetres (0 = no reading)")
    parser.add_argument("--pose", type=parse_pose, default=None, metavar="x,z[,yaw[,horizon]]",
                        help="the agent's pose when the image was taken (metres, degrees; horizon > 0 looks down)")
    parser.add_argument("--scene", metavar="S", help="render the depth from --pose in this scene of the scene file")
    parser.add_argument("--out", type=Path, metavar="DIR", help="write an overlay PNG (boxes, masks, names) here")
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    add_run_options(parser)
    parser.set_defaults(handler=run)


@dataclass
class Perceived:
    observation: Observation  # the frame as perceived: depth within the setting's range
    detections: list[Detection]
    names: dict[int, str]
    segments: list[Segment]
    seconds: dict[str, float]


def run(args: argparse.Namespace) -> int:
    if args.width is not None or args.height is not None:
        raise UserError("--width/--height don't apply to perceive: the frame's size is the image's; drop them")
    if args.perception is None and not args.config:
        args.perception = "models"
    rgb = read_image(args.image)
    height, width = rgb.shape[:2]
    out = check_output_dir(args.out, "--out") if args.out else None
    config = episode_config(args)
    oracle = ground_truth_roles(config)
    if oracle and args.scene is None:
        how = "--perception oracle" if args.perception == "oracle" else f"the run's {', '.join(oracle)}"
        raise UserError(f"{how} reads the simulator's ground truth (oracle {', '.join(oracle)}), which IMAGE {args.image} "
                        "doesn't carry: give --scene S --pose x,z for the offline world's masks from that pose, or use "
                        "model perception (--perception models, the default)")
    from hsgon_local.bench.provenance import provenance

    provenance(config)  # every model file resolved and checked before the frame is read or rendered
    intrinsics = camera(width, height, config.environment.fov)
    observation, depth_from = frame_observation(args, config, rgb, intrinsics)
    depth_range = None
    if args.setting is not None:
        from hsgon_local.types.protocol import SETTINGS

        depth_range = SETTINGS[config.protocol.setting].depth_range
    perceived = perceive(config, observation, depth_range)
    located = depth_from is not None and args.pose is not None
    report = describe(args.image, perceived, config, depth_from, located)
    if out is not None:
        path = out / f"{args.image.stem}_perceive.png"
        with replacing(path) as temporary:  # the whole PNG or nothing
            overlay(rgb, perceived).save(temporary, format="PNG")
        report["overlay"] = str(path)
    if args.json:
        emit_json(report)
    else:
        print(story(report))
    return 0


# ---------------------------------------------------------------- inputs, checked before any model loads


def read_image(path: Path) -> np.ndarray:
    if not path.exists():
        raise UserError(f"IMAGE {path} does not exist")
    if not path.is_file():
        raise UserError(f"IMAGE {path} is not a file; give an RGB image (PNG, JPEG)")
    try:
        with Image.open(path) as image:
            if not (MIN_FRAME_SIDE <= image.width <= MAX_FRAME_SIDE and MIN_FRAME_SIDE <= image.height <= MAX_FRAME_SIDE):
                raise UserError(f"IMAGE {path} is {image.width}x{image.height} pixels: each side must be {MIN_FRAME_SIDE}.."
                                f"{MAX_FRAME_SIDE} pixels (what the models and the agent take); "
                                f"{'scale it down' if max(image.size) > MAX_FRAME_SIDE else 'give a camera frame'}")
            return np.asarray(image.convert("RGB"))
    except UserError:
        raise
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise UserError(f"IMAGE {path} is not an image Pillow can read ({type(exc).__name__}); give a PNG or JPEG") from None


def read_depth(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres from a .npy (metres) or a 16-bit PNG (millimetres)."""
    if not path.is_file():
        raise UserError(f"--depth {path} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise UserError(f"--depth {path} is not a readable .npy array ({exc.__class__.__name__})") from None
        if depth.dtype.kind not in "fiu":
            raise UserError(f"--depth {path} holds {depth.dtype} values; give numbers in metres")
    elif suffix == ".png":
        try:
            with Image.open(path) as image:
                if image.mode not in ("I;16", "I;16B", "I"):
                    raise UserError(f"--depth {path} is a {image.mode} PNG; give a 16-bit PNG of millimetres "
                                    "(an 8-bit picture of depth has lost the distances)")
                millimetres = np.asarray(image)
                problem = depth_mm_problem(millimetres)
                if problem is not None:
                    raise UserError(f"--depth {path} {problem}")
                depth = millimetres.astype(np.float64) / 1000.0
        except UserError:
            raise
        except (OSError, ValueError, Image.DecompressionBombError) as exc:
            raise UserError(f"--depth {path} is not a readable PNG ({type(exc).__name__})") from None
    else:
        raise UserError(f"--depth {path}: give a .npy (metres) or a 16-bit .png (millimetres)")
    return checked_depth(depth, shape, path)


def checked_depth(depth: np.ndarray, shape: tuple[int, int], path: Path) -> np.ndarray:
    if depth.shape != shape:
        raise UserError(f"--depth {path} is {depth.shape}, the image is {shape} (H, W): give the image's own depth map")
    depth = depth.astype(np.float32)
    problem = depth_problem(depth)  # the robot API's rule: 0 = no reading, else (0, 20] metres
    if problem is not None:
        raise UserError(f"--depth {path} {problem}")
    return depth


def frame_observation(
    args: argparse.Namespace, config: RunConfig, rgb: np.ndarray, intrinsics: Any
) -> tuple[Observation, str | None]:
    """The frame with its depth (read, rendered or none) and pose; where the depth came from."""
    shape = rgb.shape[:2]
    if args.scene is not None and args.depth is not None:
        raise UserError("--scene and --depth both give the depth; drop one of them")
    if args.scene is not None:
        if args.pose is None:
            raise UserError("--scene renders the depth from --pose: give --pose x,z[,yaw[,horizon]] too")
        return scene_observation(args.scene, config, rgb, intrinsics, args.pose), f"rendered from {args.scene}"
    if args.pose is not None and args.depth is None:
        raise UserError("--pose places the frame's depth in the world: give --depth FILE or --scene S with it")
    pose = args.pose or Pose(0.0, float("nan"), 0.0)
    pose = Pose(pose.x, DEFAULT_AGENT_Y, pose.z, pose.yaw, pose.horizon)
    if args.depth is not None:
        return Observation(rgb, read_depth(args.depth, shape), pose, intrinsics), str(args.depth)
    return Observation(rgb, np.zeros(shape, np.float32), pose, intrinsics), None


def scene_observation(name: str, config: RunConfig, rgb: np.ndarray, intrinsics: Any, pose: Pose) -> Observation:
    from hsgon_local.world.render import Renderer
    from hsgon_local.world.scenes import load_scenes

    scene = load_scenes(config.environment.scenes)[name]
    pose = Pose(pose.x, scene.agent_start.y, pose.z, pose.yaw, pose.horizon)
    frame = Renderer(scene, intrinsics).render(pose)
    parents = [scene.furniture_parent(obj) for obj in scene.objects]
    truth = GroundTruth(frame.instance, [o.id for o in scene.objects], [o.type for o in scene.objects],
                        [p.type if p is not None else None for p in parents])
    return Observation(rgb, frame.depth.astype(np.float32), pose, intrinsics, truth)


# ---------------------------------------------------------------- the roles


def perceive(config: RunConfig, observation: Observation, depth_range: float | None = None) -> Perceived:
    """What the agent does with a frame: the agent's own pipeline (``perception.pipeline``), each role timed."""
    from hsgon_local.agent.assembly import make_backend
    from hsgon_local.perception.pipeline import PerceptionPipeline

    pipeline = PerceptionPipeline(make_backend(config).perception)
    frame = pipeline.perceive(observation, depth_range)
    seconds = {stage: totals.seconds for stage, totals in pipeline.timer.totals().items()}
    return Perceived(frame.observation, frame.detections, frame.names, frame.segments, seconds)


def world_position(observation: Observation, mask: np.ndarray) -> list[float] | None:
    points = backproject(observation.depth, observation.pose, observation.intrinsics, mask)
    return [round(float(v), 3) for v in np.median(points, axis=0)] if len(points) else None


def describe(image: Path, perceived: Perceived, config: RunConfig, depth_from: str | None,
             located: bool) -> dict[str, Any]:
    observation = perceived.observation
    shape = observation.depth.shape
    detections = []
    for i, d in enumerate(perceived.detections):
        mask = d.mask if d.mask is not None else box_mask(shape, d.box)
        entry: dict[str, Any] = {"label": d.label, "score": round(float(d.score), 4), "box": list(d.box),
                                 "workspace": perceived.names.get(i)}
        if located:
            entry["position"] = world_position(observation, mask)
        detections.append(entry)
    segments = []
    for s in perceived.segments:
        entry = {"name": s.name, "pixels": int(s.mask.sum()), "box": list(s.box), "score": round(float(s.score), 4)}
        if located:
            entry["position"] = world_position(observation, s.mask)
        segments.append(entry)
    pose = observation.pose
    return {
        "image": str(image), "width": shape[1], "height": shape[0], "fov": observation.intrinsics.vfov_deg,
        "pose": [pose.x, pose.y, pose.z, pose.yaw, pose.horizon] if located else None, "depth": depth_from,
        "adapters": {role: config.adapters()[role].type_name for role in ("detector", "lvlm", "segmenter")},
        "detections": detections, "workspace_names": sorted(set(perceived.names.values())), "segments": segments,
        "seconds": {role: round(s, 4) for role, s in perceived.seconds.items()},
    }


def story(report: dict[str, Any]) -> str:
    adapters = report["adapters"]
    lines = [f"{report['image']}: {report['width']}x{report['height']}, fov {report['fov']:g}, depth "
             f"{report['depth'] or 'none (no workspace names, no positions)'}",
             f"Perception: detector {adapters['detector']}, lvlm {adapters['lvlm']}, segmenter {adapters['segmenter']}",
             f"Detections ({len(report['detections'])}):"]
    for i, d in enumerate(report["detections"]):
        at = f" at {_xyz(d['position'])}" if d.get("position") else ""
        lines.append(f"  {i}: {d['label']} {d['score']:.2f} box {tuple(d['box'])} on {d['workspace'] or '-'}{at}")
    lines.append("Workspace names: " + (", ".join(report["workspace_names"]) or "none"))
    lines.append(f"Workspace segments ({len(report['segments'])}):")
    for s in report["segments"]:
        at = f" at {_xyz(s['position'])}" if s.get("position") else ""
        lines.append(f"  {s['name']}: {s['pixels']} px, box {tuple(s['box'])}{at}")
    lines.append("Time: " + ", ".join(f"{role} {1000 * s:.0f} ms" for role, s in report["seconds"].items()))
    if "overlay" in report:
        lines.append(f"Overlay: {report['overlay']}")
    return "\n".join(lines)


def _xyz(position: list[float]) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in position) + ")"


# ---------------------------------------------------------------- the overlay


def overlay(rgb: np.ndarray, perceived: Perceived) -> Image.Image:
    """The frame, each segment tinted in its colour with its name, each detection's box with label and workspace."""
    picture = rgb.astype(np.float32)
    for k, segment in enumerate(perceived.segments):
        colour = np.asarray(PALETTE[k % len(PALETTE)], np.float32)
        picture[segment.mask] = 0.5 * picture[segment.mask] + 0.5 * colour
    image = Image.fromarray(picture.clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(image)
    for k, segment in enumerate(perceived.segments):
        x1, y1, _, _ = segment.box
        draw.text((x1 + 2, y1 + 2), segment.name, fill=PALETTE[k % len(PALETTE)], stroke_width=2, stroke_fill=(0, 0, 0))
    for i, d in enumerate(perceived.detections):
        x1, y1, x2, y2 = d.box
        draw.rectangle((x1, y1, max(x1, x2 - 1), max(y1, y2 - 1)), outline=(255, 255, 0), width=2)
        text = f"{d.label} {d.score:.2f}" + (f" > {perceived.names[i]}" if i in perceived.names else "")
        draw.text((x1 + 2, max(0, y1 - 12)), text, fill=(255, 255, 0), stroke_width=2, stroke_fill=(0, 0, 0))
    return image
