"""Perception robustness: SR and SPL against the oracle's seeded noise (missed detections, wrong workspace
names, box jitter), one noise kind at a time, for the chosen rankers.

    .venv/bin/python benchmarks/perception_noise.py [--rankers semantic,random] [--limit N] [--workers 2]
        [--settings constrained] [--out benchmarks/reports/perception_noise]

Each level is an ordinary ``hsgon benchmark run`` (results files under --work, resumable), then summarised
into ``report.md``, ``report.json`` and ``report.png`` (one panel per noise kind, SR against the level).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from PIL import Image, ImageDraw

from hsgon_local.bench.benchmark import plan_jobs, read_results, run_benchmark
from hsgon_local.config.run_config import make_run_config, with_perception_noise
from hsgon_local.evaluation.episodes import load_episodes

ROOT = Path(__file__).resolve().parents[1]
LEVELS = {"miss": [0.0, 0.2, 0.4, 0.6], "workspace": [0.0, 0.2, 0.4, 0.6], "jitter": [0, 4, 8, 16]}
COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]


def run_level(kind: str, level: float, args: argparse.Namespace) -> list[dict]:
    episodes = load_episodes(args.episodes)[: args.limit]
    base = make_run_config("local")
    if level:
        base = with_perception_noise(base, f"{kind}={level}")
    out = args.work / (f"{kind}_{level}.jsonl" if level else "clean.jsonl")  # one clean run serves every kind
    plan = plan_jobs(episodes, base, args.rankers.split(","), args.settings.split(","))
    run_benchmark(plan, out, workers=args.workers, resume=True)
    return read_results(out)


def summarise(records: list[dict]) -> dict[str, dict[str, float]]:
    rows: dict[str, dict[str, float]] = {}
    for key in sorted({(r["ranker"], r["setting"]) for r in records}):
        part = [r for r in records if (r["ranker"], r["setting"]) == key]
        rows["/".join(key)] = {"n": len(part), "sr": sum(r["success"] for r in part) / len(part),
                               "spl": sum(r["spl"] for r in part) / len(part)}
    return rows


def chart(table: dict[str, dict[str, dict[str, dict[str, float]]]]) -> Image.Image:
    panel_w, panel_h, pad = 300, 220, 40
    image = Image.new("RGB", (pad + len(table) * (panel_w + pad), panel_h + 2 * pad), "white")
    draw = ImageDraw.Draw(image)
    for p, (kind, levels) in enumerate(table.items()):
        x0, y0 = pad + p * (panel_w + pad), pad
        draw.rectangle([x0, y0, x0 + panel_w, y0 + panel_h], outline="black")
        draw.text((x0 + 4, y0 - 14), f"SR vs {kind} noise", fill="black")
        for tick in (0.0, 0.5, 1.0):  # SR axis
            y = y0 + panel_h * (1 - tick)
            draw.line([x0 - 4, y, x0, y], fill="black")
            draw.text((x0 - 26, y - 6), f"{tick:.1f}", fill="black")
        values = list(levels)
        methods = sorted({m for rows in levels.values() for m in rows})
        for m, method in enumerate(methods):
            points = [(x0 + i * panel_w / max(1, len(values) - 1), y0 + panel_h * (1 - levels[v][method]["sr"]))
                      for i, v in enumerate(values) if method in levels[v]]
            draw.line(points, fill=COLOURS[m % len(COLOURS)], width=2)
            draw.text((x0 + 4, y0 + 4 + 12 * m), method, fill=COLOURS[m % len(COLOURS)])
        for i, v in enumerate(values):
            draw.text((x0 + i * panel_w / max(1, len(values) - 1) - 6, y0 + panel_h + 4), str(v), fill="black")
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=Path, default=ROOT / "benchmarks" / "episodes_ithor_v1.json")
    parser.add_argument("--rankers", default="semantic,random")
    parser.add_argument("--settings", default="constrained")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", type=Path, default=ROOT / "build" / "perception_noise")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports" / "perception_noise")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    table = {kind: {str(level): summarise(run_level(kind, level, args)) for level in levels}
             for kind, levels in LEVELS.items()}
    seconds = time.perf_counter() - started
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    chart(table).save(args.out / "report.png")
    lines = ["# Perception robustness: SR/SPL against seeded oracle noise", "",
             f"Command: `python benchmarks/perception_noise.py --rankers {args.rankers} --settings {args.settings}"
             f"{f' --limit {args.limit}' if args.limit else ''} --workers {args.workers}` ({seconds:.0f} s on this "
             f"{os.cpu_count()}-core machine, load average {os.getloadavg()[0]:.1f} at the end; results files under "
             "--work, resumable). Regenerate: `benchmarks/regenerate.sh perception_noise`. Oracle perception in the "
             "offline iTHOR world (a different experiment from the paper's); one noise kind at a time.",
             "With this many episodes a rate's 95 % interval is about +-0.12 wide: read the rows as trends, and the",
             "paired comparisons (`hsgon benchmark report` on the results files under --work) for claims.", ""]
    for kind, levels in table.items():
        lines += [f"## {kind}", "", "| level | method | n | SR | SPL |", "|---|---|---:|---:|---:|"]
        for level, rows in levels.items():
            lines += [f"| {level} | {m} | {r['n']} | {r['sr']:.3f} | {r['spl']:.3f} |" for m, r in rows.items()]
        lines.append("")
    (args.out / "report.md").write_text("\n".join(lines))
    print((args.out / "report.md").read_text())


if __name__ == "__main__":
    main()
