"""``hsgon benchmark report``: a Table-3-shaped report from a results JSONL file.

SR and SPL per method and setting with the episode count and a 95 % bootstrap interval
(seeded, so the report is reproducible), the small/movable vs large/stationary split
(the paper's Tables 4-5), mean steps and path length, wall time per episode and per stage
(from the timing file, when present), and the paper's numbers beside ours, labelled as a
different experiment. Markdown, CSV, JSON and a PNG bar chart.
"""

from __future__ import annotations

import csv
import io
import json
import random
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from hsgon_local.benchmark import ResultsFileError, read_results, timing_path

BOOTSTRAP_SAMPLES = 1000
BOOTSTRAP_SEED = 0
RANKER_LABELS = {
    "semantic": "HSG-ON-semantic", "llm": "HSG-ON-LLM", "likelihood": "HSG-ON-likelihood",
    "nonhier": "Non-hierarchical", "random": "Random workspace", "nearest": "Nearest workspace",
}
# The paper's Table 3: full perception (YOLOv8, GPT-4o, LangSAM, BLIP) in AI2-THOR. Not our experiment.
PAPER_TABLE3 = {
    ("llm", "constrained"): (0.4859, 0.4720), ("semantic", "constrained"): (0.4326, 0.2225),
    ("nonhier", "constrained"): (0.2697, 0.1364), ("llm", "unconstrained"): (0.7360, 0.4787),
    ("semantic", "unconstrained"): (0.6854, 0.4433),
}
PAPER_BASELINES_CONSTRAINED_SR = {"VLFM": 0.3833, "PixNav": 0.3764, "LGX": 0.3202, "GAMap": 0.2090}


