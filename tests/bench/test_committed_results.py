"""The committed benchmark results are what the code produces: the first scene's jobs, rerun from the file's
own header (its configuration), give the committed lines byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

from hsgon_local.bench.benchmark import header_line, plan_jobs, read_results_file, run_benchmark
from hsgon_local.config.run_config import make_run_config
from hsgon_local.evaluation.episodes import load_episodes

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "reports" / "ithor_oracle" / "results.jsonl"
EPISODES = ROOT / "benchmarks" / "episodes_ithor_v1.json"


def test_the_first_scene_of_the_committed_results_reproduces(tmp_path: Path) -> None:
    header, records = read_results_file(RESULTS)
    assert header is not None and header["format"] == "hsgon_results/v2"
    rankers = list(dict.fromkeys(r["ranker"] for r in records))
    settings = list(dict.fromkeys(r["setting"] for r in records))
    first_scene = records[0]["scene"]
    episodes = [e for e in load_episodes(EPISODES) if e.scene == first_scene]
    plan = plan_jobs(episodes, make_run_config("local"), rankers, settings)
    assert header_line(plan) == RESULTS.read_text().splitlines(keepends=True)[0]  # the same configuration
    out = tmp_path / "rerun.jsonl"
    assert run_benchmark(plan, out) == len(plan.jobs)
    committed = RESULTS.read_text().splitlines(keepends=True)[: 1 + len(plan.jobs)]
    assert out.read_text().splitlines(keepends=True) == committed
    assert len(records) == len(load_episodes(EPISODES)) * len(rankers) * len(settings)
    assert {json.loads(line)["scene"] for line in committed[1:]} == {first_scene}
