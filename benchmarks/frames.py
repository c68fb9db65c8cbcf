"""What the perception benchmarks share: where shared/ is, and its real iTHOR frames at a given size."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from PIL import Image

from hsgon_local.types import Intrinsics, Observation, Pose

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HSGON_SHARED", ROOT.parent / "shared"))


def real_frames(size: int) -> list[Observation]:
    """shared/ithor/frames' photos (frames_index.json's order) resized to size x size, with a blank depth."""
    folder = SHARED / "ithor" / "frames"
    index = json.loads((folder / "frames_index.json").read_text())
    frames = []
    for entry in index:
        rgb = Image.open(folder / entry["file"]).convert("RGB")
        rgb = np.asarray(rgb if rgb.size == (size, size) else rgb.resize((size, size), Image.BILINEAR))
        frames.append(Observation(rgb, np.zeros((size, size), np.float32), Pose(0, 0, 0), Intrinsics(size, size, 90.0)))
    return frames


def write_report(path: Path, lines: list[str]) -> int:
    """Write a benchmark's Markdown page (its folder made) and say where; the script's exit status."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {path}")
    return 0
