"""Seconds per ranking decision of the local llama.cpp rankers, on real models and real iTHOR graphs.

For each real model (SmolLM2-135M-Instruct; gemma-3-270m base when its packages are
installed) and each ranker (``llm`` = HSG-ON-LLM with a grammar, ``likelihood``), one ranking
decision on each of ~10 graphs built from real iTHOR scenes (furniture-level receptacles as
workspaces, the objects on/in them as children, natural lower-case names; 4 to 24 workspaces;
the target's own instances left out of the graph) is timed on N threads (default 2):

- ``fresh``: the default ``prefix_cache="static"``; only the fixed instruction text before the
  graph is reused from the decision before, the rest of the prompt is evaluated.
- ``follow-up``: an episode's next decision with ``prefix_cache="longest"``: the graph has
  grown by two workspaces (appended at the end, as new discoveries are) and the previous
  decision's choice is visited; the KV cache of the previous prompt is reused.

Also reported: tokens prompted and generated (likelihood: scored) per decision, and whether
the top-ranked workspace really holds a target instance (with the chance rate of a random
pick): an indication on 10 decisions, not an evaluation.

    .venv/bin/python benchmarks/llm_latency.py [--graphs 10] [--threads 2] [--out benchmarks/reports/llm_latency.md]

Timings on a shared 2-core machine depend on what else runs: the report records the load
average before and after each model's runs, OMP_WAIT_POLICY, and the process CPU seconds per
decision beside the wall-clock seconds (CPU time hardly grows with contention when threads
do not spin: run with OMP_WAIT_POLICY=PASSIVE on a busy machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hsgon_local.adapters.llamacpp import LlamaCppConfig, LlamaCppLikelihoodRanker, LlamaCppRanker, runtime

from hsgon_local.receptacles import receptacle_graph
from hsgon_local.registry import ModelNotFoundError, load_registry
from hsgon_local.scenes import load_scenes
from hsgon_local.vocabulary import STRUCTURAL_TYPES, natural_name

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = ROOT.parent / "shared" / "ithor" / "ithor_kitchens_bedrooms_v1.json.gz"
SIZES = (4, 6, 8, 10, 12, 14, 16, 18, 20, 24)
PAPER_GPT4O_SECONDS = 6.683  # the paper's GPT-4o, per ranking query


@dataclass
class Case:
    scene: str
    target: str
    size: int
    graph: object
    smaller: object  # the same graph two workspaces earlier (the follow-up's previous decision)
    holders: set[str]  # graph workspace ids holding a target instance


@dataclass
class Row:
    model: str
    ranker: str
    setting: str
    scene: str
    target: str
    workspaces: int
    seconds: float
    cpu_seconds: float
    prompt_tokens: int
    cached_tokens: int
    output_tokens: int
    best: str | None
    hit: bool | None
    chance: float
    error: str | None = None
    extra: dict = field(default_factory=dict)


def build_cases(scenes_path: Path, count: int, seed: int = 0) -> list[Case]:
    scenes = load_scenes(scenes_path)
    kitchens = [n for n in scenes if scenes[n].room_type.lower().startswith("kitchen")]
    bedrooms = [n for n in scenes if scenes[n].room_type.lower().startswith("bedroom")]
    picks: list[str] = []
    for i in range(count):
        pool = kitchens if i % 2 == 0 else bedrooms
        picks.append(pool[(i // 2) * max(1, len(pool) // ((count + 1) // 2)) % len(pool)])
    rng = random.Random(seed)
    cases = []
    for i, name in enumerate(picks):
        scene = scenes[name]
        size = SIZES[i % len(SIZES)]
        types = sorted({o.type for o in scene.objects if o.pickupable and o.type not in STRUCTURAL_TYPES})
        rng.shuffle(types)
        for target_type in types:  # the first type whose instances sit on a workspace of the graph without them
            ids: dict[str, str] = {}
            graph = receptacle_graph(scene, max_workspaces=size, exclude_types=[target_type], source_ids=ids)
            workspace_of = {scene_id: ws_id for ws_id, scene_id in ids.items() if ws_id.startswith("ws_")}
            holders = {
                workspace_of[p]
                for obj in scene.objects
                if obj.type == target_type
                for p in obj.parent_receptacles
                if p in workspace_of
            }
            if holders:
                break
        smaller = receptacle_graph(scene, max_workspaces=max(2, size - 2), exclude_types=[target_type])
        cases.append(Case(name, natural_name(target_type), len(graph.workspaces), graph, smaller, holders))
    return cases


def decide(ranker, case: Case, graph, visited: set[str], model: str, setting: str) -> Row:
    unvisited = [w for w in graph.workspaces if w not in visited]
    chance = len(case.holders & set(unvisited)) / max(1, len(unvisited))
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        ranking = ranker.rank(case.target, graph, visited)
    except Exception as exc:  # noqa: BLE001 - a benchmark reports failures instead of stopping
        return Row(model, ranker.name, setting, case.scene, case.target, len(graph.workspaces),
                   time.perf_counter() - start, time.process_time() - cpu_start, 0, 0, 0, None, None, chance,
                   error=f"{type(exc).__name__}: {exc}")
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    info = ranking.info
    best = ranking.best.node_id if ranking.best else None
    return Row(model, ranker.name, setting, case.scene, case.target, len(graph.workspaces), seconds, cpu_seconds,
               int(info.get("prompt_tokens", 0)), int(info.get("cached_prompt_tokens", 0)),
               int(info.get("completion_tokens", 0)), best, best in case.holders if best else None, chance,
               extra={"raw": info.get("raw", "")[:200], "decoded": info.get("decoded_positions")})


def run_model(model: str, path: Path, cases: list[Case], threads: int, rankers: list[str]) -> tuple[list[Row], dict]:
    rows: list[Row] = []
    load_before = os.getloadavg()
    started = time.perf_counter()
    for ranker_name in rankers:
        make = LlamaCppRanker if ranker_name == "llm" else LlamaCppLikelihoodRanker
        fresh = make(LlamaCppConfig(str(path), n_threads=threads, timeout_s=None))
        follow = make(LlamaCppConfig(str(path), n_threads=threads, timeout_s=None, prefix_cache="longest"))
        warm = cases[0].smaller
        fresh.rank("cup", warm, set())  # load the model, touch its pages, compile the grammar path
        for case in cases:
            rows.append(decide(fresh, case, case.graph, set(), model, "fresh"))
            print(_line(rows[-1]), flush=True)
        for case in cases:
            previous = decide(follow, case, case.smaller, set(), model, "previous")
            visited = {previous.best} if previous.best else set()
            rows.append(decide(follow, case, case.graph, visited, model, "follow-up"))
            print(_line(rows[-1]), flush=True)
    meta = {"load_before": load_before, "load_after": os.getloadavg(), "wall_s": time.perf_counter() - started}
    return rows, meta


def _line(row: Row) -> str:
    status = row.error or f"best={row.best} hit={row.hit}"
    return (f"{row.model:8} {row.ranker:10} {row.setting:9} {row.scene:13} ws={row.workspaces:2} "
            f"{row.seconds:6.2f}s cpu={row.cpu_seconds:6.2f}s prompt={row.prompt_tokens} cached={row.cached_tokens} "
            f"out={row.output_tokens} {status}")


def median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


HEADER = f"""# Local LLM ranking latency (llama.cpp)

