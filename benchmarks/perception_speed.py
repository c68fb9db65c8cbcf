"""Milliseconds per frame of the CPU perception adapters at 224x224 and 600x600 (median of N runs).

Detectors: CenterNet and NanoDet (the real ONNX weights in ../shared/models/detectors/) on the three
real AI2-THOR frames (600x600, and the same frames resized to 224x224), and a YOLOv8n ONNX export
(``--yolo PATH``; without it a random-weights yolov8n is exported at 640 px by ultralytics in a temp
folder when ultralytics is installed: random weights cost the same time as trained ones). Each at 1
and 2 onnxruntime threads, 2 both with workers that sleep when they wait (``--perception-spin off``) and
with workers that spin while a frame's run lasts (``run``). The ``support`` namer and the
``depth-plane`` segmenter run on rendered frames of the real scenes with the oracle's boxes (their
cost does not depend on who drew the boxes).

Usage: python benchmarks/perception_speed.py [--runs 20] [--yolo yolov8n.onnx] [--out benchmarks/reports/perception_speed.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from frames import ROOT, SHARED, real_frames, write_report
from hsgon_local.adapters.depth.depth_plane import DepthPlaneSegmenter
from hsgon_local.adapters.depth.support import SupportWorkspaceNamer
from hsgon_local.adapters.onnx.detectors import CenterNetDetector, NanoDetDetector, YoloOnnxDetector
from hsgon_local.adapters.oracle.perception import OracleDetector
from hsgon_local.adapters.ultralytics.random_model import offline_settings, random_onnx_export

from hsgon_local.envs.calibration import CALIBRATION_SCENE_STEP, CALIBRATION_SIZE
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.types import Intrinsics, Observation, Pose
from hsgon_local.world.scenes import load_scenes

SIZES = (224, 600)


def rendered_frames(size: int) -> list[Observation]:
    scenes = load_scenes(os.environ.get("HSGON_ITHOR_SCENES", SHARED / "ithor" / "ithor_kitchens_bedrooms_v1.json.gz"))
    env = OfflineEnvironment(scenes, Intrinsics(size, size, 90.0))
    frames = []
    for name in ("FloorPlan1", "FloorPlan2", "FloorPlan301"):
        start = scenes[name].agent_start
        frames += [env.reset(name, Pose(start.x, start.y, start.z, (start.yaw + yaw) % 360, 30.0)) for yaw in (0, 120, 240)]
    return frames


CPU_224: dict[str, float] = {}  # CPU ms per 224x224 frame at 1 thread, by adapter: for the per-scan estimate


def cell(wall_and_cpu: tuple[float, float]) -> str:
    return f"{wall_and_cpu[0]:.1f} / {wall_and_cpu[1]:.1f}"


def median_ms(work: Callable[[Observation], object], frames: list[Observation], runs: int) -> tuple[float, float]:
    """'wall / CPU' medians in ms: CPU time (all the process's threads) barely moves when the machine is busy."""
    work(frames[0])  # warm-up: onnxruntime allocates its arena on the first run
    walls, cpus = [], []
    for k in range(runs):
        frame = frames[k % len(frames)]
        wall, cpu = time.perf_counter(), time.process_time()
        work(frame)
        walls.append((time.perf_counter() - wall) * 1000.0)
        cpus.append((time.process_time() - cpu) * 1000.0)
    return statistics.median(walls), statistics.median(cpus)


def yolo_export(folder: Path) -> Path | None:
    try:
        import torch  # noqa: F401
        import ultralytics  # noqa: F401
    except ImportError:
        return None
    offline_settings(folder)
    return random_onnx_export(folder, 640)


# --perception-spin: off sleeps a waiting worker at once, run lets it spin while a frame's run lasts
THREADS_AND_SPIN = ((1, "off"), (2, "off"), (2, "run"))


def detector_rows(runs: int, yolo: Path | None, int8: Path | None = None) -> list[str]:
    models = SHARED / "models" / "detectors"
    builders: list[tuple[str, Callable[[int, str], object]]] = [
        ("CenterNet (512x512 input)", lambda t, s: CenterNetDetector(models / "centernet_coco80.onnx", threads=t, spin=s)),
        ("NanoDet (416x416 input)", lambda t, s: NanoDetDetector(models / "nanodet_coco80.onnx", threads=t, spin=s)),
    ]
    if int8 is not None:
        builders.insert(1, ("CenterNet int8 (512x512 input)", lambda t, s: CenterNetDetector(int8, threads=t, spin=s)))
    if yolo is not None:
        builders.append(("YOLOv8n ONNX (640x640 input, random weights)",
                         lambda t, s: YoloOnnxDetector(yolo, threads=t, spin=s)))
    frames = {size: real_frames(size) for size in SIZES}
    rows = []
    for label, build in builders:
        for threads, spin in THREADS_AND_SPIN:
            detector = build(threads, spin)
            cells = [median_ms(detector.detect, frames[size], runs) for size in SIZES]  # type: ignore[attr-defined]
            if threads == 1:
                CPU_224[label.split(" (")[0]] = cells[0][1]
            how = f"{threads}" if threads == 1 else f"{threads}, spin {spin}"
            rows.append(f"| {label} | real iTHOR frames | {how} | " + " | ".join(cell(c) for c in cells) + " |")
            print(rows[-1], flush=True)
    return rows


def box_iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    width = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    height = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = width * height
    return inter / max((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter, 1)


AGREEMENT_YAWS = (45.0, 135.0, 225.0, 315.0)


def held_out_views() -> list[Observation]:
    """Offline-world views the int8 calibration never saw: four yaws (between the calibration's) from the start of
    the scenes halfway between its every-sixth scenes, 224 x 224, as the episodes render them."""
    scenes = load_scenes()
    env = OfflineEnvironment(scenes, Intrinsics(CALIBRATION_SIZE, CALIBRATION_SIZE, 90.0))
    views = []
    for name in sorted(scenes)[CALIBRATION_SCENE_STEP // 2 :: CALIBRATION_SCENE_STEP]:
        start = scenes[name].agent_start
        views += [env.reset(name, Pose(start.x, start.y, start.z, (start.yaw + yaw) % 360, 30.0)) for yaw in AGREEMENT_YAWS]
    return views


def matched(reference: list, ours: list) -> int:
    """Detections of ``reference`` found again in ``ours``: same label, IoU >= 0.5, each matched once, best IoU first."""
    pairs = sorted(((box_iou(r.box, o.box), i, j) for i, r in enumerate(reference) for j, o in enumerate(ours)
                    if r.label == o.label), reverse=True)
    used_r: set[int] = set()
    used_o: set[int] = set()
    for iou, i, j in pairs:
        if iou >= 0.5 and i not in used_r and j not in used_o:
            used_r.add(i)
            used_o.add(j)
    return len(used_r)


def agreement_lines(int8: Path) -> list[str]:
    """The int8 CenterNet against the float one on the real frames and on held-out offline-world views: the float
    detections it finds again (``matched``) and its detections the float model has."""
    floating = CenterNetDetector(SHARED / "models" / "detectors" / "centernet_coco80.onnx")
    quantised = CenterNetDetector(int8)
    lines = ["## int8 CenterNet against the float model", "",
             "| frames | float detections | int8 detections | matched (label, IoU >= 0.5) | recall of float | precision |",
             "|---|---:|---:|---:|---:|---:|"]
    views = held_out_views()
    frame_sets = [(f"3 real frames at {size}²", real_frames(size)) for size in SIZES]
    frame_sets.append((f"{len(views)} offline-world views at 224² (scenes and yaws the calibration doesn't use)", views))
    for label, frames in frame_sets:
        found = made = agreed = 0
        for frame in frames:
            reference, ours = floating.detect(frame), quantised.detect(frame)
            found, made, agreed = found + len(reference), made + len(ours), agreed + matched(reference, ours)
        recall, precision = agreed / max(found, 1), agreed / max(made, 1)
        lines.append(f"| {label} | {found} | {made} | {agreed} | {recall:.2f} | {precision:.2f} |")
    return lines + ["", *INT8_NOTES, ""]


INT8_NOTES = [
    "The int8 CenterNet is `hsgon models quantize centernet-coco80 --type int8` (onnxruntime static quantisation, "
    "QDQ, per-channel int8 weights, uint8 activations, min/max calibration on the offline-world views of "
    "`envs.calibration`; the head's output convolutions and decoding stay float), run here with `HSGON_MODELS_DIR` "
    "pointing at the folder it was written to. It is an option, not the local profile's detector: it finds too few "
    "of the float model's detections, on the offline world's own views as on the real frames, and it is not twice "
    "as fast (the float head and decoding it keeps are about a fifth of the float model's time). No calibration "
    "choice fixes it (`int8_variants.md`: Percentile, Entropy, 7-bit or uint8 weights, only the convolutions, "
    "QOperator): the float model's activations have outliers (in the early ReLU blocks a tensor's largest value is "
    "50-100 times its standard deviation: the expand output of the second block reaches 130 with a standard "
    "deviation of 2.6), so one uint8 scale per tensor leaves the typical values a few levels. Per-channel "
    "activation scales, cross-layer equalisation or quantisation-aware training would be the fix; onnxruntime's "
    "static quantisation offers none of them.",
]


WORKSPACES = ["dining table", "bed", "sink", "refrigerator", "chair"]


def depth_cells(size: int, runs: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """(support namer ms, depth-plane ms) on rendered frames of one size, with the oracle's boxes."""
    oracle, namer, segmenter = OracleDetector(), SupportWorkspaceNamer(), DepthPlaneSegmenter()
    frames = rendered_frames(size)
    boxes = {id(f): oracle.detect(f) for f in frames}

    def segment(frame: Observation) -> object:
        segmenter.use_detections(boxes[id(frame)])
        return segmenter.segment(frame, WORKSPACES)

    return median_ms(lambda f: namer.infer(f, boxes[id(f)]), frames, runs), median_ms(segment, frames, runs)


def depth_rows(runs: int) -> list[str]:
    cells = [depth_cells(size, runs) for size in SIZES]
    CPU_224["support"], CPU_224["depth-plane"] = cells[0][0][1], cells[0][1][1]
    where = "rendered real scenes, oracle boxes"
    rows = [
        f"| support namer (numpy) | {where} | 1 | {cell(cells[0][0])} | {cell(cells[1][0])} |",
        f"| depth-plane segmenter (numpy), 5 names | {where} | 1 | {cell(cells[0][1])} | {cell(cells[1][1])} |",
    ]
    for row in rows:
        print(row, flush=True)
    return rows


def scan_budget() -> list[str]:
    """What a 12-view scan at 224x224 costs a robot in CPU time, one thread, per detector + support + depth-plane."""
    lines = ["## A 12-view scan at 224x224 on a robot (CPU time, 1 thread)", ""]
    rest = CPU_224.get("support", 0.0) + CPU_224.get("depth-plane", 0.0)
    for detector in ("CenterNet", "NanoDet", "YOLOv8n ONNX"):
        if detector in CPU_224:
            per_view = CPU_224[detector] + rest
            lines.append(
                f"- {detector} + support + depth-plane: {per_view:.0f} ms of CPU a view, {12 * per_view / 1000:.2f} s "
                "a scan of 12 views, views one after another."
            )
    lines.append(
        "- Not counted: the text encoder (MiniLM, ~15 ms for 10 texts), graph update and ranking. The paper's "
        "perception ran on a GPU server; for comparison, GroundingDINO and SAM2 hiera-t cost 2.6 s and 1.7 s a "
        "frame on these cores (random weights, ../shared/docs/ENVIRONMENT.md)."
    )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--yolo", type=Path, default=None, help="a YOLOv8/YOLO11 ONNX export (default: build one)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports" / "perception_speed.md")
    parser.add_argument("--int8", default=None, help="the int8 CenterNet (a path or registry name: `hsgon models "
                        "quantize centernet-coco80 --type int8` makes centernet-coco80-int8)")
    args = parser.parse_args(argv)
    header = [
        "| adapter | frames | threads (spin) | 224² ms (wall / CPU) | 600² ms (wall / CPU) |",
        "|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as scratch:
        yolo = args.yolo or yolo_export(Path(scratch))
        print(*header, sep="\n")
        load_before = os.getloadavg()[0]
        int8 = None
        if args.int8:
            from hsgon_local.models.files import resolve_model

            int8 = resolve_model(args.int8, "detector", "--int8", "onnx")
        rows = detector_rows(args.runs, yolo, int8) + depth_rows(args.runs)
        agreement = agreement_lines(int8) if int8 is not None else []
        load = (load_before + os.getloadavg()[0]) / 2
    report = [
        "# Perception speed on CPU (ms per frame, median)",
        "",
        f"Command: `python benchmarks/perception_speed.py --runs {args.runs}"
        f"{' --int8 ' + args.int8 if args.int8 else ''}` on {platform.machine()}, "
        f"{os.cpu_count()} cores shared with other work, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d', time.gmtime())}, 1-minute load average {load:.1f} during the run (other "
        f"engineers' jobs: with a load above the core count, 2 threads can be slower than 1). "
        f"Median of {args.runs} runs after one warm-up run; "
        "the detectors resize every frame to their fixed input, so the frame size changes only the resize. "
        "Each cell is wall-clock / CPU time (all threads of the process): on a busy machine the wall time "
        "grows with the load and the CPU time stays near what the work costs; with 2 threads the CPU time "
        "counts both. The support namer and depth-plane segmenter run in numpy (one thread). With 2 threads the "
        "ONNX detectors default to workers that sleep when they wait (`--perception-spin off`); `run` lets them "
        "spin between the operators of one frame and stops them when the frame is done, which only a quiet "
        "machine can judge (on a busy one the spinning worker competes with the thread it waits for).",
        "",
        *header,
        *rows,
        "",
        *scan_budget(),
        "",
        *agreement,
        "Regenerate: `benchmarks/regenerate.sh perception_speed` (its entry in that script holds the exact commands).",
        "",
    ]
    return write_report(args.out, report)


if __name__ == "__main__":
    raise SystemExit(main())