def bootstrap_interval(values: list[float], seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean."""
    if not values:
        return (0.0, 0.0)
    rng = random.Random(seed)
    n = len(values)
    means = sorted(sum(values[rng.randrange(n)] for _ in range(n)) / n for _ in range(BOOTSTRAP_SAMPLES))
    return (means[int(0.025 * BOOTSTRAP_SAMPLES)], means[int(0.975 * BOOTSTRAP_SAMPLES) - 1])


def method_label(record: dict[str, Any]) -> str:
    """The paper's name for the ranker, plus the model that served it (``HSG-ON-LLM (smollm2-...)``)."""
    ranker = record["ranker"]
    label = str(record.get("label", ranker))
    model = label[len(ranker):].strip() if label.startswith(ranker) else ""
    return f"{RANKER_LABELS.get(ranker, ranker)} {model}".strip()


def summarise(records: list[dict[str, Any]], timings: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """One row per (method, setting, configuration), in first-seen order: two configurations are never pooled."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        groups[(method_label(record), record["setting"], str(record.get("config_digest", "")))].append(record)
    labels = [(label, setting) for label, setting, _ in groups]
    rows = []
    for (label, setting, config_digest), group in groups.items():
        ranker = group[0]["ranker"]
        if labels.count((label, setting)) > 1:  # same method name, another configuration: say which
            label = f"{label} [config {config_digest[:8]}]"
        success = [1.0 if r["success"] else 0.0 for r in group]
        spl = [float(r["spl"]) for r in group]
        row: dict[str, Any] = {
            "method": label, "ranker": ranker, "setting": setting, "episodes": len(group),
            "config_digest": config_digest,
            "sr": _mean(success), "sr_ci": bootstrap_interval(success), "spl": _mean(spl), "spl_ci": bootstrap_interval(spl),
            "mean_steps": _mean([r["num_steps"] for r in group]),
            "mean_path_m": _mean([r["path_length"] for r in group]),
            "fallbacks": sum(r.get("fallbacks", 0) for r in group),
        }
        for category in ("small/movable", "large/stationary"):
            part = [r for r in group if r.get("category") == category]
            row[f"{category} n"] = len(part)
            row[f"{category} sr"] = _mean([1.0 if r["success"] else 0.0 for r in part])
            row[f"{category} spl"] = _mean([float(r["spl"]) for r in part])
        if timings:
            _add_timing(row, [timings[r["job"]] for r in group if r["job"] in timings])
        paper = PAPER_TABLE3.get((ranker, setting))
        row["paper_sr"], row["paper_spl"] = paper if paper else (None, None)
        rows.append(row)
    return rows


def _add_timing(row: dict[str, Any], timings: list[dict[str, Any]]) -> None:
    if not timings:
        return
    row["seconds_per_episode"] = _mean([t["seconds"] for t in timings])
    stages: dict[str, list[float]] = defaultdict(list)
    for t in timings:
        for stage, values in t["timing"].items():
            if stage != "episode":
                stages[stage].append(values["seconds"])
    row["stage_seconds"] = {stage: sum(v) / len(timings) for stage, v in stages.items()}


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else 0.0


def load_timings(results: Path) -> dict[str, dict[str, Any]]:
    path = timing_path(results)
    if not path.exists():
        return {}
    timings = {}
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
            if isinstance(entry.get("seconds"), (int, float)) and isinstance(entry.get("timing"), dict):
                timings[entry["job"]] = entry
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            continue  # wall times are best effort; results are what must be whole
    return timings


def markdown(rows: list[dict[str, Any]], source: str) -> str:
    lines = [
        "# HSG-ON benchmark report",
        "",
        f"Results: `{source}`. Oracle perception (simulator masks, parent receptacles as workspace names) in the",
        "offline iTHOR world; the paper's numbers (full perception: YOLOv8, GPT-4o, LangSAM, BLIP, in AI2-THOR)",
        "are a **different experiment**, printed beside ours for orientation only, never as a reproduction.",
        "",
        "## SR and SPL (the shape of the paper's Table 3)",
        "",
        "| method | setting | episodes | SR [95% CI] | SPL [95% CI] | paper SR | paper SPL | steps | path m | fallbacks |",
        "|---|---|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        paper_sr = f"{r['paper_sr']:.4f}" if r["paper_sr"] is not None else "—"
        paper_spl = f"{r['paper_spl']:.4f}" if r["paper_spl"] is not None else "—"
        lines.append(
            f"| {r['method']} | {r['setting']} | {r['episodes']} | {r['sr']:.4f} [{r['sr_ci'][0]:.3f}, {r['sr_ci'][1]:.3f}] "
            f"| {r['spl']:.4f} [{r['spl_ci'][0]:.3f}, {r['spl_ci'][1]:.3f}] | {paper_sr} | {paper_spl} "
            f"| {r['mean_steps']:.2f} | {r['mean_path_m']:.2f} | {r['fallbacks']} |"
        )
    baselines = ", ".join(f"{k} {v:.4f}" for k, v in PAPER_BASELINES_CONSTRAINED_SR.items())
    lines += ["", f"Paper's other constrained-setting baselines (SR): {baselines}.", "",
              "## Small/movable vs large/stationary (the shape of Tables 4-5)", "",
              "| method | setting | small n | small SR | small SPL | large n | large SR | large SPL |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['setting']} | {r['small/movable n']} | {r['small/movable sr']:.4f} | "
            f"{r['small/movable spl']:.4f} | {r['large/stationary n']} | {r['large/stationary sr']:.4f} | "
            f"{r['large/stationary spl']:.4f} |"
        )
    timed = [r for r in rows if "seconds_per_episode" in r]
    if timed:
        stages = sorted({s for r in timed for s in r["stage_seconds"]})
        lines += ["", "## Time per episode (wall clock, this machine)", "",
                  "| method | setting | s/episode | " + " | ".join(f"{s} s" for s in stages) + " |",
                  "|---|---|---:|" + "---:|" * len(stages)]
        for r in timed:
            cells = " | ".join(f"{r['stage_seconds'].get(s, 0.0):.4f}" for s in stages)
            lines.append(f"| {r['method']} | {r['setting']} | {r['seconds_per_episode']:.3f} | {cells} |")
    lines += ["", "SR/SPL intervals: 95 % percentile bootstrap of the mean, "
              f"{BOOTSTRAP_SAMPLES} resamples, seed {BOOTSTRAP_SEED}.", ""]
    return "\n".join(lines)


CSV_FIELDS = ("method", "ranker", "setting", "episodes", "sr", "sr_lo", "sr_hi", "spl", "spl_lo", "spl_hi",
              "mean_steps", "mean_path_m", "fallbacks", "paper_sr", "paper_spl", "seconds_per_episode")


def to_csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        flat = {**r, "sr_lo": r["sr_ci"][0], "sr_hi": r["sr_ci"][1], "spl_lo": r["spl_ci"][0], "spl_hi": r["spl_ci"][1]}
        writer.writerow({k: flat.get(k, "") for k in CSV_FIELDS})
    return buffer.getvalue()


def bar_chart(rows: list[dict[str, Any]]) -> Image.Image:
    """SR and SPL bars per method, one panel per setting; the paper's values as black ticks."""
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    width, panel_h, bar_w = 120 + 90 * max(len([r for r in rows if r["setting"] == s]) for s in settings), 260, 28
    image = Image.new("RGB", (width, 40 + panel_h * len(settings)), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 8), "SR (blue) and SPL (orange); black tick = paper (different experiment)", fill="black")
    for p, setting in enumerate(settings):
        top, base = 40 + p * panel_h, 40 + p * panel_h + panel_h - 50
        scale = panel_h - 80
        draw.text((10, top), setting, fill="black")
        draw.line([60, base, width - 10, base], fill="black")
        for tick in (0.0, 0.5, 1.0):
            y = base - tick * scale
            draw.line([56, y, 60, y], fill="black")
            draw.text((30, y - 6), f"{tick:.1f}", fill="black")
        for k, r in enumerate([r for r in rows if r["setting"] == setting]):
            x = 70 + 90 * k
            for j, (key, colour) in enumerate((("sr", (60, 110, 200)), ("spl", (235, 140, 40)))):
                height = r[key] * scale
                draw.rectangle([x + j * bar_w, base - height, x + j * bar_w + bar_w - 4, base], fill=colour)
                paper = r.get(f"paper_{key}")
                if paper is not None:
                    y = base - paper * scale
                    draw.line([x + j * bar_w - 2, y, x + j * bar_w + bar_w - 2, y], fill="black", width=3)
            draw.text((x, base + 5), r["ranker"], fill="black")
            draw.text((x, base - r["sr"] * scale - 14), f"{r['sr']:.2f}", fill=(60, 110, 200))
    return image


def read_many(paths: list[Path]) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """Records and timings of several results files; a job key in two files is refused (double counting)."""
    records: list[dict[str, Any]] = []
    timings: dict[str, dict[str, Any]] = {}
    first_file: dict[str, Path] = {}
    for path in paths:
        for record in read_results(path):
            if record["job"] in first_file:
                raise ResultsFileError(f"job {record['job']!r} is in both {first_file[record['job']]} and {path}: "
                                       "a report would count it twice; give each result once")
            first_file[record["job"]] = path
            records.append(record)
        timings.update(load_timings(path))
    return records, timings


def write_report(results: Path | list[Path], out_dir: Path) -> dict[str, Path]:
    paths_in = [results] if isinstance(results, Path) else list(results)
    records, timings = read_many(paths_in)
    if not records:
        raise ResultsFileError(f"{', '.join(map(str, paths_in))}: holds no results yet (run `hsgon benchmark run` first)")
    rows = summarise(records, timings)
    results = paths_in[0] if len(paths_in) == 1 else Path(", ".join(p.name for p in paths_in))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / "report.md", "csv": out_dir / "report.csv", "json": out_dir / "report.json",
             "chart": out_dir / "report.png"}
    paths["markdown"].write_text(markdown(rows, results.name))
    paths["csv"].write_text(to_csv(rows))
    paths["json"].write_text(json.dumps(rows, indent=2, sort_keys=True) + "\n")
    bar_chart(rows).save(paths["chart"])
    return paths
