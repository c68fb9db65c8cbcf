"""Per-frame cost of ``HierarchicalSceneGraph.merge`` against graph size: linear scan vs spatial index.

Builds synthetic graphs of 50 to 10,000 objects at a constant density (a kitchen's: 3 objects and
0.75 workspaces per square metre, so a bigger graph is a bigger building, not a denser room),
then times merging one frame's local graph (8 objects seen again, 4 new ones, 2 workspaces seen
again) into a fresh copy of each graph, median of the repeats, with both candidate searches in the
same run: the linear scan over every node of the old code, and the x-z grid hash the graph uses.
Every frame's merge results (report, node ids, the graph's dict and JSON) are compared between
the two; the run fails if they differ.

    .venv/bin/python benchmarks/graph_scaling.py [--sizes 50,100,...,10000] [--repeats 15] [--seed 0]
        [--out benchmarks/reports/graph_scaling.md]
"""

from __future__ import annotations

import argparse
import copy
import gc
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.bench.latency import cpu_description
from hsgon_local.graph.local_graph import LocalObject, LocalSceneGraph, LocalWorkspace
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph, MergeReport

OBJECT_DENSITY = 3.0  # objects per square metre
SPACING = 1.0 / math.sqrt(OBJECT_DENSITY)  # the lattice the objects stand on (0.58 m: no two associate)
LABELS = ("cup", "bowl", "bottle", "apple", "knife", "fork", "spoon", "book", "vase", "plant", "laptop", "remote",
          "clock", "banana", "orange", "cell phone", "toaster", "chair", "scissors", "teddy bear")
NEW_LABELS = ("wine glass", "sandwich", "donut", "pizza")  # never on the lattice: a new object stays new
WORKSPACE_NAMES = ("countertop", "dining table", "shelf", "desk", "side table")
DEFAULT_SIZES = (50, 100, 200, 500, 1000, 2000, 5000, 10000)


def box_points(rng: np.random.Generator, centre: np.ndarray, size: float, count: int = 150) -> np.ndarray:
    return centre + rng.uniform(-size / 2, size / 2, size=(count, 3))


def surface_points(rng: np.random.Generator, x: float, z: float, width: float, y: float) -> np.ndarray:
    xz = rng.uniform(-width / 2, width / 2, size=(300, 2)) + (x, z)
    return np.column_stack([xz[:, 0], np.full(len(xz), y), xz[:, 1]])


