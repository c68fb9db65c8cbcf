"""Record a short RGB-D sequence from the offline world, as a robot's camera would give it.

The agent (flat-colour perception, see ``flat_colour_perception.py``) drives the offline world through the
robot API for one episode; every frame it saw is written to a folder:

    sequence.json                 scene, target, setting, seed, free space, grid size, camera
    frame_000_rgb.png             8-bit RGB
    frame_000_depth.png           16-bit greyscale, millimetres (0 = no reading)
    frame_000_meta.json           pose, intrinsics, and the action the agent answered

The depth the agent is fed is the millimetre image itself, so replaying the folder (``robot_loop.py``)
gives the same actions. A 224 x 224 frame takes ~15-25 kB; the default 2 scans (24 frames) stay under 1 MB.

    .venv/bin/python examples/record_sequence.py --out out/sequence [--scene FloorPlan1 --target Bread]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import flat_colour_perception  # noqa: E402

from hsgon_local.evaluation.runs import make_environment  # noqa: E402
from hsgon_local.mapping.free_space import sight_mask  # noqa: E402
from hsgon_local.robot import RobotAgent, depth_to_mm, encode_png  # noqa: E402
from hsgon_local.types.vocabulary import natural_name  # noqa: E402

MAX_FRAMES = 200


def drive(env: Any, act: Any, max_moves: int, max_step_metres: float | None, frames: int = MAX_FRAMES,
          before: Callable[[Any], dict] | None = None) -> list[dict]:
    """Run the agent (``act(rgb, depth_mm, pose, intrinsics) -> RobotAction``) on the environment until
    ``max_moves`` navigate-to actions were carried out; the log of (observation, action) per frame. ``before``
    runs on each observation ahead of ``act`` (a growing map's update) and what it returns is logged with it."""
    observation = env.observe()
    log: list[dict] = []
    moves = 0
    while moves < max_moves and len(log) < frames:
        extra = before(observation) if before is not None else {}
        depth_mm = depth_to_mm(observation.depth)
        action = act(observation.rgb, depth_mm, observation.pose, observation.intrinsics)
        log.append({"rgb": observation.rgb, "depth_mm": depth_mm, "pose": observation.pose,
                    "intrinsics": observation.intrinsics, "action": action.to_json(), **extra})
        if action.kind == "rotate":
            observation = env.rotate(action.degrees)
            continue
        # an agent without a given map planned its own way (the world refuses a step it can't take)
        path = action.path if action.path is not None else env.grid.path(env.pose.xz, action.point)
        env.follow_path(path, max_step_metres)
        observation = env.look_at(*action.look_at)
        moves += 1
    return log


class GrowingMap:
    """A robot's occupancy map as it grows: the reachable points in line of sight (within the setting's depth
    range) of every position the robot has been at so far, the way a mapping stack adds what it has seen."""

    def __init__(self, env: Any, depth_range: float | None) -> None:
        self.env, self.depth_range = env, depth_range
        self.seen = np.zeros(len(env.grid.points), dtype=bool)
        self._positions: set[tuple[float, float]] = set()

    def points(self, observation: Any) -> list[list[float]]:
        position = observation.pose.xz
        if position not in self._positions:
            self._positions.add(position)
            self.seen |= sight_mask(self.env.grid, position, self.depth_range)
        return self.env.grid.points[self.seen].round(4).tolist()


def record(out: Path, scene: str, target: str, setting: str = "constrained", seed: int = 0, moves: int = 2,
           growing_map: bool = False) -> dict:
    """Drive one episode and write its frames. ``growing_map``: the robot's free space is only what it has seen
    so far (``GrowingMap``), sent with every frame (``free_space`` in its meta) as a robot's mapping stack would."""
    from hsgon_local.types.protocol import SETTINGS

    config = flat_colour_perception.flat_colour_config(scene, setting=setting)
    env = make_environment(config.environment)
    observation = env.reset(scene)
    robot = RobotAgent(config)
    grower = GrowingMap(env, SETTINGS[setting].depth_range) if growing_map else None
    free_space = grower.points(observation) if grower is not None else env.grid.points.round(4).tolist()
    robot.reset(natural_name(target), free_space, setting, seed, env.grid.grid_size)

    def grow(observation: Any) -> dict:
        assert grower is not None
        points = grower.points(observation)
        robot.update_free_space(points)
        return {"free_space": points}

    log = drive(env, robot.act, moves, SETTINGS[setting].max_step_metres, before=grow if grower else None)
    out.mkdir(parents=True, exist_ok=True)
    camera = log[0]["intrinsics"]
    sequence = {"scene": scene, "target": natural_name(target), "setting": setting, "seed": seed,
                "grid_size": env.grid.grid_size, "free_space": free_space, "frames": len(log),
                "intrinsics": {"width": camera.width, "height": camera.height, "vfov_deg": camera.vfov_deg}}
    for i, entry in enumerate(log):
        (out / f"frame_{i:03d}_rgb.png").write_bytes(encode_png(entry["rgb"]))
        (out / f"frame_{i:03d}_depth.png").write_bytes(encode_png(entry["depth_mm"]))
        meta = {"pose": entry["pose"].to_dict(), "intrinsics": sequence["intrinsics"], "action": entry["action"]}
        if "free_space" in entry:
            meta["free_space"] = entry["free_space"]
        (out / f"frame_{i:03d}_meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    (out / "sequence.json").write_text(json.dumps(sequence, sort_keys=True) + "\n")
    return sequence


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the sequence")
    parser.add_argument("--scene", default="FloorPlan1")
    parser.add_argument("--target", default="Bread", help="AI2-THOR object type the agent looks for")
    parser.add_argument("--setting", default="constrained", choices=("constrained", "unconstrained"))
    parser.add_argument("--moves", type=int, default=2, help="navigate-to actions to record (a scan follows each)")
    parser.add_argument("--growing-map", action="store_true",
                        help="send only the free space seen so far, with every frame (a robot mapping as it drives)")
    args = parser.parse_args(argv)
    if not 1 <= args.moves <= 5:
        parser.error("--moves must be 1..5 (each adds a 12-frame scan)")
    if args.out.exists() and any(args.out.iterdir()):
        parser.error(f"--out {args.out} is not empty; give a new folder")
    sequence = record(args.out, args.scene, args.target, args.setting, moves=args.moves, growing_map=args.growing_map)
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(f"{sequence['frames']} frames of {args.scene} -> {args.out} ({size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
