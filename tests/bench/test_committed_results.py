"""The committed benchmark results are what the code produces: for every results file under benchmarks/ (the room
set, the LLM rankers, the houses), the first scene's jobs, rerun from the file's own header (its configuration),
give the committed lines byte for byte (the first scene only, to keep the suite short).

One exception, which is the model's and not ours: a llama.cpp ranker's log-likelihoods (the scores it ranks by)
and its token counts differ in their last digits from one llama.cpp build to another (the portable build this
machine installs gives co-occurrence scores up to ~0.3 apart from the build that wrote ``ithor_llm``). Its lines
must match in everything else: every decision, path, success, graph and query count."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import skip_or_fail

from hsgon_local.bench.benchmark import header_line, run_benchmark
from hsgon_local.types.errors import UserError

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = ROOT / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
from committed_results import committed_files, plan_of, read_lines  # noqa: E402 - benchmarks/ is not a package

COMMITTED = committed_files()


def test_every_committed_results_file_is_covered() -> None:
    names = {str(p.relative_to(BENCHMARKS)) for p in COMMITTED}
    assert {"reports/ithor_oracle/results.jsonl", "reports/ithor_llm/results.jsonl",
            "reports/houses_oracle/results.jsonl.gz", "reports/local_ranker/kitchens_bedrooms/results.jsonl.gz",
            "reports/local_ranker/livingrooms_bathrooms/results.jsonl"} <= names


@pytest.mark.parametrize("results", COMMITTED, ids=lambda p: str(p.parent.relative_to(BENCHMARKS / "reports")))
def test_the_first_scene_of_a_committed_results_file_reproduces(results: Path, tmp_path: Path) -> None:
    lines = read_lines(results)
    header, records = json.loads(lines[0]), [json.loads(line) for line in lines[1:]]
    assert header["format"] == "hsgon_results/v2"
    rankers = list(dict.fromkeys(r["ranker"] for r in records))
    settings = list(dict.fromkeys(r["setting"] for r in records))
    episode_ids = list(dict.fromkeys(r["episode_id"] for r in records))
    assert len(records) == len(episode_ids) * len(rankers) * len(settings)  # every job of the plan, once
    first_scene = records[0]["scene"]
    try:
        plan = plan_of(header["header"], [r for r in records if r["scene"] == first_scene])
    except UserError as exc:  # a model file of its rankers that is not installed here: skip (fail under CI)
        skip_or_fail(f"{results.parent.name}: {exc}")
    assert header_line(plan) == lines[0]  # the same configuration
    committed = lines[: 1 + len(plan.jobs)]
    assert {json.loads(line)["scene"] for line in committed[1:]} == {first_scene}
    out = tmp_path / "rerun.jsonl"
    assert run_benchmark(plan, out) == len(plan.jobs)
    rerun = out.read_text().splitlines(keepends=True)
    assert len(rerun) == len(committed) and rerun[0] == committed[0]
    for new, old in zip(rerun[1:], committed[1:], strict=True):
        if "ranker" in json.loads(old)["config"].get("models", {}):  # a model ranker: all but the build's digits
            assert _without_model_digits(json.loads(new)) == _without_model_digits(json.loads(old))
        else:
            assert new == old


def _without_model_digits(record: dict[str, Any]) -> dict[str, Any]:
    steps = [{**step, "goal": {**step["goal"], "score": None},
              "runner_up": step["runner_up"] and {**step["runner_up"], "score": None}} for step in record["steps"]]
    queries = {k: v for k, v in record["queries"].items() if not (k.startswith("llm_") and k.endswith("_tokens"))}
    return {**record, "steps": steps, "queries": queries}
