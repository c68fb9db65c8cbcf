"""``hsgon benchmark episodes | run | report``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hsgon_local.backends import PERCEPTION, PROFILES, RANKERS
from hsgon_local.cli.common import add_common, emit_json, scenes_from

BENCHMARK_RANKERS = ("semantic", "nonhier", "random", "nearest")


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("benchmark", help="the zero-shot episode benchmark")
    actions = bench.add_subparsers(dest="benchmark_command", metavar="ACTION", required=True)

    episodes = actions.add_parser("episodes", help="generate the episode set from a scene file")
    episodes.add_argument("--out", type=Path, required=True)
    episodes.add_argument("--seed", type=int, default=2024)
    episodes.add_argument("--per-scene", type=int, default=3)
    add_common(episodes)
    episodes.set_defaults(handler=make_episodes)

    run = actions.add_parser("run", help="rankers x settings over an episode file (JSONL out)")
    run.add_argument("--episodes", type=Path, required=True)
    run.add_argument("--out", type=Path, required=True, help="results JSONL (wall times go to *.timing.jsonl)")
    run.add_argument("--rankers", default=",".join(BENCHMARK_RANKERS), help=f"comma list of {', '.join(RANKERS)}")
    run.add_argument("--settings", default="constrained,unconstrained")
    run.add_argument("--workers", type=int, default=1)
    run.add_argument("--resume", action="store_true",
                     help="continue a results file (a damaged file is refused, naming its line)")
    run.add_argument("--limit", type=int, help="only the first N episodes (smoke runs)")
    run.add_argument("--backend", choices=sorted(PROFILES), default="local")
    run.add_argument("--perception", choices=sorted(PERCEPTION), default="oracle")
    run.add_argument("--llm-model", metavar="GGUF")
    run.add_argument("--base-url")
    run.add_argument("--cache-dir")
    add_common(run)
    run.set_defaults(handler=run_benchmark)

    report = actions.add_parser("report", help="markdown/CSV/JSON tables and a bar chart from a results file")
    report.add_argument("results", type=Path)
    report.add_argument("--out", type=Path, required=True, help="output folder")
    report.add_argument("--json", action="store_true")
    report.set_defaults(handler=make_report)


def make_episodes(args: argparse.Namespace) -> int:
    from hsgon_local.episodes import generate_episodes, write_episodes

    scenes = scenes_from(args)

    def progress(done: int, total: int) -> None:
        print(f"\rscenes {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    content = generate_episodes(scenes, seed=args.seed, per_scene=args.per_scene, progress=progress)
    write_episodes(content, args.out)
    if args.json:
        emit_json(content["summary"])
    else:
        summary = content["summary"]
        print(f"{summary['episodes']} episodes from {summary['scenes']} scenes -> {args.out}")
        print("dropped: " + ", ".join(f"{k} {v}" for k, v in summary["dropped"].items()))
        print("by category: " + ", ".join(f"{k} {v}" for k, v in summary["by_category"].items()))
    return 0


def run_benchmark(args: argparse.Namespace) -> int:
    from hsgon_local.benchmark import RunConfig, plan_jobs, progress_bar
    from hsgon_local.benchmark import run_benchmark as run_jobs
    from hsgon_local.episodes import load_episodes
    from hsgon_local.scenes import default_scenes_path

    rankers = [r.strip() for r in args.rankers.split(",") if r.strip()]
    unknown = [r for r in rankers if r not in RANKERS]
    if unknown:
        raise LookupError(f"unknown ranker(s) {', '.join(unknown)}; choose from {', '.join(RANKERS)}")
    if args.workers < 1:
        raise LookupError("--workers must be at least 1")
    episodes = load_episodes(args.episodes)[: args.limit]
    jobs = plan_jobs(episodes, rankers, [s.strip() for s in args.settings.split(",") if s.strip()])
    config = RunConfig(scenes_path=args.scenes or default_scenes_path(), backend=args.backend,
                       perception=args.perception, llm_model=args.llm_model, base_url=args.base_url,
                       cache_dir=args.cache_dir)
    ran = run_jobs(jobs, args.out, config, workers=args.workers, resume=args.resume, progress=progress_bar())
    if args.json:
        emit_json({"jobs": len(jobs), "ran": ran, "out": str(args.out)})
    else:
        print(f"{ran} episode(s) run, {len(jobs)} in {args.out}")
    return 0


def make_report(args: argparse.Namespace) -> int:
    from hsgon_local.report import write_report

    paths = write_report(args.results, args.out)
    if args.json:
        emit_json({k: str(v) for k, v in paths.items()})
    else:
        print(paths["markdown"].read_text())
        print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0
