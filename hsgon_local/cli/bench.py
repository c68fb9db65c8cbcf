"""``hsgon bench latency | cost``: per-component latency and memory, and the episode cost model."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from hsgon_local.cli.common import check_output_dir, emit_json
from hsgon_local.cli.run_options import add_run_options, episode_config


def register(subparsers: argparse._SubParsersAction) -> None:
    from hsgon_local.bench.latency import COMPONENTS

    bench = subparsers.add_parser("bench", help="latency of every pipeline component; the episode cost model")
    actions = bench.add_subparsers(dest="bench_command", metavar="ACTION", required=True)

    latency = actions.add_parser("latency", help="cold/warm time and peak memory of each component, one process each")
    latency.add_argument("--components", default=",".join(COMPONENTS), help=f"comma list of {','.join(COMPONENTS)}")
    latency.add_argument("--cpus", type=int, help="pin to this many cores and set every library's thread count")
    latency.add_argument("--repeat", type=int, default=10, help="warm calls per component (default 10)")
    latency.add_argument("--out", type=Path, required=True, help="folder for latency.json, latency.md, latency.png")
    latency.add_argument("--name", default="latency", help="file name stem in --out (default latency)")
    latency.add_argument("--json", action="store_true", help="the report as JSON on stdout")
    add_run_options(latency)
    latency.set_defaults(handler=run_latency)

    cost = actions.add_parser("cost", help="expected seconds per episode and stage from query counts and a latency report")
    cost.add_argument("results", type=Path, help="a benchmark results JSONL (its .timing.jsonl beside it is used too)")
    cost.add_argument("latency", type=Path, nargs="+", help="one or more latency reports (latency.json)")
    cost.add_argument("--out", type=Path, help="folder for cost.md and cost.json")
    cost.add_argument("--json", action="store_true")
    cost.set_defaults(handler=run_cost)


def _command(argv_tail: list[str]) -> str:
    """The command line as a report records it: a path under the working directory relative to it, any other
    absolute path as DIR/its name, so a committed report names no folder of the machine it ran on."""
    return "hsgon " + " ".join(shlex.quote(_portable(a)) for a in argv_tail)


def _portable(argument: str) -> str:
    flag, equals, value = argument.rpartition("=") if argument.startswith("--") else ("", "", argument)
    if not value.startswith("/"):
        return argument
    path, here = Path(os.path.normpath(value)), Path.cwd()
    portable = str(path.relative_to(here)) if path.is_relative_to(here) else f"DIR/{path.name}"
    return f"{flag}{equals}{portable}"


def run_latency(args: argparse.Namespace) -> int:
    import re

    from hsgon_local.bench.latency import LatencyRequest, check_components, check_request, measure, write_report

    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", args.name):
        from hsgon_local.cli import UserError

        raise UserError(f"--name must be 1..64 letters, digits, '.', '_' or '-', got {args.name[:80]!r}")
    out = check_output_dir(args.out, "--out")
    request = check_request(LatencyRequest(episode_config(args), check_components(args.components), args.repeat,
                                           args.cpus))

    def progress(name: str) -> None:
        print(f"hsgon bench latency: measuring {name} ...", file=sys.stderr, flush=True)

    report = measure(request, progress)
    paths = write_report(report, out, _command(sys.argv[1:]), args.name)
    if args.json:
        emit_json(report)
    else:
        print(paths["markdown"].read_text())
        print("written: " + ", ".join(str(p) for p in paths.values()))
    failed = [name for name, entry in report["components"].items() if "error" in entry]
    if failed:
        print(f"hsgon: failed: {', '.join(failed)} could not be measured (see the report)", file=sys.stderr)
        return 1
    return 0


def run_cost(args: argparse.Namespace) -> int:
    from hsgon_local.bench.cost_model import cost_report, load_latency, write_cost

    out = check_output_dir(args.out, "--out") if args.out else None
    reports = [load_latency(path) for path in args.latency]
    report = cost_report(args.results, reports)
    text = write_cost(report, out) if out else None
    if args.json:
        emit_json(report)
    else:
        from hsgon_local.bench.cost_model import markdown

        sys.stdout.write(text or markdown(report))
    return 0
