"""``hsgon benchmark episodes | run | report``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hsgon_local.cli.common import add_common, check_output_dir, check_output_file, emit_json, scenes_from
from hsgon_local.cli.run_options import add_run_options

# the oracle and chance references (oracle, random) run with every benchmark: a report prints the headroom between them
BENCHMARK_RANKERS = ("oracle", "semantic", "nonhier", "vlfm", "random", "nearest")


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("benchmark", help="the zero-shot episode benchmark")
    actions = bench.add_subparsers(dest="benchmark_command", metavar="ACTION", required=True)

    episodes = actions.add_parser("episodes", help="generate the episode set from a scene file")
    episodes.add_argument("--out", type=Path, required=True)
    episodes.add_argument("--seed", type=int, default=2024)
    episodes.add_argument("--per-scene", type=int, default=3, help="targets drawn per scene (default 3)")
    episodes.add_argument("--kind", default="room", help="room (default): the rooms of the scene file; house: its "
                          "houses (from `hsgon scenes compose`), targets in one room, the start in another")
    episodes.add_argument("--starts", default="room", help="house episodes' starts: room (default, v1): another "
                          "room's own start; doorway: 0.75-1.75 m from a doorway of another room, facing it, no target "
                          "in the start scan, another room's workspace seen through a door (docs/protocol.md)")
    add_common(episodes)
    episodes.set_defaults(handler=make_episodes)

    run = actions.add_parser("run", help="rankers x settings over an episode file (JSONL out)")
    run.add_argument("--episodes", type=Path, required=True)
    run.add_argument("--out", type=Path, required=True, help="results JSONL (wall times go to *.timing.jsonl)")
    run.add_argument("--rankers", default=",".join(BENCHMARK_RANKERS),
                     help="comma list of oracle, semantic, nonhier, vlfm, random, nearest, llm, likelihood "
                          "(default: all but the model rankers llm and likelihood)")
    run.add_argument("--settings", default="constrained,unconstrained")
    run.add_argument("--workers", type=int, default=1, help="worker processes (at most one per scene; default 1)")
    run.add_argument("--resume", action="store_true",
                     help="continue a results file (a damaged file or another configuration is refused)")
    run.add_argument("--executor", choices=("local", "ray"), default="local",
                     help="local worker processes, or Ray tasks (one scene each; with ray, --workers > 1 sizes the "
                          "local Ray cluster, default every core); the same result bytes either way")
    run.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster (auto, HOST:PORT or ray://HOST:PORT)")
    run.add_argument("--limit", type=int, help="only the first N episodes (smoke runs)")
    run.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    add_run_options(run, benchmark=True)
    run.set_defaults(handler=run_benchmark)

    report = actions.add_parser("report", help="markdown/CSV/JSON tables and a bar chart from a results file")
    report.add_argument("results", type=Path, nargs="+", help="one or more results files (rows are kept apart by "
                        "configuration, never pooled)")
    report.add_argument("--out", type=Path, required=True, help="output folder")
    report.add_argument("--json", action="store_true")
    report.add_argument("--primary", metavar="A:B:METRIC:SETTING", help="the report's one primary comparison: A, B a "
                        "ranker name (semantic, random, oracle, ...) or a full row label; METRIC SR, SPL or SR@K; SETTING "
                        "constrained or unconstrained. Default: semantic:random:SR:unconstrained (else constrained), "
                        "stated in the report")
    report.set_defaults(handler=make_report)


def make_episodes(args: argparse.Namespace) -> int:
    from hsgon_local.cli import UserError
    from hsgon_local.evaluation.episodes import KINDS, START_RULES, generate_episodes, write_episodes

    if args.kind not in KINDS:
        raise UserError(f"--kind {args.kind!r}: expected one of {', '.join(KINDS)}")
    if args.starts not in START_RULES:
        raise UserError(f"--starts {args.starts!r}: expected one of {', '.join(START_RULES)}")
    if args.starts != "room" and args.kind != "house":
        raise UserError(f"--starts {args.starts}: only house episodes (--kind house) start at a doorway")
    if not 1 <= args.per_scene <= 100:
        raise UserError(f"--per-scene must be 1..100 targets per scene, got {args.per_scene}")
    args.out = check_output_file(args.out, "--out")
    scenes = scenes_from(args)

    def progress(done: int, total: int) -> None:
        print(f"\rscenes {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    content = generate_episodes(scenes, seed=args.seed, per_scene=args.per_scene, progress=progress, kind=args.kind,
                                starts=args.starts)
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
    import os

    from hsgon_local.bench.benchmark import check_results_paths, plan_jobs, progress_bar
    from hsgon_local.bench.benchmark import run_benchmark as run_jobs
    from hsgon_local.cli import UserError
    from hsgon_local.cli.run_options import base_config, configure, given_field_flags, refuse_unused
    from hsgon_local.evaluation.episodes import load_episodes

    if args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    if args.limit is not None and args.limit < 1:
        raise UserError(f"--limit must be a positive number of episodes, got {args.limit}")
    check_executor(args)
    out = check_output_file(args.out, "--out")
    check_results_paths(out)
    base = base_config(args)
    from dataclasses import replace

    from hsgon_local.evaluation.episodes import episode_set_map, episode_set_max_steps

    if args.max_steps is None:  # the episode set fixes its movement budget (rooms 5, houses 10) unless asked
        base = replace(base, protocol=replace(base.protocol, max_steps=episode_set_max_steps(args.episodes)))
    if args.map is None:  # and its map: rooms the given grid, houses the agent's own (issue 21) unless asked
        base = replace(base, protocol=replace(base.protocol, map=episode_set_map(args.episodes)))
    flags = given_field_flags(args)
    used: set[str] = set()
    episodes = load_episodes(args.episodes)[: args.limit]
    plan = plan_jobs(episodes, lambda ranker, setting: configure(base, ranker, setting, flags, used),
                     args.rankers.split(","), args.settings.split(","))
    refuse_unused(flags, used, plan.jobs[0].config)
    scenes = len({job.episode.scene for job in plan.jobs})
    workers = min(args.workers, scenes)  # a worker takes whole scenes: more would sit idle
    cores = os.cpu_count() or 1
    if workers > cores:
        print(f"hsgon: warning: {workers} workers on {cores} cores will run slower than {cores}", file=sys.stderr)
    ran = run_jobs(plan, out, workers=workers, resume=args.resume, progress=progress_bar(), executor=args.executor,
                   ray_address=args.ray_address)
    if args.json:
        emit_json({"jobs": len(plan.jobs), "ran": ran, "out": str(out)})
    else:
        print(f"{ran} episode(s) run, {len(plan.jobs)} in {out}")
    return 0


def check_executor(args: argparse.Namespace) -> None:
    """--executor ray needs the ray package; --ray-address only means something with it."""
    from hsgon_local.bench.benchmark import check_ray_address
    from hsgon_local.cli import UserError

    if args.ray_address is not None and args.executor != "ray":
        raise UserError("--ray-address needs --executor ray")
    check_ray_address(args.ray_address)  # its form here; the connection is tried (bounded) before the first job
    if args.executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            from hsgon_local.types.errors import missing_extra

            raise missing_extra("ray", "ray", "--executor ray") from None


def make_report(args: argparse.Namespace) -> int:
    from hsgon_local.bench.report import parse_primary, write_report

    primary = parse_primary(args.primary) if args.primary is not None else None  # before any file is read
    out = check_output_dir(args.out, "--out")
    paths = write_report(args.results, out, primary)
    if args.json:
        emit_json({k: str(v) for k, v in paths.items()})
    else:
        print(paths["markdown"].read_text())
        print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0
