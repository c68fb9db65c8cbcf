"""The episode cost model on a built results file and built latency reports, against hand-computed seconds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hsgon_local.bench.cost_model import CostModelError, cost_report, load_latency, markdown, write_cost

ROOT = Path(__file__).resolve().parents[2]


def _component(median: float, **extra: object) -> dict:
    return {"warm": {"n": 5, "median_s": median, "p90_s": median, "min_s": median, "max_s": median}, **extra}


def _latency(path: Path, backend: str, lvlm: dict, rank: dict) -> Path:
    report = {
        "format": "hsgon_latency/v1", "cpus": {"threads": 2},
        "provenance": {"config": {"backend": backend, "lvlm": {"type": f"{backend}-lvlm"},
                                  "ranker": {"type": f"{backend}-ranker"}}},
        "components": {"detect": _component(0.001), "lvlm": lvlm, "segment": _component(0.003),
                       "graph": _component(0.004), "rank": rank, "plan": _component(0.0005),
                       "render": _component(0.002), "encode": _component(9.0)},
    }
    path.write_text(json.dumps(report))
    return path


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    records = [
        {"job": "e1|constrained|semantic|d", "label": "semantic", "ranker": "semantic", "setting": "constrained",
         "success": True, "num_steps": 2, "queries": {"frames": 24, "lvlm_objects": 10, "rank_decisions": 2}},
        {"job": "e2|constrained|semantic|d", "label": "semantic", "ranker": "semantic", "setting": "constrained",
         "success": False, "num_steps": 3, "queries": {"frames": 36, "lvlm_objects": 20, "rank_decisions": 3}},
    ]
    results = tmp_path / "results.jsonl"
    header = {"format": "hsgon_results/v2", "header": {}}
    results.write_text("".join(json.dumps(r) + "\n" for r in [header, *records]))
    timing = [{"job": "e1|constrained|semantic|d", "seconds": 0.5, "timing": {"detect": {"seconds": 0.02},
                                                                             "episode": {"seconds": 0.5}}},
              {"job": "e2|constrained|semantic|d", "seconds": 0.7, "timing": {"detect": {"seconds": 0.04}}}]
    (tmp_path / "results.timing.jsonl").write_text("".join(json.dumps(t) + "\n" for t in timing) + '{"torn')
    oracle = _latency(tmp_path / "oracle.json", "local", _component(0.002), _component(0.01))
    model = _latency(tmp_path / "model.json", "openai", _component(1.0, per_request_s=0.5),
                     _component(0.6, variants={"fresh": {"median_s": 1.0}, "follow_up": {"median_s": 0.25}}))
    return {"results": results, "oracle": oracle, "model": model}


def test_expected_seconds_equal_the_hand_computed_ones(files: dict[str, Path]) -> None:
    report = cost_report(files["results"], [load_latency(files["oracle"]), load_latency(files["model"])])
    (row,) = report["rows"]
    assert (row["method"], row["setting"], row["episodes"]) == ("semantic", "constrained", 2)
    local = row["expected"]["local (local-lvlm, local-ranker; 2 CPU)"]
    # per frame: detect 0.001, lvlm 0.002, segment 0.003, graph 0.004, render 0.002; 30 frames on average;
    # rank 0.01 per decision (2.5 on average); plan 0.0005 per move (2.5 on average)
    assert local["stages"] == pytest.approx({"detect": 0.03, "lvlm": 0.06, "segment": 0.09, "graph": 0.12,
                                             "rank": 0.025, "plan": 0.00125, "render": 0.06})
    assert local["total"] == pytest.approx(0.38625)
    openai = row["expected"]["openai (openai-lvlm, openai-ranker; 2 CPU)"]
    # LVLM per request 0.5 s x the objects (no requests counted: one query per object): (10 + 20) / 2 x 0.5;
    # rank: fresh 1.0 + follow-ups 0.25 x (1, 2) -> (1.25 + 1.5) / 2
    assert openai["stages"]["lvlm"] == pytest.approx(7.5)
    assert openai["stages"]["rank"] == pytest.approx(1.375)
    assert openai["total"] == pytest.approx(0.03 + 7.5 + 0.09 + 0.12 + 1.375 + 0.00125 + 0.06)
    # the paper's GPT-4o latencies on these counts: 15 objects x 3.584 s, 2.5 decisions x 6.683 s
    assert row["paper_priced"] == pytest.approx({"lvlm": 53.76, "llm": 16.7075, "total": 70.4675})
    measured = row["measured"]
    assert (measured["episodes"], measured["of"]) == (2, 2)  # the torn last timing line is skipped
    assert measured["seconds"] == pytest.approx(0.6) and measured["stages"] == pytest.approx({"detect": 0.03})


def test_model_requests_are_used_when_the_run_counted_them(files: dict[str, Path], tmp_path: Path) -> None:
    record = {"job": "x", "label": "llm (gpt-4o)", "ranker": "llm", "setting": "unconstrained", "success": True,
              "num_steps": 1, "queries": {"frames": 12, "lvlm_objects": 30, "lvlm_requests": 4, "rank_decisions": 1,
                                          "llm_requests": 1}}
    results = tmp_path / "llm.jsonl"
    results.write_text(json.dumps(record) + "\n")
    (row,) = cost_report(results, [load_latency(files["model"])])["rows"]
    stages = row["expected"]["openai (openai-lvlm, openai-ranker; 2 CPU)"]["stages"]
    assert stages["lvlm"] == pytest.approx(4 * 0.5) and stages["rank"] == pytest.approx(1.0)
    assert row["paper_priced"]["lvlm"] == pytest.approx(4 * 3.584) and row["measured"] is None


def test_without_requests_the_graphs_instances_are_the_lvlm_queries(files: dict[str, Path], tmp_path: Path) -> None:
    record = {"job": "y", "ranker": "semantic", "setting": "constrained", "success": True, "num_steps": 0,
              "queries": {"frames": 12, "lvlm_objects": 30},
              "graph": {"countertop(ws_0)": ["bread(obj_1)", "mug(obj_2)"], "sink(ws_1)": ["cup(obj_3)"], "bed(ws_2)": []}}
    results = tmp_path / "graph.jsonl"
    results.write_text(json.dumps(record) + "\n")
    (row,) = cost_report(results, [load_latency(files["model"])])["rows"]
    assert row["expected"]["openai (openai-lvlm, openai-ranker; 2 CPU)"]["stages"]["lvlm"] == pytest.approx(3 * 0.5)
    assert row["paper_priced"]["lvlm"] == pytest.approx(3 * 3.584) and row["paper_priced"]["llm"] == 0.0


def test_the_report_prints_the_paper_beside_the_model(files: dict[str, Path], tmp_path: Path) -> None:
    report = cost_report(files["results"], [load_latency(files["oracle"])])
    text = write_cost(report, tmp_path / "out")
    assert "73.32 s per episode" in text and "16.3 LVLM queries x 3.584 s = 58.42 s" in text
    assert "| the paper (GPT-4o, measured) |  | 58.419 |  |  | 16.039 |  |  | 73.320 |" in text
    assert "| measured wall time (2 of 2 episodes) | 0.030 |" in text
    assert json.loads((tmp_path / "out" / "cost.json").read_text())["rows"] == report["rows"]
    assert text == markdown(report)


def test_bad_files_are_refused_naming_them(files: dict[str, Path], tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CostModelError, match="bad.json"):
        load_latency(bad)
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(CostModelError, match="not a latency report"):
        load_latency(bad)
    report = load_latency(files["oracle"])
    del report["components"]["plan"]
    with pytest.raises(CostModelError, match="'plan'"):
        cost_report(files["results"], [report])


@pytest.mark.parametrize("case", ["missing results", "latency is a results file", "results is a directory"])
def test_cli_exit_2_naming_the_file(files: dict[str, Path], tmp_path: Path, case: str) -> None:
    args = {"missing results": [str(tmp_path / "none.jsonl"), str(files["oracle"])],
            "latency is a results file": [str(files["results"]), str(files["results"])],
            "results is a directory": [str(tmp_path), str(files["oracle"])]}[case]
    result = subprocess.run([sys.executable, "-m", "hsgon_local", "bench", "cost", *args], capture_output=True,
                            text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert Path(args[0]).name in result.stderr or Path(args[1]).name in result.stderr


def test_cli_prints_and_writes(files: dict[str, Path], tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "hsgon_local", "bench", "cost", str(files["results"]),
                             str(files["oracle"]), str(files["model"]), "--out", str(tmp_path / "cost")],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "73.32" in result.stdout and (tmp_path / "cost" / "cost.md").read_text() == result.stdout
