"""The Table-3-shaped report, on a hand-made results file: SR/SPL computed directly, bootstrap
intervals, the category split, the paper's numbers labelled, CSV, PNG, errors and the CLI."""

from __future__ import annotations

import csv
import io
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from hsgon_local.benchmark import ResultsFileError, timing_path
from hsgon_local.cli import EXIT_BAD_INPUT, main
from hsgon_local.report import (
    CSV_FIELDS,
    PAPER_TABLE3,
    RANKER_LABELS,
    bar_chart,
    bootstrap_interval,
    markdown,
    summarise,
    to_csv,
    write_report,
)

SMALL, LARGE = "small/movable", "large/stationary"
GROUPS = (("semantic", "constrained"), ("random", "constrained"), ("semantic", "unconstrained"))


def make_records(seed: int = 3, episodes: int = 9) -> list[dict[str, Any]]:
    """Job-ordered records with the fields summarise reads, success and SPL varying per group."""
    rng = random.Random(seed)
    records = []
    for e in range(episodes):
        category = SMALL if e % 3 else LARGE
        for ranker, setting in (("semantic", "constrained"), ("random", "constrained")):
            records.append(_one(rng, f"S{e}/T{e}", ranker, setting, category))
    for e in range(episodes):
        records.append(_one(rng, f"S{e}/T{e}", "semantic", "unconstrained", SMALL if e % 3 else LARGE))
    return records


def _one(rng: random.Random, episode: str, ranker: str, setting: str, category: str) -> dict[str, Any]:
    success = rng.random() < (0.7 if ranker == "semantic" else 0.3)
    return {
        "job": f"{episode}|{setting}|{ranker}", "episode_id": episode, "ranker": ranker, "setting": setting,
        "success": success, "spl": round(rng.uniform(0.2, 1.0), 6) if success else 0.0,
        "num_steps": rng.randint(1, 5), "path_length": round(rng.uniform(0.5, 8.0), 6), "category": category,
        "fallbacks": rng.randint(0, 2),
    }


def write_jsonl(path: Path, records: list[dict[str, Any]]) -> Path:
    path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    return path


def test_sr_and_spl_equal_a_direct_computation(tmp_path: Path) -> None:
    records = make_records()
    path = write_jsonl(tmp_path / "results.jsonl", records)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    rows = summarise(lines)
    assert [(r["ranker"], r["setting"]) for r in rows] == list(GROUPS)  # first-seen order
    for row in rows:
        group = [r for r in lines if (r["ranker"], r["setting"]) == (row["ranker"], row["setting"])]
        assert row["episodes"] == len(group) == 9
        assert row["method"] == RANKER_LABELS[row["ranker"]]
        assert row["sr"] == pytest.approx(sum(r["success"] for r in group) / len(group))
        assert row["spl"] == pytest.approx(sum(r["spl"] for r in group) / len(group))
        assert row["mean_steps"] == pytest.approx(np.mean([r["num_steps"] for r in group]))
        assert row["mean_path_m"] == pytest.approx(np.mean([r["path_length"] for r in group]))
        assert row["fallbacks"] == sum(r["fallbacks"] for r in group)
        lo, hi = row["sr_ci"]
        assert lo <= row["sr"] <= hi
        lo, hi = row["spl_ci"]
        assert lo <= row["spl"] <= hi
        assert "seconds_per_episode" not in row  # no timings given
    assert 0 < rows[1]["sr"] < rows[0]["sr"] < 1  # the hand-made data differ between groups


def test_category_split_counts(tmp_path: Path) -> None:
    records = make_records()
    records.append({**records[0], "job": "odd|constrained|semantic", "category": ""})  # neither category
    for row in summarise(records):
        group = [r for r in records if (r["ranker"], r["setting"]) == (row["ranker"], row["setting"])]
        for category in (SMALL, LARGE):
            part = [r for r in group if r["category"] == category]
            assert row[f"{category} n"] == len(part)
            assert row[f"{category} sr"] == pytest.approx(np.mean([r["success"] for r in part]))
            assert row[f"{category} spl"] == pytest.approx(np.mean([r["spl"] for r in part]))
        uncategorised = sum(r["category"] not in (SMALL, LARGE) for r in group)
        assert row[f"{SMALL} n"] + row[f"{LARGE} n"] + uncategorised == row["episodes"]
    assert summarise(records)[0][f"{SMALL} n"] == 6 and summarise(records)[0][f"{LARGE} n"] == 3