Generated by `benchmarks/llm_latency.py` (real models from PyPI packages, real iTHOR graphs, CPU only).
The paper's GPT-4o took {PAPER_GPT4O_SECONDS} s per ranking query.
"""


def report(rows: list[Row], metas: dict[str, dict], args, models: dict[str, Path]) -> str:
    import llama_cpp

    lines = [
        f"## {args.label + ', ' if args.label else ''}{args.threads} threads",
        "",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, llama-cpp-python {llama_cpp.__version__} (portable AVX2 build)",
        f"- OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}; graphs: {len(set(r.scene for r in rows))} "
        f"iTHOR scenes (kitchens and bedrooms alternating), {min(r.workspaces for r in rows)}-"
        f"{max(r.workspaces for r in rows)} workspaces",
        "- *fresh*: default `prefix_cache=\"static\"` (only the fixed instruction prefix is reused); "
        "*follow-up*: `prefix_cache=\"longest\"`, the next decision of an episode after the graph grew by two "
        "workspaces and the previous choice was visited.",
        "- *hit@1*: the top workspace holds a target instance (target instances are not in the graph); "
        "*chance*: the same for a uniformly random pick. 10 decisions: an indication only.",
        "",
    ]
    for model, meta in metas.items():
        lines.append(f"- {model} (`{models[model].name}`): load average {_load(meta['load_before'])} before, "
                     f"{_load(meta['load_after'])} after; {meta['wall_s']:.0f} s for its runs")
    lines += [
        "",
        "| model | ranker | setting | median s / decision | min-max s | median CPU s | median prompt tokens | "
        "median cached | median generated (llm) / scored (likelihood) tokens | hit@1 | chance | failures |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for model in metas:
        for ranker in args.rankers:
            for setting in ("fresh", "follow-up"):
                group = [r for r in rows if (r.model, r.ranker, r.setting) == (model, ranker, setting)]
                ok = [r for r in group if r.error is None]
                if not group:
                    continue
                seconds = [r.seconds for r in ok]
                hits = [r.hit for r in ok if r.hit is not None]
                lines.append(
                    f"| {model} | {ranker} | {setting} | {median(seconds):.2f} | "
                    f"{min(seconds, default=float('nan')):.2f}-{max(seconds, default=float('nan')):.2f} | "
                    f"{median([r.cpu_seconds for r in ok]):.2f} | {median([r.prompt_tokens for r in ok]):.0f} | "
                    f"{median([r.cached_tokens for r in ok]):.0f} | "
                    f"{median([r.output_tokens for r in ok]):.0f} | {sum(hits)}/{len(hits)} | "
                    f"{statistics.mean(r.chance for r in ok) if ok else float('nan'):.2f} | {len(group) - len(ok)} |"
                )
    lines += ["", "### Every decision", "",
              "| model | ranker | setting | scene | target | workspaces | s | CPU s | prompt | cached | out | best | hit |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.model} | {r.ranker} | {r.setting} | {r.scene} | {r.target} | {r.workspaces} | "
                     f"{r.seconds:.2f} | {r.cpu_seconds:.2f} | {r.prompt_tokens} | {r.cached_tokens} | {r.output_tokens} | "
                     f"{r.best or r.error} | {r.hit} |")
    return "\n".join(lines) + "\n"


def _load(values) -> str:
    return "/".join(f"{v:.2f}" for v in values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=Path,
                        default=Path(os.environ.get("HSGON_ITHOR_SCENES") or DEFAULT_SCENES))
    parser.add_argument("--graphs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", default="smollm2,gemma")
    parser.add_argument("--rankers", default="llm,likelihood")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports" / "llm_latency.md")
    parser.add_argument("--json", type=Path, default=None, help="also write every decision as JSON here")
    parser.add_argument("--label", default="", help="a title for this run's section")
    parser.add_argument("--append", action="store_true", help="add this run's section to an existing report")
    args = parser.parse_args(argv)
    args.rankers = [r for r in args.rankers.split(",") if r]
    runtime.import_llama_cpp()
    registry_names = {"smollm2": "smollm2-135m-instruct-q4_1", "gemma": "gemma3-270m-q4_k_m"}
    models = {}
    for name in args.models.split(","):
        try:
            models[name] = load_registry().get(registry_names.get(name, name)).resolve()
        except ModelNotFoundError as exc:
            print(f"{name}: not installed, skipped ({exc})", file=sys.stderr)
    if not models:
        print("no model installed: see models/README or install.sh local", file=sys.stderr)
        return 2
    cases = build_cases(args.scenes, args.graphs)
    rows: list[Row] = []
    metas: dict[str, dict] = {}
    for name, path in models.items():
        model_rows, metas[name] = run_model(name, path, cases, args.threads, args.rankers)
        rows += model_rows
    args.out.parent.mkdir(parents=True, exist_ok=True)
    section = report(rows, metas, args, models)
    if args.append and args.out.exists():
        args.out.write_text(args.out.read_text().rstrip("\n") + "\n\n" + section)
    else:
        args.out.write_text(HEADER + "\n" + section)
    if args.json:
        args.json.write_text(json.dumps([r.__dict__ for r in rows], indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
