"""The committed house v2 report says what its results files hold: the primary metric (SR at the 10-movement
budget, docs/protocol.md "The house protocol") of every row, and the oracle - random headroom, equal a hand count
over the committed results (benchmarks/reports/houses_v2/)."""

from __future__ import annotations

import gzip
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
REPORT = ROOT / "benchmarks" / "reports" / "houses_v2"
BUDGET = 10  # the house protocol's movement budget: SR = SR@10


V2_FILES = ("unconstrained.jsonl.gz", "constrained.jsonl.gz")  # house set v2; seed2026.jsonl.gz is the second set


def _records(names: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
    records = []
    for path in sorted(REPORT.glob("*.jsonl.gz")):
        if names is not None and path.name not in names:
            continue
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            records += [r for r in map(json.loads, handle) if "ranker" in r]
    return records


def _rows() -> list[dict[str, Any]]:
    content = json.loads((REPORT / "report.json").read_text())
    return content["rows"] if isinstance(content, dict) else content


def _hand_success(record: dict[str, Any]) -> bool:
    """Success within the budget, counted from the step records alone."""
    return any(step["success"] for step in record["steps"][:BUDGET])


@pytest.mark.skipif(not (REPORT / "report.json").exists(), reason="no committed house v2 report yet")
def test_every_rows_sr_is_a_hand_count_over_the_committed_results() -> None:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in _records():
        groups[(r["config_digest"], r["ranker"], r["setting"])].append(r)
    rows = [row for row in _rows() if row["set"] in ("houses_v2.json.gz", "houses_v2_2026.json.gz")]
    assert rows
    for row in rows:
        records = groups[(row["config_digest"], row["ranker"], row["setting"])]
        assert records and row["episodes"] == len(records), row["method"]
        hand = sum(_hand_success(r) for r in records) / len(records)
        assert row["budget"] == BUDGET and row["sr"] == pytest.approx(hand), (row["method"], row["setting"])
        assert row["sr_at_k"][-1] == pytest.approx(hand)
        assert all(r["success"] == _hand_success(r) for r in records)  # the runner's flag is the same count


@pytest.mark.skipif(not (REPORT / "report.json").exists(), reason="no committed house v2 report yet")
def test_the_primary_headroom_is_oracle_minus_random_by_hand() -> None:
    by: dict[tuple[str, str, str], dict[str, bool]] = defaultdict(dict)
    for r in _records(V2_FILES):
        by[(r["setting"], r["ranker"], r["config_digest"])][r["episode_id"]] = _hand_success(r)
    content = json.loads((REPORT / "report.json").read_text())
    primary = content.get("primary") if isinstance(content, dict) else None
    checked_primary = False
    for row in _rows():
        if row["ranker"] != "oracle" or row["set"] != "houses_v2.json.gz":
            continue
        oracle = by[(row["setting"], "oracle", row["config_digest"])]
        randoms = [v for (setting, ranker, _), v in by.items() if setting == row["setting"] and ranker == "random"]
        assert len(randoms) == 1
        paired = sorted(set(oracle) & set(randoms[0]))
        delta = sum(oracle[e] - randoms[0][e] for e in paired) / len(paired)
        assert row["comparisons"]["random"]["full"]["delta_sr"] == pytest.approx(delta)
        if primary and (primary["set"], primary["setting"]) == (row["set"], row["setting"]):
            assert primary["spec"] == "oracle:random:SR:unconstrained" and primary["episodes"] == len(paired)
            assert primary["delta"] == pytest.approx(delta)
            checked_primary = True
    assert primary is not None and checked_primary, "the report declares the house protocol's primary comparison"