def lattice(count: int) -> np.ndarray:
    """(count, 2) x-z lattice positions, row by row, of a square region at the density."""
    side = math.ceil(math.sqrt(count))
    cells = np.arange(count)
    return np.column_stack([cells % side, cells // side]).astype(float) * SPACING


def build_graph(count: int, rng: np.random.Generator) -> HierarchicalSceneGraph:
    """A graph of ``count`` objects on the lattice, each on the workspace of its 2 x 2 lattice block."""
    positions = lattice(count)
    graph = HierarchicalSceneGraph()
    blocks: dict[tuple[int, int], list[int]] = {}
    for i, (x, z) in enumerate(positions):
        blocks.setdefault((int(round(x / SPACING)) // 2, int(round(z / SPACING)) // 2), []).append(i)
    for (bx, bz), members in blocks.items():  # one local graph per block: a workspace and its objects
        centre = positions[members].mean(axis=0)
        height = 0.45 + 0.45 * rng.random()
        workspace = LocalWorkspace(WORKSPACE_NAMES[(bx + bz) % len(WORKSPACE_NAMES)], (0, 0, 1, 1),
                                   surface_points(rng, centre[0], centre[1], 1.5 * SPACING, height))
        objects = [LocalObject(LABELS[i % len(LABELS)], (0, 0, 1, 1),
                               box_points(rng, np.array([positions[i][0], height + 0.1, positions[i][1]]),
                                          0.08 + 0.2 * rng.random()), workspace.name)
                   for i in members]
        graph.merge(LocalSceneGraph(objects, [workspace], {k: 0 for k in range(len(objects))}))
    assert len(graph.objects) == count, f"the lattice made {len(graph.objects)} nodes, not {count}"
    return graph


def frame(graph: HierarchicalSceneGraph, rng: np.random.Generator) -> LocalSceneGraph:
    """One view: 8 objects near a random spot seen again (1 cm noise), 4 new ones, their 2 workspaces."""
    nodes = list(graph.objects.values())
    positions = np.array([(n.position[0], n.position[2]) for n in nodes])
    spot = positions[rng.integers(len(positions))]
    nearest = np.argsort(np.hypot(*(positions - spot).T), kind="stable")[:8]
    objects = [LocalObject(nodes[i].name, (0, 0, 1, 1), nodes[i].points + rng.normal(0, 0.01, nodes[i].points.shape),
                           None) for i in nearest]
    for k in range(4):
        centre = np.array([spot[0] + SPACING / 2, 1.0 + 0.3 * k, spot[1] + SPACING / 2])
        objects.append(LocalObject(NEW_LABELS[k], (0, 0, 1, 1), box_points(rng, centre, 0.1), None))
    workspaces = [LocalWorkspace(w.name, (0, 0, 1, 1), w.points + rng.normal(0, 0.01, w.points.shape))
                  for w in _workspaces_of(graph, [nodes[i] for i in nearest[:2]])]
    return LocalSceneGraph(objects, workspaces, {})


def _workspaces_of(graph: HierarchicalSceneGraph, nodes: list) -> list:
    ids = list(dict.fromkeys(n.workspace_id for n in nodes if n.workspace_id is not None))
    return [graph.workspaces[i] for i in ids]


def outcome(report: MergeReport, graph: HierarchicalSceneGraph) -> tuple:
    return (report.new_workspaces, report.merged_workspaces, report.new_objects, report.matched_objects,
            report.object_ids, report.fused_objects, graph.to_paper_dict(), graph.dumps())


def time_merge(graph: HierarchicalSceneGraph, local: LocalSceneGraph, spatial_index: bool) -> tuple[float, tuple]:
    copy_ = copy.deepcopy(graph)
    copy_.spatial_index = spatial_index
    gc.collect()  # the copy's garbage is not the merge's cost; a collection inside would scan every node
    gc.disable()
    try:
        started = time.perf_counter()
        report = copy_.merge(local)
        seconds = time.perf_counter() - started
    finally:
        gc.enable()
    return seconds, outcome(report, copy_)


def measure(sizes: list[int], repeats: int, seed: int) -> list[dict[str, float]]:
    rows = []
    for count in sizes:
        rng = np.random.default_rng(seed + count)
        graph = build_graph(count, rng)
        times: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(repeats):
            local = frame(graph, rng)
            # the same frame into a fresh copy of the same graph, both ways
            linear_seconds, linear_result = time_merge(graph, local, spatial_index=False)
            index_seconds, index_result = time_merge(graph, local, spatial_index=True)
            if index_result != linear_result:
                raise SystemExit(f"{count} objects: the spatial index gave a different merge than the linear scan")
            times[False].append(linear_seconds)
            times[True].append(index_seconds)
        rows.append({"objects": count, "workspaces": len(graph.workspaces),
                     "linear_ms": 1000 * statistics.median(times[False]),
                     "index_ms": 1000 * statistics.median(times[True]),
                     "linear_min_ms": 1000 * min(times[False]), "index_min_ms": 1000 * min(times[True])})
        print(f"{count:>6} objects: linear {rows[-1]['linear_ms']:.2f} ms, index {rows[-1]['index_ms']:.2f} ms",
              file=sys.stderr)
    return rows


def growth_exponent(rows: list[dict[str, float]], key: str) -> float:
    """The slope of log(time) against log(objects): 1 is linear growth, 0 is none."""
    x = np.log([r["objects"] for r in rows])
    y = np.log([r[key] for r in rows])
    return float(np.polyfit(x, y, 1)[0])


def chart(rows: list[dict[str, float]]) -> Image.Image:
    """Log-log curves of milliseconds per frame against objects, one per implementation."""
    width, height, left, right, top, bottom = 640, 400, 70, 20, 30, 50
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    xs = np.log10([r["objects"] for r in rows])
    values = [r[k] for r in rows for k in ("linear_ms", "index_ms")]
    y_low, y_high = math.floor(math.log10(min(values))), math.ceil(math.log10(max(values)))

    def point(x: float, ms: float) -> tuple[float, float]:
        px = left + (x - xs[0]) / max(1e-9, xs[-1] - xs[0]) * (width - left - right)
        py = top + (y_high - math.log10(ms)) / max(1e-9, y_high - y_low) * (height - top - bottom)
        return px, py

    for decade in range(y_low, y_high + 1):
        _, py = point(xs[0], 10.0**decade)
        draw.line([(left, py), (width - right, py)], fill=(225, 225, 225))
        draw.text((8, py - 6), f"{10.0**decade:g} ms", fill="black")
    for row, x in zip(rows, xs, strict=True):
        px, _ = point(x, 10.0**y_low)
        draw.text((px - 12, height - bottom + 8), str(row["objects"]), fill="black")
    for key, colour, label in (("linear_ms", (200, 60, 40), "linear scan"), ("index_ms", (40, 90, 200), "x-z grid")):
        points = [point(x, r[key]) for r, x in zip(rows, xs, strict=True)]
        draw.line(points, fill=colour, width=3)
        for px, py in points:
            draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=colour)
        draw.text((points[-1][0] - 70, points[-1][1] - 16), label, fill=colour)
    draw.text((left, 8), "HierarchicalSceneGraph.merge: ms per frame (median) vs objects in the graph", fill="black")
    draw.text((width // 2 - 40, height - 20), "objects (log)", fill="black")
    return image


def markdown(rows: list[dict[str, float]], command: str, repeats: int) -> str:
    cpu = cpu_description()["model"]
    lines = ["# Graph update at scale: per-frame merge time vs graph size", "", f"`{command}`", "",
             f"Machine: {cpu}, {os.cpu_count()} cores (shared with other work), Python {platform.python_version()}, "
             f"numpy {np.__version__}. Median of {repeats} frames per size, each merged into a fresh copy of the graph "
             "by both implementations in the same run; the merge results (report, node ids, the graph's dict and "
             "JSON) were identical for every frame.", "",
             f"Synthetic graphs at a kitchen's density ({OBJECT_DENSITY:g} objects per m², a workspace per 4 objects; "
             "a bigger graph is a bigger area); a frame is 8 objects seen again, 4 new objects and 2 workspaces.", "",
             "| objects | workspaces | linear scan, median (min) ms/frame | x-z grid index, median (min) ms/frame "
             "| speed-up (medians) |",
             "|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['objects']} | {r['workspaces']} | {r['linear_ms']:.2f} ({r['linear_min_ms']:.2f}) | "
                     f"{r['index_ms']:.2f} ({r['index_min_ms']:.2f}) | {r['linear_ms'] / r['index_ms']:.1f}x |")
    lines += ["", "Growth exponent (slope of log time on log objects; 1 = linear, 0 = flat): linear scan "
              f"{growth_exponent(rows, 'linear_ms'):.2f} on medians ({growth_exponent(rows, 'linear_min_ms'):.2f} on "
              f"minima), grid index {growth_exponent(rows, 'index_ms'):.2f} ({growth_exponent(rows, 'index_min_ms'):.2f}).",
              "", "Timings exclude cyclic garbage collection (collected before, disabled during each timed merge): a "
              "collection that lands inside a merge scans every live object of the process, which grows with the "
              "graph whatever the search, and made single frames 5x slower at 10,000 objects in a first run. The "
              "machine was shared with other engineers' jobs (load average above 5 on 2 cores), hence the minima.",
              "", "![merge time vs objects](graph_scaling.png)", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)))
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/reports/graph_scaling.md"))
    args = parser.parse_args()
    sizes = sorted(int(s) for s in args.sizes.split(",") if s.strip())
    rows = measure(sizes, args.repeats, args.seed)
    command = " ".join(["benchmarks/graph_scaling.py", *sys.argv[1:]])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(rows, command, args.repeats))
    chart(rows).save(args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