def test_bootstrap_interval() -> None:
    rng = random.Random(11)
    for n in (1, 2, 5, 30, 180):
        for p in (0.1, 0.5, 0.9):
            values = [1.0 if rng.random() < p else 0.0 for _ in range(n)]
            mean = sum(values) / n
            lo, hi = bootstrap_interval(values)
            assert min(values) <= lo <= mean <= hi <= max(values), (n, p, lo, mean, hi)
            assert bootstrap_interval(values) == (lo, hi)  # seeded: the same every time
            assert bootstrap_interval(list(values), seed=0) == (lo, hi)
        spl = [rng.uniform(0, 1) for _ in range(n)]
        lo, hi = bootstrap_interval(spl)
        assert lo <= sum(spl) / n <= hi
    assert bootstrap_interval([]) == (0.0, 0.0)
    assert bootstrap_interval([0.25] * 7) == (0.25, 0.25)
    spread = [rng.uniform(0, 1) for _ in range(40)]
    assert bootstrap_interval(spread, seed=1) != bootstrap_interval(spread, seed=2)  # the seed is used
    many = [float(i % 2) for i in range(40)]
    wide, narrow = bootstrap_interval(many[:10]), bootstrap_interval(many * 10)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]


def test_timings_give_seconds_per_episode() -> None:
    records = make_records()
    timings = {r["job"]: {"job": r["job"], "seconds": 0.5 + i,
                          "timing": {"episode": {"seconds": 0.5 + i}, "rank": {"seconds": 0.25},
                                     "detect": {"seconds": 0.1}}}
               for i, r in enumerate(records)}
    rows = summarise(records, timings)
    for row in rows:
        group = [r["job"] for r in records if (r["ranker"], r["setting"]) == (row["ranker"], row["setting"])]
        assert row["seconds_per_episode"] == pytest.approx(np.mean([timings[j]["seconds"] for j in group]))
        assert row["stage_seconds"] == pytest.approx({"rank": 0.25, "detect": 0.1})
    assert "Time per episode" in markdown(rows, "r.jsonl")


def test_markdown_labels_the_paper_numbers_as_another_experiment() -> None:
    rows = summarise(make_records())
    text = markdown(rows, "results.jsonl")
    assert "`results.jsonl`" in text
    assert "different experiment" in text and "never as a reproduction" in text
    assert "| paper SR | paper SPL |" in text
    by_group = {(r["ranker"], r["setting"]): r for r in rows}
    table = [line for line in text.splitlines() if line.startswith("| HSG-ON-") or line.startswith("| Random")]
    assert len(table) == 2 * len(rows)  # the SR/SPL table and the category table
    for (ranker, setting), row in by_group.items():
        line = next(line for line in table if line.startswith(f"| {row['method']} | {setting} | {row['episodes']} |"))
        paper = PAPER_TABLE3.get((ranker, setting))
        if paper:
            assert f"| {paper[0]:.4f} | {paper[1]:.4f} |" in line
        else:
            assert "| — | — |" in line
        assert f"{row['sr']:.4f} [{row['sr_ci'][0]:.3f}, {row['sr_ci'][1]:.3f}]" in line
        assert f"{row['spl']:.4f}" in line
    assert "0.4326" in text and "0.6854" in text  # semantic constrained / unconstrained paper SR
    assert "VLFM 0.3833" in text


