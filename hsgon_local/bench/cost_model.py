"""The episode cost model: expected seconds per episode and stage, from query counts and a latency report.

A benchmark results file counts, per episode, what each stage was asked (``queries``: frames, LVLM objects
and requests, segment queries, rank decisions, LLM requests) and how many moves it made; a latency report
(``hsgon bench latency``) says what one call of each component costs on a backend. Their product, averaged
over the episodes of one method and setting, is the expected time per stage; it is printed beside the
paper's measured 73.32 s per episode (16.3 GPT-4o LVLM queries x 3.584 s and 2.4 GPT-4o LLM queries x
6.683 s), beside the same counts priced at the paper's GPT-4o latencies, and beside the wall time the
episodes really took (the results' ``.timing.jsonl``).

How counts meet unit costs (``STAGES``): detect, graph and render cost per frame; the LVLM per model request
where the report measured requests (a model LVLM), else per frame; a run with oracle perception made no LVLM
requests, so the object instances of its final graph stand in (the instance cache asks once per instance;
``lvlm_queries``), or, without a graph, every object seen (no cache). The ranker costs
per decision; a model ranker's first decision of an episode at the report's "fresh" figure and the others at
its "follow-up" figure. The planner costs one path per move. The text encoder is not a stage of its own: the
semantic rankers call it inside ``rank``, so it is in that figure already.
What it refuses: a results or latency file that is not one (the file named), a latency report without a
component a stage needs (named).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from statistics import mean
from typing import Any

from hsgon_local.types.errors import UserError

PAPER = {"seconds_per_episode": 73.32, "lvlm_queries": 16.3, "lvlm_seconds": 3.584, "llm_queries": 2.4,
         "llm_seconds": 6.683}
STAGES = ("detect", "lvlm", "segment", "graph", "rank", "plan", "render")
COST_FORMAT = "hsgon_cost/v1"


class CostModelError(UserError, ValueError):
    """A results or latency file the cost model can't use; names the file and what is missing."""


def load_latency(path: Path) -> dict[str, Any]:
    from hsgon_local.bench.latency import REPORT_FORMAT
    from hsgon_local.types.files import UserFileError, read_user_json

    try:
        report = read_user_json(path, 64 * 1024 * 1024, "latency report")
    except UserFileError as exc:
        raise CostModelError(str(exc)) from None
    if not isinstance(report, dict) or report.get("format") != REPORT_FORMAT:
        raise CostModelError(f"{path}: not a latency report (format {REPORT_FORMAT}; make one with "
                             "`hsgon bench latency --out DIR`)")
    report["path"] = str(path)
    return report


def _median(report: dict[str, Any], component: str, variant: str | None = None) -> float:
    entry = report["components"].get(component)
    if not entry or "error" in entry:
        raise CostModelError(f"{report.get('path', 'latency report')}: no measured {component!r} component; "
                             f"measure it with `hsgon bench latency --components ...,{component}`")
    if variant and variant in entry.get("variants", {}):
        return float(entry["variants"][variant]["median_s"])
    return float(entry["warm"]["median_s"])


def _lvlm_unit(report: dict[str, Any]) -> tuple[float, str]:
    """(seconds, what one unit is): per model request where the report counted requests, else per frame."""
    entry = report["components"].get("lvlm") or {}
    if entry.get("per_request_s"):
        return float(entry["per_request_s"]), "request"
    return _median(report, "lvlm"), "frame"


def _lvlm_count(record: dict[str, Any], unit: str) -> float:
    queries = record.get("queries") or {}
    if unit == "frame":
        return float(queries.get("frames", 0))
    return lvlm_queries(record)


def lvlm_queries(record: dict[str, Any]) -> float:
    """Model LVLM queries of an episode: its requests when a model served it; else the object instances of its
    final graph (the instance cache asks once per instance, as the run configuration does by default); else the
    objects seen (one query per object in every frame, the cache off)."""
    queries = record.get("queries") or {}
    if queries.get("lvlm_requests"):
        return float(queries["lvlm_requests"])
    graph = record.get("graph")
    if isinstance(graph, dict) and graph:
        return float(sum(len(objects) for objects in graph.values()))
    return float(queries.get("lvlm_objects", 0))


