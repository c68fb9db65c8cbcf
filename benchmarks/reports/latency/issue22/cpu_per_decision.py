"""CPU seconds per ranker decision (``time.process_time``, both llama.cpp threads) on ``hsgon bench latency``'s
own inputs and protocol (its ``child_rank``: a reset, a fresh decision on the first-scan graph, its follow-up on
the full graph with the first choice visited; the first episode is the warm-up), pinned to 2 CPUs. On a shared
machine CPU seconds are the fair figure beside the wall medians of ``hsgon bench latency``.

    taskset -c 0,1 python benchmarks/reports/latency/issue22/cpu_per_decision.py llm [--episodes 30]

Prints one JSON line: CPU and wall medians (all decisions, fresh, follow-up) and each episode's two choices.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from hsgon_local.bench import latency
from hsgon_local.config.run_config import make_run_config
from hsgon_local.types.interfaces import Resettable


def timed(call):
    cpu, wall = time.process_time(), time.perf_counter()
    value = call()
    return time.process_time() - cpu, time.perf_counter() - wall, value


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ranker", help="a local ranker: llm, cooccurrence, likelihood, lgx, ...")
    parser.add_argument("--episodes", type=int, default=30)
    args = parser.parse_args()
    config = latency.pinned_config(make_run_config("local", args.ranker), 2)
    graphs = latency.Inputs(config).graphs()
    _, ranker = latency._build(config, "ranker")
    samples: dict[str, list[float]] = {"cpu_fresh": [], "cpu_follow_up": [], "wall_fresh": [], "wall_follow_up": []}
    choices = []
    for index, (target, half, full) in enumerate(latency._cycle(graphs, args.episodes + 1)):
        if isinstance(ranker, Resettable):
            ranker.reset(config.seed)
        cpu, wall, first = timed(lambda t=target, h=half: ranker.rank(t, h, set()))
        visited = {first.best.node_id} if first.best is not None else set()
        cpu2, wall2, second = timed(lambda t=target, f=full, v=visited: ranker.rank(t, f, v))
        choices.append([r.best.node_id if r.best else None for r in (first, second)])
        if index:  # the first episode loads the model and touches its pages
            for key, value in (("cpu_fresh", cpu), ("cpu_follow_up", cpu2), ("wall_fresh", wall), ("wall_follow_up", wall2)):
                samples[key].append(value)

    def median(*keys: str) -> float:
        return round(statistics.median([x for k in keys for x in samples[k]]), 3)

    print(json.dumps({"ranker": args.ranker, "episodes": args.episodes,
                      "cpu_s": {"all": median("cpu_fresh", "cpu_follow_up"), "fresh": median("cpu_fresh"),
                                "follow_up": median("cpu_follow_up")},
                      "wall_s": {"all": median("wall_fresh", "wall_follow_up"), "fresh": median("wall_fresh"),
                                 "follow_up": median("wall_follow_up")},
                      "choices": choices}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
