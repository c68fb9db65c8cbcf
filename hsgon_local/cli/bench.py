"""``hsgon bench latency | cost``: per-component latency and memory, and the episode cost model."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="latency of every pipeline component; the episode cost model")
    bench.add_subparsers(dest="bench_command", metavar="ACTION", required=True)
