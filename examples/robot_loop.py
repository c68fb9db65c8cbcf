"""A robot's control loop over the HSG-ON library API, on a recorded RGB-D sequence.

Each frame of the folder (``record_sequence.py`` writes one) is read as a robot driver would hand it over
(an RGB image, a 16-bit depth image in millimetres, the pose and the camera), passed to ``RobotAgent.act``,
and the answer printed: a rotation to make, or a point to drive to. On a recording the robot can't really
move, so the loop checks that every answer equals the one recorded (the agent is deterministic) and says
where it would have driven. The graph and the per-stage timings are printed at the end.

    .venv/bin/python examples/robot_loop.py [FOLDER] [--config run.toml] [--growing-map]

``--growing-map`` (recorded with ``record_sequence.py --growing-map``, or on the fly): every frame carries only
the free space the robot had seen so far; the loop hands it to ``RobotAgent.update_free_space`` before the frame,
as a robot whose occupancy map grows while it drives would, and the answers must still equal the recorded ones.

Without FOLDER a sequence is recorded on the fly into a temporary folder. Without ``--config`` the agent
uses the flat-colour perception of the recorded scene (a real robot names its detector, LVLM and segmenter
in the config file, e.g. ``hsgon config show --toml > run.toml``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import flat_colour_perception  # noqa: E402

from hsgon_local.robot import RobotAgent, decode_png  # noqa: E402


def replay(folder: Path, robot: RobotAgent) -> list[dict]:
    """Feed every recorded frame to the robot; the answers, each beside the recorded one."""
    sequence = json.loads((folder / "sequence.json").read_text())
    robot.reset(sequence["target"], sequence["free_space"], sequence["setting"], sequence["seed"],
                sequence["grid_size"])
    answers = []
    for i in range(sequence["frames"]):
        rgb = decode_png((folder / f"frame_{i:03d}_rgb.png").read_bytes(), "rgb", depth=False)
        depth_mm = decode_png((folder / f"frame_{i:03d}_depth.png").read_bytes(), "depth", depth=True)
        meta = json.loads((folder / f"frame_{i:03d}_meta.json").read_text())
        if "free_space" in meta:  # a growing map: the free space seen so far comes with the frame
            robot.update_free_space(meta["free_space"])
        action = robot.act(rgb, depth_mm, meta["pose"], meta["intrinsics"])
        answers.append({"frame": i, "action": action.to_json(), "recorded": meta.get("action")})
    return answers


def frame_free_space(folder: Path, frame: int) -> list[list[float]]:
    """The free space a recorded frame carries (a growing-map recording), or the sequence's own."""
    meta = json.loads((folder / f"frame_{frame:03d}_meta.json").read_text())
    return meta.get("free_space") or json.loads((folder / "sequence.json").read_text())["free_space"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, nargs="?", help="a recorded sequence (default: record one now)")
    parser.add_argument("--config", type=Path, help="run configuration TOML (default: flat-colour perception)")
    parser.add_argument("--growing-map", action="store_true",
                        help="record the sequence (without FOLDER) with only the free space seen so far at each frame")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hsgon-sequence-") as tmp:
        folder = args.folder
        if folder is None:
            import record_sequence

            folder = Path(tmp)
            record_sequence.record(folder, "FloorPlan1", "Bread", growing_map=args.growing_map)
        scene = json.loads((folder / "sequence.json").read_text())["scene"]
        robot = (RobotAgent.from_config_file(args.config) if args.config
                 else RobotAgent(flat_colour_perception.flat_colour_config(scene)))
        answers = replay(folder, robot)
    same = 0
    for answer in answers:
        action = answer["action"]
        same += action == answer["recorded"]
        if action["action"] == "rotate":
            print(f"frame {answer['frame']:3d}: rotate {action['degrees']:+.0f} deg")
        else:
            print(f"frame {answer['frame']:3d}: navigate to {action['point']} ({action['goal']} "
                  f"{action['node_name'] or ''} {action['node_id'] or ''}".rstrip() + ")")
    graph = robot.graph()
    print(f"graph: {len(graph['workspaces'])} workspaces, {len(graph['objects'])} objects: "
          + ", ".join(f"{w['name']}({len(w['objects'])})" for w in graph["workspaces"]))
    for stage, totals in robot.timings()["stages"].items():
        print(f"  {stage:8s} {totals['calls']:4d} calls {1000 * totals['seconds'] / max(1, totals['calls']):7.2f} ms/call")
    print(f"{same}/{len(answers)} answers equal the recorded ones")
    return 0 if same == len(answers) else 1


if __name__ == "__main__":
    sys.exit(main())