def episode_cost(record: dict[str, Any], report: dict[str, Any]) -> dict[str, float]:
    """Expected seconds per stage of one episode (its query counts) on one latency report's backend."""
    queries = record.get("queries") or {}
    frames = float(queries.get("frames", 0))
    decisions = float(queries.get("rank_decisions", 0))
    lvlm_seconds, unit = _lvlm_unit(report)
    lvlm_count = _lvlm_count(record, unit)
    fresh = _median(report, "rank", "fresh")
    follow = _median(report, "rank", "follow_up")
    return {
        "detect": frames * _median(report, "detect"),
        "lvlm": lvlm_count * lvlm_seconds,
        "segment": frames * _median(report, "segment"),
        "graph": frames * _median(report, "graph"),
        "rank": (fresh + (decisions - 1) * follow) if decisions >= 1 else 0.0,
        "plan": float(record.get("num_steps", 0)) * _median(report, "plan"),
        "render": frames * _median(report, "render"),
    }


def paper_priced(record: dict[str, Any]) -> dict[str, float]:
    """The episode's model queries at the paper's GPT-4o latencies (one LVLM query per object without requests)."""
    queries = record.get("queries") or {}
    lvlm = lvlm_queries(record)
    llm = float(queries.get("llm_requests") or queries.get("rank_decisions", 0))
    return {"lvlm": lvlm * PAPER["lvlm_seconds"], "llm": llm * PAPER["llm_seconds"]}


def _groups(records: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((record.get("label") or record["ranker"], record["setting"]), []).append(record)
    return groups


def _round(values: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 6) for k, v in values.items()}


