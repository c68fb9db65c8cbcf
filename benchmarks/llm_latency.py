"""Seconds per ranking decision of the local llama.cpp rankers, on real models, real iTHOR graphs and
one or more llama.cpp builds side by side.

The graphs are ``benchmarks/llm_quality.py``'s decisions (``hsgon_local.world.receptacles`` graphs of the
real iTHOR scenes, 4 to 24 workspaces, the target's instances left out). For each build, model and
ranker variant, every graph gets:

- ``fresh``: one decision with nothing of the episode in the KV cache (the ranker's default policy);
- ``follow-up``: the episode's next decision with ``prefix_cache="longest"``: the graph has grown
  by two workspaces (appended at the end, as discoveries are) and the previous choice is visited.

Besides seconds (wall and process CPU), it reports prompt tokens per decision, and per build the
prompt evaluation speed (tokens/s on a fixed 400-token prompt from an empty context) and the CPU
features llama.cpp reports it was built with. Each build runs in its own process (``--builds
NAME=DIR,...``: DIR is put first on PYTHONPATH, empty for the virtualenv's own build), the builds
alternating per variant so they share the machine's load.

    .venv/bin/python benchmarks/llm_latency.py [--graphs 30] [--threads 2] [--models smollm2]
        [--rankers llm-paper,llm-compact,cooc] [--builds portable=,avx512=DIR] [--out REPORT.md --append]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from llm_quality import DEFAULT_SCENES, SHORT_NAMES, Decision, build_decisions  # noqa: E402

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _portable(path: str) -> str:
    """A package location as a report names it: inside this interpreter's prefix (the venv) relative to it, else
    only from its ``llama_cpp`` folder on (a build's location is the machine's, not the report's)."""
    where = Path(path)
    if where.is_relative_to(sys.prefix):
        return f"venv: {where.relative_to(sys.prefix)}"
    parts = where.parts
    return "DIR/" + "/".join(parts[parts.index("llama_cpp"):] if "llama_cpp" in parts else parts[-1:])
PAPER_GPT4O_SECONDS = 6.683  # the paper's GPT-4o, per ranking query
RANKERS = ("llm-paper", "llm-compact", "lik-compact", "pmi-compact", "cooc", "lgx")


def smaller(graph: HierarchicalSceneGraph, drop: int = 2) -> HierarchicalSceneGraph:
    """The same graph as it was ``drop`` discoveries earlier (its last workspaces not yet seen)."""
    keep = list(graph.workspaces)[: max(1, len(graph.workspaces) - drop)]
    earlier = HierarchicalSceneGraph(room=graph.room)
    for ws_id in keep:
        earlier.workspaces[ws_id] = graph.workspaces[ws_id]
        for obj_id in graph.workspaces[ws_id].object_ids:
            earlier.objects[obj_id] = graph.objects[obj_id]
    return earlier


def make_ranker(variant: str, path: str, threads: int, policy: str):
    from hsgon_local.adapters.llamacpp.lgx import LlamaCppObjectRanker
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker, LlamaCppLikelihoodRanker
    from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

    config = LlamaCppConfig(path, n_threads=threads, timeout_s=None, max_tokens=64, prefix_cache=policy)
    if variant == "cooc":
        return LlamaCppCooccurrenceRanker(config)
    if variant == "lgx":
        return LlamaCppObjectRanker(config)
    kind, style = variant.split("-")
    if kind == "llm":
        return LlamaCppRanker(config, max_ranked=3, prompt_style=style)
    return LlamaCppLikelihoodRanker(config, prompt_style=style, calibration="pmi" if kind == "pmi" else "none")


def timed(ranker, decision: Decision, graph: HierarchicalSceneGraph, visited: set[str]) -> dict:
    start, cpu = time.perf_counter(), time.process_time()
    try:
        ranking = ranker.rank(decision.target, graph, visited)
        best, info, error = (ranking.best.node_id if ranking.best else None), ranking.info, None
    except Exception as exc:  # noqa: BLE001 - a benchmark reports failures instead of stopping
        best, info, error = None, {}, f"{type(exc).__name__}: {exc}"
    return {"seconds": time.perf_counter() - start, "cpu_seconds": time.process_time() - cpu, "best": best,
            "hit": best in decision.holders, "prompt_tokens": int(info.get("prompt_tokens", 0)),
            "cached_tokens": int(info.get("cached_prompt_tokens", 0)), "error": error}


def prompt_speed(path: str, threads: int, decisions: list[Decision]) -> float:
    """Prompt tokens per second: a fixed 400-token prompt evaluated from an empty context (median of 3)."""
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig, LlamaRuntime, load_llama

    from hsgon_local.ranking import prompts
    model = LlamaRuntime(load_llama(LlamaCppConfig(path, n_threads=threads)))
    biggest = max(decisions, key=lambda d: len(d.graph.workspaces))
    question = prompts.ranking_question(biggest.target, biggest.graph, style="paper")
    tokens, _ = model.render(model.prompt_mode(None), question.system, question.user)
    tokens = (tokens * 2)[:400]
    times = []
    for _ in range(3):
        model.llama.reset()
        start = time.perf_counter()
        model.llama.eval(tokens)
        times.append(time.perf_counter() - start)
    return len(tokens) / statistics.median(times)


def worker(spec: dict) -> dict:
    """One build, one model, one ranker variant: every graph fresh, then every graph as a follow-up."""
    import llama_cpp

    decisions = build_decisions(Path(spec["scenes"]), spec["graphs"])
    path, threads, variant = spec["path"], spec["threads"], spec["variant"]
    fresh = make_ranker(variant, path, threads, "static")
    follow = make_ranker(variant, path, threads, "longest")
    fresh.rank(decisions[0].target, decisions[0].graph, set())  # load the model, touch its pages
    rows = [{"setting": "fresh", **timed(fresh, d, d.graph, set())} for d in decisions]
    for d in decisions:
        follow.reset(0)  # a new episode
        previous = timed(follow, d, smaller(d.graph), set())
        visited = {previous["best"]} if previous["best"] else set()
        rows.append({"setting": "follow-up", **timed(follow, d, d.graph, visited)})
    info = llama_cpp.llama_print_system_info().decode(errors="replace")
    parts = [part for part in info.split("|") if part.strip().endswith("= 1")]
    features = sorted({part.split("=")[0].split(":")[-1].strip() for part in parts})
    return {"rows": rows, "features": features, "llama_cpp": llama_cpp.__file__,
            "prompt_tokens_per_s": prompt_speed(path, threads, decisions) if spec.get("speed") else None}


def run_worker(build_dir: str, spec: dict) -> dict:
    env = dict(os.environ, OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"))
    if build_dir:
        env["PYTHONPATH"] = build_dir + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], env=env, capture_output=True,
                         text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker for {build_dir or 'venv'} failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def summarise(rows: list[dict], setting: str) -> dict:
    ok = [r for r in rows if r["setting"] == setting and r["error"] is None]
    if not ok:
        return {}
    return {"median_s": statistics.median(r["seconds"] for r in ok),
            "p90_s": sorted(r["seconds"] for r in ok)[int(0.9 * (len(ok) - 1))],
            "median_cpu_s": statistics.median(r["cpu_seconds"] for r in ok),
            "prompt_tokens": statistics.median(r["prompt_tokens"] for r in ok),
            "cached": statistics.median(r["cached_tokens"] for r in ok),
            "hit1": sum(r["hit"] for r in ok) / len(ok), "n": len(ok),
            "failures": sum(1 for r in rows if r["setting"] == setting and r["error"])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=Path, default=Path(os.environ.get("HSGON_ITHOR_SCENES") or DEFAULT_SCENES))
    parser.add_argument("--graphs", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", default="smollm2")
    parser.add_argument("--rankers", default="llm-paper,llm-compact,cooc")
    parser.add_argument("--builds", default="venv=", help="NAME=DIR pairs; DIR goes first on PYTHONPATH (empty: the venv)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--append", action="store_true")
    parser.add_argument("--label", default="")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    from hsgon_local.models.registry import load_registry

    builds = dict(pair.split("=", 1) for pair in args.builds.split(",") if pair)
    rankers = [r for r in args.rankers.split(",") if r]
    unknown = [r for r in rankers if r not in RANKERS]
    if unknown:
        print(f"--rankers: unknown {unknown}; known {RANKERS}", file=sys.stderr)
        return 2
    load_before, started = os.getloadavg(), time.perf_counter()
    results: dict[tuple[str, str, str], dict] = {}
    for model in [m for m in args.models.split(",") if m]:
        path = str(load_registry().get(SHORT_NAMES.get(model, model)).resolve())
        for index, variant in enumerate(rankers):
            order = list(builds.items()) if index % 2 == 0 else list(reversed(builds.items()))
            for name, build_dir in order:
                spec = {"scenes": str(args.scenes), "graphs": args.graphs, "path": path, "threads": args.threads,
                        "variant": variant, "speed": index == 0}
                results[(name, model, variant)] = result = run_worker(build_dir, spec)
                for setting in ("fresh", "follow-up"):
                    print(name, model, variant, setting, summarise(result["rows"], setting), flush=True)
    meta = {"load_before": load_before, "load_after": os.getloadavg(), "wall_s": time.perf_counter() - started}
    section = report(results, builds, args, meta)
    print(section)
    if args.out:
        if args.append and args.out.exists():
            args.out.write_text(args.out.read_text().rstrip("\n") + "\n\n" + section)
        else:
            args.out.write_text(HEADER + "\n" + section)
    return 0


HEADER = f"""# Local LLM ranking latency (llama.cpp)

Generated by `benchmarks/llm_latency.py` (real models from PyPI packages, real iTHOR graphs, CPU only).
The paper's GPT-4o took {PAPER_GPT4O_SECONDS} s per ranking query.
"""


def report(results: dict, builds: dict, args: argparse.Namespace, meta: dict) -> str:
    lines = [f"## {args.label + ', ' if args.label else ''}{args.threads} threads, {args.graphs} graphs", "",
             f"- machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; load average "
             f"{'/'.join(f'{v:.1f}' for v in meta['load_before'])} before, "
             f"{'/'.join(f'{v:.1f}' for v in meta['load_after'])} after ({meta['wall_s']:.0f} s)",
             f"- command: `.venv/bin/python benchmarks/llm_latency.py --graphs {args.graphs} --threads {args.threads} "
             f"--models {args.models} --rankers {args.rankers} --builds {args.builds}`"]
    for name in builds:
        first = next((r for (b, _, _), r in results.items() if b == name), None)
        if first is None:
            continue
        speed = next((r["prompt_tokens_per_s"] for (b, _, _), r in results.items()
                      if b == name and r["prompt_tokens_per_s"]), None)
        lines.append(f"- build `{name}` ({_portable(first['llama_cpp'])}): CPU features {', '.join(first['features'])}"
                     + (f"; prompt evaluation {speed:.0f} tokens/s" if speed else ""))
    lines += ["", "| build | model | ranker | setting | median s | p90 s | median CPU s | prompt tokens | cached | "
              "hit@1 | n | failures |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (name, model, variant), result in results.items():
        for setting in ("fresh", "follow-up"):
            s = summarise(result["rows"], setting)
            if s:
                lines.append(f"| {name} | {model} | {variant} | {setting} | {s['median_s']:.2f} | {s['p90_s']:.2f} | "
                             f"{s['median_cpu_s']:.2f} | {s['prompt_tokens']:.0f} | {s['cached']:.0f} | "
                             f"{s['hit1']:.2f} | {s['n']} | {s['failures']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
