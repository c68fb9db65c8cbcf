"""The ``support`` workspace namer against the oracle on rendered frames of the real iTHOR scenes.

For every scene: the 12-view start scan of the episode protocol (yaw steps of 30 degrees, horizon
30 degrees, 224x224, vertical FOV 90) rendered by the offline world. The input boxes are the oracle
detector's (COCO-80 types), so the namer is measured alone, once with the oracle's instance masks
and once with boxes only (what CenterNet or NanoDet give). Ground truth for a detection: the scene
object that owns most of its mask, and that object's furniture-level parent (``Scene.furniture_parent``,
what the oracle LVLM names). Two rates over the detections whose object has a parent:

- same *instance*: the centroid of the plane the namer picked lies inside the parent's axis-aligned
  box grown by 5 cm (a detection the namer gives no answer for counts as a miss);
- same *name*: the namer's word equals the oracle's (``natural_name`` of the parent's type).

Usage: python benchmarks/support_namer.py [--scenes PATH] [--out benchmarks/reports/support_namer.md]
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from hsgon_local.adapters.depth.support import SupportWorkspaceNamer
from hsgon_local.adapters.oracle.perception import OracleDetector

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.types import Pose
from hsgon_local.types.vocabulary import natural_name
from hsgon_local.world.scenes import Scene, SceneSet, load_scenes

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = ROOT.parent / "shared" / "ithor" / "ithor_kitchens_bedrooms_v1.json.gz"
GROW = 0.05  # metres: tolerance around the parent's box for the instance test


def scan_poses(scene: Scene) -> list[Pose]:
    start = scene.agent_start
    return [Pose(start.x, start.y, start.z, (start.yaw + 30.0 * k) % 360.0, 30.0) for k in range(12)]


def inside_box(point: tuple[float, float, float], low: np.ndarray, high: np.ndarray) -> bool:
    p = np.asarray(point)
    return bool(np.all(p >= low - GROW) and np.all(p <= high + GROW))


def measure(scenes: SceneSet, use_masks: bool) -> dict[str, collections.Counter]:
    """Counters per room type: detections judged, same instance, same name."""
    env = OfflineEnvironment(scenes)
    detector, namer = OracleDetector(), SupportWorkspaceNamer()
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name in scenes:
        scene = scenes[name]
        env.reset(name)
        for pose in scan_poses(scene):
            observation = env.reset(name, pose)
            truth = observation.ground_truth
            detections = detector.detect(observation)
            boxes = detections if use_masks else [replace(d, mask=None) for d in detections]
            supports = namer.support_of(observation, boxes)
            for i, detection in enumerate(detections):
                owner = int(np.bincount(truth.instance_mask[detection.mask]).argmax())
                parent = scene.furniture_parent(scene.object(truth.object_ids[owner]))
                if parent is None:
                    continue
                support = supports.get(i)
                for tally in (counts[scene.room_type], counts[f"parent {parent.type}"]):
                    tally["judged"] += 1
                    if support is None:
                        tally["no answer"] += 1
                        continue
                    tally["assumed floor"] += support.kind == "assumed"
                    tally["same instance"] += inside_box(support.centre, parent.aabb_min, parent.aabb_max)
                    tally["same name"] += support.name == natural_name(parent.type)
    return counts


def table(counts: dict[str, collections.Counter]) -> list[str]:
    rooms = {k: v for k, v in counts.items() if not k.startswith("parent ")}
    parents = sorted(((k, v) for k, v in counts.items() if k.startswith("parent ")), key=lambda kv: -kv[1]["judged"])
    total = sum(rooms.values(), collections.Counter())
    off_floor = total - counts.get("parent Floor", collections.Counter())  # the floor is the easy case
    lines = [
        "| scene type | detections | same instance | same name | no answer | assumed floor (cut off) |",
        "|---|---|---|---|---|---|",
    ]
    for room, tally in [*sorted(rooms.items()), ("all", total), ("all but floor parents", off_floor), *parents]:
        n = max(1, tally["judged"])
        lines.append(
            f"| {room} | {tally['judged']} | {tally['same instance'] / n:.1%} | {tally['same name'] / n:.1%} "
            f"| {tally['no answer'] / n:.1%} | {tally['assumed floor'] / n:.1%} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=os.environ.get("HSGON_ITHOR_SCENES", str(DEFAULT_SCENES)))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "reports" / "support_namer.md"))
    args = parser.parse_args(argv)
    scenes = load_scenes(args.scenes)
    started = time.perf_counter()
    sections = []
    for label, use_masks in (("boxes only (what a COCO detector gives)", False), ("oracle instance masks", True)):
        counts = measure(scenes, use_masks)
        lines = table(counts)  # scene types, all, then by the oracle parent's type
        print(f"input: {label}", *lines, sep="\n")
        sections += [f"### Input: {label}", "", *lines, ""]
    seconds = time.perf_counter() - started
    report = [
        "# The `support` workspace namer against the oracle",
        "",
        f"Command: `python benchmarks/support_namer.py --scenes {Path(args.scenes).name}` "
        f"({len(scenes)} scenes, 12-view start scan each at horizon 30, 224x224; {seconds:.0f} s for both inputs "
        f"on {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}).",
        "",
        "Same instance: the centroid of the plane the namer picked lies in the oracle parent's box (+5 cm). "
        "Same name: the namer's word is the oracle's. A detection with no answer counts as wrong in both. "
        "See the benchmark's and `adapters/depth/support.py`'s docstrings for the method.",
        "",
        *sections,
        "Notes:",
        "",
        "- The namer's constants were chosen on these same frames (no held-out set): read the rates as a fit, "
        "not a generalisation estimate.",
        "- 'assumed floor': furniture cut off by the frame's bottom edge, named 'floor' by a prior (see "
        "`adapters/depth/support.py`, step 0), counted in the rates like any answer.",
        "- Objects on the floor (bed, chair, fridge, dining table themselves, things on the floor) are the easy "
        "case; the row 'all but floor parents' leaves them out.",
        "- Shelves and shelving units mostly fail (under 30 % same instance); why has not been analysed yet.",
        "- A sink basin's item is in the right place (same instance) but mostly named 'countertop': in several "
        "scenes the SinkBasin box itself starts at the counter's height (FloorPlan4: basin from 0.918 m, items at "
        "0.921 m), so the depth shows no basin below the rim and the inside-a-sink test can't fire.",
        "",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(report), encoding="utf-8")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