def cost_report(results: Path, reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    from hsgon_local.bench.benchmark import read_results, read_timing_file

    records = read_results(Path(results))
    if not records:
        raise CostModelError(f"{results}: holds no episode results")
    timing = read_timing_file(Path(results))
    rows = []
    for (label, setting), group in _groups(records).items():
        counts = {key: round(mean(float((r.get("queries") or {}).get(key, 0)) for r in group), 4)
                  for key in ("frames", "lvlm_objects", "lvlm_requests", "segment_queries", "rank_decisions",
                              "llm_requests")}
        counts["moves"] = round(mean(float(r.get("num_steps", 0)) for r in group), 4)
        measured = [timing[r["job"]] for r in group if r.get("job") in timing]
        row: dict[str, Any] = {"method": label, "setting": setting, "episodes": len(group), "counts": counts,
                               "measured": _measured(measured, len(group)), "expected": {}}
        for report in reports:
            costs = [episode_cost(r, report) for r in group]
            stages = {stage: mean(c[stage] for c in costs) for stage in STAGES}
            row["expected"][_backend_name(report)] = {"stages": _round(stages), "total": round(sum(stages.values()), 6)}
        paper = [paper_priced(r) for r in group]
        priced = {"lvlm": mean(p["lvlm"] for p in paper), "llm": mean(p["llm"] for p in paper)}
        row["paper_priced"] = {**_round(priced), "total": round(sum(priced.values()), 6)}
        rows.append(row)
    return {"format": COST_FORMAT, "results": str(results), "latency": [r.get("path") for r in reports],
            "paper": {**PAPER, "lvlm_total": round(PAPER["lvlm_queries"] * PAPER["lvlm_seconds"], 4),
                      "llm_total": round(PAPER["llm_queries"] * PAPER["llm_seconds"], 4)},
            "rows": rows}


def _measured(timings: Sequence[dict[str, Any]], episodes: int) -> dict[str, Any] | None:
    from hsgon_local.bench.benchmark import mean_stage_seconds

    if not timings:
        return None
    stages = mean_stage_seconds(timings)
    return {"episodes": len(timings), "of": episodes, "seconds": round(mean(float(t["seconds"]) for t in timings), 6),
            "stages": {k: round(v, 6) for k, v in stages.items()}}


def _backend_name(report: dict[str, Any]) -> str:
    config = report["provenance"]["config"]
    from hsgon_local.bench.latency import served_by

    threads = report.get("cpus", {}).get("threads")
    notes = sorted({note for note in (served_by(config["lvlm"]), served_by(config["ranker"])) if note})
    return (f"{config['backend']} ({config['lvlm']['type']}, {config['ranker']['type']}; {threads} CPU"
            f"{''.join(f'; {n}' for n in notes)})")


def markdown(report: dict[str, Any]) -> str:
    paper = report["paper"]
    lines = [
        "# Episode cost model",
        "",
        f"Query counts from `{report['results']}`, unit costs from {', '.join(f'`{p}`' for p in report['latency'])}.",
        "",
        f"The paper: {paper['seconds_per_episode']} s per episode measured; {paper['lvlm_queries']} LVLM queries x "
        f"{paper['lvlm_seconds']} s = {paper['lvlm_total']:.2f} s and {paper['llm_queries']} LLM queries x "
        f"{paper['llm_seconds']} s = {paper['llm_total']:.2f} s (GPT-4o; these two alone sum to "
        f"{paper['lvlm_total'] + paper['llm_total']:.2f} s, a little over the measured total).",
        "",
        "An *expected* row prices a method's query counts with one latency report's adapters (named in the row): "
        "a row of a method that used no model says what its frames and decisions would cost if that report's "
        "models had served them. LVLM queries are the episode's model requests, else the object instances of its "
        "final graph (one query per instance, the instance cache's count). *Measured* is the wall time the "
        "episodes took when the results file was made (its `.timing.jsonl`), with whatever served them then.",
        "",
    ]
    for row in report["rows"]:
        lines.extend(_row_table(row))
    return "\n".join(lines) + "\n"


def _row_table(row: dict[str, Any]) -> list[str]:
    counts = row["counts"]
    lines = [f"## {row['method']}, {row['setting']} ({row['episodes']} episodes)", "",
             "Per episode: " + ", ".join(f"{k} {v:g}" for k, v in counts.items()), "",
             "| seconds per episode | " + " | ".join(STAGES) + " | total |",
             "|---|" + "---:|" * (len(STAGES) + 1)]
    for backend, expected in row["expected"].items():
        cells = " | ".join(f"{expected['stages'][s]:.3f}" for s in STAGES)
        lines.append(f"| expected: {backend} | {cells} | {expected['total']:.3f} |")
    measured = row["measured"]
    if measured:
        cells = " | ".join(f"{measured['stages'].get(s, 0.0):.3f}" for s in STAGES)
        lines.append(f"| measured wall time ({measured['episodes']} of {measured['of']} episodes) | {cells} | "
                     f"{measured['seconds']:.3f} |")
    priced = row["paper_priced"]
    empty = " | ".join("" if s not in ("lvlm", "rank") else f"{priced['lvlm' if s == 'lvlm' else 'llm']:.3f}"
                       for s in STAGES)
    lines.append(f"| these counts at the paper's GPT-4o latencies | {empty} | {priced['total']:.3f} |")
    paper_cells = " | ".join({"lvlm": f"{PAPER['lvlm_queries'] * PAPER['lvlm_seconds']:.3f}",
                              "rank": f"{PAPER['llm_queries'] * PAPER['llm_seconds']:.3f}"}.get(s, "") for s in STAGES)
    lines.append(f"| the paper (GPT-4o, measured) | {paper_cells} | {PAPER['seconds_per_episode']:.3f} |")
    lines.append("")
    return lines


def write_cost(report: dict[str, Any], out: Path) -> str:
    from hsgon_local.types.files import write_atomic

    text = markdown(report)
    write_atomic(out / "cost.md", text)
    write_atomic(out / "cost.json", json.dumps(report, indent=2, sort_keys=True, allow_nan=False) + "\n")
    return text

