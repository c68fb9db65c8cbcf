"""Milliseconds per frame of the box-world renderer on the 60 real iTHOR scenes, on one core.

For each scene a ``Renderer`` is built per image size (224 x 224 and 300 x 300, vertical
field of view 90 degrees) and times, as the median over R repeats (default 5):

- ``start``: ``render`` of the scene's default start pose (what the brief asks for);
- ``scan``: ``render`` of the 12 yaws 0, 30, ..., 330 at horizon 30 from the start point,
  a broader mix of views;
- ``counts``: ``visible_pixel_counts`` (no shading) of the same 12 poses.

The process pins itself to one CPU and runs numpy's thread pools with one thread (the
environment variables are set before numpy is imported). Timings on a shared machine
depend on what else runs: the report records the load average before and after.

    .venv/bin/python benchmarks/render_speed.py --scenes PATH [--repeats 5] [--out benchmarks/reports/render_speed.md]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hsgon_local.render import Renderer  # noqa: E402
from hsgon_local.scenes import load_scenes  # noqa: E402
from hsgon_local.types import Intrinsics, Pose  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = ROOT.parent / "shared" / "ithor" / "ithor_kitchens_bedrooms_v1.json.gz"
SIZES = (224, 300)
TARGET_MS = 10.0  # the budget per 224 x 224 frame


def pin_to_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def timed(fn, repeats: int) -> float:
    """Median milliseconds of ``fn()`` over ``repeats`` runs, after one warm-up run."""
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


def run(scenes_path: str, repeats: int) -> dict:
    scenes = load_scenes(scenes_path)
    results: dict = {"sizes": {}, "scenes": len(scenes)}
    for size in SIZES:
        intrinsics = Intrinsics(size, size)
        init_ms, start_ms, scan_ms, count_ms, pixels = [], [], [], [], []
        for scene in scenes.values():
            t0 = time.perf_counter()
            renderer = Renderer(scene, intrinsics)
            init_ms.append((time.perf_counter() - t0) * 1000.0)
            start = scene.agent_start
            scan = [Pose(start.x, start.y, start.z, float(yaw), 30.0) for yaw in range(0, 360, 30)]
            start_ms.append(timed(lambda r=renderer, p=start: r.render(p), repeats))
            scan_ms.append(timed(lambda r=renderer, ps=scan: [r.render(p) for p in ps], repeats) / len(scan))
            count_ms.append(timed(lambda r=renderer, ps=scan: [r.visible_pixel_counts(p) for p in ps], repeats) / len(scan))
            pixels.append(float(np.mean(renderer.render(start).instance >= 0)))
        results["sizes"][size] = {
            "init": init_ms,
            "start": start_ms,
            "scan": scan_ms,
            "counts": count_ms,
            "object_pixels": pixels,
        }
        print(
            f"{size}x{size}: start median {statistics.median(start_ms):.2f} ms, scan {statistics.median(scan_ms):.2f} ms, "
            f"counts {statistics.median(count_ms):.2f} ms, init {statistics.median(init_ms):.1f} ms",
            file=sys.stderr,
        )
    return results


def summary(values: list[float]) -> str:
    ordered = sorted(values)
    p90 = ordered[min(len(ordered) - 1, int(round(0.9 * (len(ordered) - 1))))]
    return f"{statistics.median(values):.2f} | {p90:.2f} | {max(values):.2f}"


def report(results: dict, repeats: int, pinned: str, load_before: tuple, load_after: tuple, seconds: float) -> str:
    lines = [
        "# Renderer speed on the 60 real iTHOR scenes",
        "",
        "`.venv/bin/python benchmarks/render_speed.py --scenes ../shared/ithor/ithor_kitchens_bedrooms_v1.json.gz`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"numpy {np.__version__}; one thread, {pinned}. Load average (1, 5, 15 min) before "
        f"{', '.join(f'{x:.2f}' for x in load_before)}, after {', '.join(f'{x:.2f}' for x in load_after)}; "
        f"the run took {seconds:.0f} s. Each figure is per scene the median of {repeats} timed runs after a "
        f"warm-up; the table gives the median, 90th percentile and maximum of those over the {results['scenes']} scenes.",
        "",
        "| image | what | median ms | p90 ms | max ms |",
        "|---|---|---|---|---|",
    ]
    for size, r in results["sizes"].items():
        lines.append(f"| {size}x{size} | `render`, start pose | {summary(r['start'])} |")
        lines.append(f"| {size}x{size} | `render`, 12-yaw scan at horizon 30, per frame | {summary(r['scan'])} |")
        lines.append(f"| {size}x{size} | `visible_pixel_counts`, same scan, per frame | {summary(r['counts'])} |")
        lines.append(f"| {size}x{size} | `Renderer(...)` construction, per scene | {summary(r['init'])} |")
    start_224 = statistics.median(results["sizes"][224]["start"])
    verdict = "within" if start_224 <= TARGET_MS else "over"
    lines += [
        "",
        f"Median start-pose frame at 224x224: {start_224:.2f} ms, {verdict} the {TARGET_MS:.0f} ms budget. Objects cover "
        f"{100 * statistics.median(results['sizes'][224]['object_pixels']):.0f}% of the start frame's pixels (median); "
        "the rest is walls, floor and ceiling.",
        "",
        "The machine is shared with other work, so the numbers move with its load (above); rerun the script "
        "to refresh them.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=str(DEFAULT_SCENES), help="the iTHOR scene file")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None, help="write the markdown report here")
    args = parser.parse_args(argv)
    pinned = pin_to_one_core()
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    results = run(args.scenes, args.repeats)
    text = report(results, args.repeats, pinned, load_before, os.getloadavg(), time.perf_counter() - t0)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