def test_csv_has_one_row_per_group() -> None:
    rows = summarise(make_records())
    parsed = list(csv.DictReader(io.StringIO(to_csv(rows))))
    assert len(parsed) == len(rows) == len(GROUPS)
    assert tuple(parsed[0]) == CSV_FIELDS
    for line, row in zip(parsed, rows, strict=True):
        assert (line["ranker"], line["setting"], int(line["episodes"])) == (row["ranker"], row["setting"], row["episodes"])
        assert float(line["sr"]) == pytest.approx(row["sr"]) and float(line["spl"]) == pytest.approx(row["spl"])
        assert float(line["sr_lo"]) == pytest.approx(row["sr_ci"][0])
        assert float(line["spl_hi"]) == pytest.approx(row["spl_ci"][1])
        paper = PAPER_TABLE3.get((row["ranker"], row["setting"]))
        assert line["paper_sr"] == (str(paper[0]) if paper else "")


def test_bar_chart_is_an_image_with_bars(tmp_path: Path) -> None:
    rows = summarise(make_records())
    image = bar_chart(rows)
    path = tmp_path / "chart.png"
    image.save(path)
    with Image.open(path) as loaded:
        loaded.load()
        pixels = np.asarray(loaded.convert("RGB"))
    assert pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 3
    assert (pixels == (255, 255, 255)).all(axis=2).mean() < 0.99
    blue = (pixels == (60, 110, 200)).all(axis=2).sum()
    orange = (pixels == (235, 140, 40)).all(axis=2).sum()
    assert blue > 100 and orange > 100  # SR and SPL bars


def test_write_report_files(tmp_path: Path) -> None:
    records = make_records()
    results = write_jsonl(tmp_path / "results.jsonl", records)
    timing_path(results).write_text(
        "".join(json.dumps({"job": r["job"], "seconds": 1.5, "timing": {"rank": {"seconds": 0.5}}}) + "\n"
                for r in records) + '{"job": "torn')
    paths = write_report(results, tmp_path / "report")
    assert set(paths) == {"markdown", "csv", "json", "chart"}
    assert all(p.parent == tmp_path / "report" and p.exists() for p in paths.values())
    rows = json.loads(paths["json"].read_text())
    assert [(r["ranker"], r["setting"]) for r in rows] == list(GROUPS)
    assert all(r["seconds_per_episode"] == pytest.approx(1.5) for r in rows)
    assert len(list(csv.DictReader(io.StringIO(paths["csv"].read_text())))) == len(GROUPS)
    assert "different experiment" in paths["markdown"].read_text()
    with Image.open(paths["chart"]) as image:
        assert image.format == "PNG" and image.getextrema() != ((255, 255), (255, 255), (255, 255))
    again = tmp_path / "again"
    write_report(results, again)
    for key in ("markdown", "csv", "json", "chart"):
        assert (again / paths[key].name).read_bytes() == paths[key].read_bytes(), key  # reproducible


@pytest.mark.parametrize(("tail", "words"), [("not json at all\n", "not valid JSON"), ('{"job": "x", "su', "truncated")])
def test_write_report_on_a_damaged_file_names_the_line(tmp_path: Path, tail: str, words: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    records = make_records()[:2]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    with pytest.raises(ResultsFileError) as info:
        write_report(results, tmp_path / "out")
    assert str(results) in str(info.value) and "line 3 " in str(info.value) and words in str(info.value)
    assert not (tmp_path / "out" / "report.md").exists()
    assert main(["benchmark", "report", str(results), "--out", str(tmp_path / "out")]) == EXIT_BAD_INPUT
    assert "line 3 " in capsys.readouterr().err


def test_write_report_on_an_empty_results_file(tmp_path: Path) -> None:
    results = tmp_path / "results.jsonl"
    results.write_text("")
    try:
        write_report(results, tmp_path / "out")
    except ResultsFileError as exc:
        assert str(results) in str(exc)


def test_cli_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = write_jsonl(tmp_path / "results.jsonl", make_records())
    out = tmp_path / "report"
    assert main(["benchmark", "report", str(results), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "# HSG-ON benchmark report" in printed and "report.png" in printed
    assert {p.name for p in out.iterdir()} == {"report.md", "report.csv", "report.json", "report.png"}
    assert main(["benchmark", "report", str(results), "--out", str(out), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert Path(listed["chart"]) == out / "report.png"
    assert main(["benchmark", "report", str(tmp_path / "missing.jsonl"), "--out", str(out)]) == EXIT_BAD_INPUT
