"""Issue 21's figures: the room set under map = "observed" beside map = "given" (paired per ranker and setting),
the cost of one map growth on a 10,000-point map, and of a decision with the observed map vs the given one.

    .venv/bin/python benchmarks/map_modes.py compare GIVEN.jsonl OBSERVED.jsonl     # markdown table
    .venv/bin/python benchmarks/map_modes.py given RESULTS.jsonl --limit 60 --rankers A,B  # GIVEN.jsonl on stdout
    .venv/bin/python benchmarks/map_modes.py costs                                # growth and decision ms
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from hsgon_local.bench.benchmark import read_results_file
from hsgon_local.bench.stats import compare


def compare_files(given: Path, observed: Path) -> str:
    _, a = read_results_file(given)
    _, b = read_results_file(observed)
    lines = ["| ranker | setting | episodes | SR given | SR observed | ΔSR [95% CI] | ΔSR@1 [95% CI] | ΔSPL [95% CI] | "
             "McNemar p | observed steps refused |",
             "|---|---|---:|---:|---:|---|---|---|---:|---:|"]
    for ranker in dict.fromkeys(r["ranker"] for r in a):
        for setting in dict.fromkeys(r["setting"] for r in a):
            ga = [r for r in a if r["ranker"] == ranker and r["setting"] == setting]
            ob = [r for r in b if r["ranker"] == ranker and r["setting"] == setting]
            full, first = compare(ob, ga), compare(ob, ga, k=1)
            steps = [s for r in ob for s in r["steps"]]
            refused = sum(bool(s.get("blocked")) for s in steps)
            lines.append(
                f"| {ranker} | {setting} | {full.episodes} | {np.mean([r['success'] for r in ga]):.3f} | "
                f"{np.mean([r['success'] for r in ob]):.3f} | {full.delta_sr:+.3f} [{full.sr_ci[0]:+.3f}, "
                f"{full.sr_ci[1]:+.3f}] | {first.delta_sr:+.3f} [{first.sr_ci[0]:+.3f}, {first.sr_ci[1]:+.3f}] | "
                f"{full.delta_spl:+.3f} [{full.spl_ci[0]:+.3f}, {full.spl_ci[1]:+.3f}] | {full.mcnemar_p:.4f} | "
                f"{refused}/{len(steps)} |")
    return "\n".join(lines)


def given_lines(results: Path, limit: int, rankers: list[str]) -> str:
    """The given-map side: a results file's header and its lines of the first ``limit`` episodes and these rankers,
    unchanged (the given map is the room benchmark's default, so its committed results are that run)."""
    lines = results.read_text().splitlines(keepends=True)
    episodes: dict[str, None] = {}
    kept = [lines[0]]
    for line in lines[1:]:
        record = json.loads(line)
        episodes.setdefault(record["episode_id"])
        if list(episodes).index(record["episode_id"]) < limit and record["ranker"] in rankers:
            kept.append(line)
    return "".join(kept)


def growth_cost(repeats: int = 21) -> dict[str, float]:
    """Median ms of one FreeSpaceMap.grow on a 10,000-point map (9,000 -> 10,000 points), unconstrained range,
    with 24 scan positions' sight lines already drawn."""
    from hsgon_local.mapping.free_space import FreeSpaceMap
    from hsgon_local.mapping.grid import ReachableGrid

    xs, zs = np.meshgrid(np.arange(100), np.arange(100), indexing="ij")
    points = np.stack([xs.ravel(), zs.ravel()], 1) * 0.25
    part, rest = points[points[:, 0] < 22.5], points[points[:, 0] >= 22.5]
    times = []
    for _ in range(repeats):
        space = FreeSpaceMap(ReachableGrid(part), depth_range=10.0)
        for k in range(24):
            space.look_from((float(k % 6) * 3.0, float(k // 6) * 5.0))
        start = time.perf_counter()
        space.grow(rest)
        times.append(1e3 * (time.perf_counter() - start))
    return {"grow_ms_median": statistics.median(times), "grid_points": float(len(space.grid.points))}


def decision_cost(repeats: int = 15) -> dict[str, float]:
    """Median ms of HSGONAgent.decide after a 12-view scan of FloorPlan1, given map vs observed map (both settings)."""
    from hsgon_local.agent.assembly import make_agent, make_backend
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.evaluation.runs import make_environment
    from hsgon_local.types import Pose
    from hsgon_local.types.protocol import SETTINGS

    out: dict[str, float] = {}
    for setting in ("constrained", "unconstrained"):
        config = make_run_config("local", "semantic", setting=setting)
        env = make_environment(config.environment)
        agent = make_agent(make_backend(config))
        start = env.start_pose("FloorPlan1")
        for mode in ("given", "observed"):
            times = []
            for _ in range(repeats):
                observation = env.reset("FloorPlan1", Pose(start.x, start.y, start.z, start.yaw, 30.0))
                agent.reset("kettle", env.grid if mode == "given" else None, SETTINGS[setting], 0)
                for _ in range(11):
                    agent.act(observation)
                    observation = env.rotate(30.0)
                agent.integrate(observation)
                begin = time.perf_counter()
                agent.decide(observation)
                times.append(1e3 * (time.perf_counter() - begin))
            out[f"decide_ms_{mode}_{setting}"] = statistics.median(times)
    return out


if __name__ == "__main__":
    if sys.argv[1] == "compare":
        print(compare_files(Path(sys.argv[2]), Path(sys.argv[3])))
    elif sys.argv[1] == "given":
        parser = argparse.ArgumentParser(prog="map_modes.py given")
        parser.add_argument("results", type=Path)
        parser.add_argument("--limit", type=int, required=True)
        parser.add_argument("--rankers", required=True)
        args = parser.parse_args(sys.argv[2:])
        sys.stdout.write(given_lines(args.results, args.limit, args.rankers.split(",")))
    else:
        print({**growth_cost(), **decision_cost()})
