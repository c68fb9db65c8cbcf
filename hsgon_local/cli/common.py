"""Options and output helpers every subcommand shares."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hsgon_local.types import Intrinsics, Pose
from hsgon_local.world.scenes import SCENES_ENV_VAR, SceneSet, default_scenes_path, load_scenes


def add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenes",
        metavar="PATH[,PATH...]",
        default=None,
        help=f"scene file (.json/.json.gz), or several separated by commas (a packaged file by its bare name, e.g. "
             f"ithor_livingrooms_bathrooms_v1.json.gz); default ${SCENES_ENV_VAR}, else the built-in scenes",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def scenes_from(args: argparse.Namespace) -> SceneSet:
    return load_scenes(args.scenes or default_scenes_path())


def emit_json(value: Any) -> None:
    json.dump(value, sys.stdout, indent=2, sort_keys=True, allow_nan=False)
    sys.stdout.write("\n")


def parse_pose(text: str) -> Pose:
    """``x,z[,yaw[,horizon]]`` (agent y comes from the scene's start)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--pose wants x,z[,yaw[,horizon]] in metres/degrees, got {text!r}") from exc
    if not 2 <= len(values) <= 4:
        raise argparse.ArgumentTypeError(f"--pose wants 2 to 4 numbers (x,z[,yaw[,horizon]]), got {text!r}")
    if not all(math.isfinite(v) for v in values) or max(abs(v) for v in values[:2]) > 1000.0:
        raise argparse.ArgumentTypeError(f"--pose wants finite numbers, x and z within 1000 m, got {text[:80]!r}")
    if len(values) == 4 and not -90.0 <= values[3] <= 90.0:
        raise argparse.ArgumentTypeError(f"--pose horizon must be in [-90, 90] degrees, got {values[3]}")
    x, z, yaw, horizon = (values + [0.0, 0.0])[:4]
    return Pose(x, float("nan"), z, yaw % 360.0, horizon)


def camera(width: int, height: int, fov: float = 90.0) -> Intrinsics:
    """Intrinsics from command-line numbers; a bad size or field of view is a user error."""
    from hsgon_local.cli import UserError

    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise UserError(f"--width/--height must be 16..4096 pixels (larger frames exceed what the renderer and the "
                        f"models take), got {width}x{height}")
    if not math.isfinite(fov):
        raise UserError(f"--fov must be a finite number of degrees, got {fov}")
    try:
        return Intrinsics(width, height, fov)
    except ValueError as exc:
        raise UserError(f"bad camera settings (--width/--height/--fov): {exc}") from None


# ---------------------------------------------------------------- output paths, checked before work starts


def check_output_file(path: Path, option: str) -> Path:
    """A file we may write: not a directory, in a folder we can create and write (named by its option)."""
    from hsgon_local.cli import UserError

    path = Path(path).expanduser()
    if path.is_dir():
        raise UserError(f"{option} {path} is a directory; give a file name inside it")
    if path.exists() and not path.is_file():
        raise UserError(f"{option} {path} is not a regular file")
    _check_writable_folder(path.parent, option, path)
    return path


def check_output_dir(path: Path, option: str) -> Path:
    """A folder we may write pictures or reports into (created if absent)."""
    from hsgon_local.cli import UserError

    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path} is a file, not a folder; give a folder for the output")
    _check_writable_folder(path, option, path)
    return path


def _check_writable_folder(folder: Path, option: str, target: Path) -> None:
    from hsgon_local.types.files import UserFileError, check_writable_folder

    try:
        check_writable_folder(folder, option)
    except UserFileError as exc:  # named by the file the option gives, not only its folder
        raise UserFileError(str(exc).replace(f"{option} {folder}:", f"{option} {target}:", 1)) from None

