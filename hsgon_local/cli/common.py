"""Options and output helpers every subcommand shares."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from hsgon_local.scenes import SCENES_ENV_VAR, SceneSet, default_scenes_path, load_scenes
from hsgon_local.types import Intrinsics, Pose


def add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenes",
        metavar="PATH",
        default=None,
        help=f"scene file (.json/.json.gz); default ${SCENES_ENV_VAR}, else the built-in demo scenes",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def scenes_from(args: argparse.Namespace) -> SceneSet:
    return load_scenes(args.scenes or default_scenes_path())


def emit_json(value: Any) -> None:
    json.dump(value, sys.stdout, indent=2, sort_keys=True)
    sys.stdout.write("\n")


def parse_pose(text: str) -> Pose:
    """``x,z[,yaw[,horizon]]`` (agent y comes from the scene's start)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--pose wants x,z[,yaw[,horizon]] in metres/degrees, got {text!r}") from exc
    if not 2 <= len(values) <= 4:
        raise argparse.ArgumentTypeError(f"--pose wants 2 to 4 numbers (x,z[,yaw[,horizon]]), got {text!r}")
    x, z, yaw, horizon = (values + [0.0, 0.0])[:4]
    return Pose(x, float("nan"), z, yaw % 360.0, horizon)


def camera(width: int, height: int, fov: float = 90.0) -> Intrinsics:
    """Intrinsics from command-line numbers; a bad size or field of view is a user error."""
    from hsgon_local.cli import UserError

    try:
        return Intrinsics(width, height, fov)
    except ValueError as exc:
        raise UserError(f"bad camera settings (--width/--height/--fov): {exc}") from None
