"""The Table-3-shaped report, on hand-made results files: SR/SPL computed directly, bootstrap intervals, the
category split, the paper's numbers labelled, the bounds and headroom, paired comparisons, SR@k / SPL@k against
a hand count, the sentences, episode sets, CSV, PNGs, errors and the CLI."""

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

from hsgon_local.bench.benchmark import ResultsFileError, timing_path
from hsgon_local.bench.report import (
    CSV_FIELDS,
    PAPER_TABLE3,
    RANKER_LABELS,
    bar_chart,
    by_step_chart,
    curve_colours,
    findings,
    markdown,
    parse_primary,
    summarise,
    to_csv,
    write_report,
)
from hsgon_local.cli import EXIT_BAD_INPUT, main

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
    num_steps = rng.randint(1, 5)
    walked = [round(rng.uniform(0.2, 1.6), 6) for _ in range(num_steps)]
    shortest = round(rng.uniform(0.2, 1.0), 6)
    path = round(sum(walked), 6)
    steps = [{"step": i + 1, "walked": w, "success": success and i == num_steps - 1} for i, w in enumerate(walked)]
    return {
        "job": f"{episode}|{setting}|{ranker}", "episode_id": episode, "ranker": ranker, "setting": setting,
        "success": success, "spl": round(shortest / max(path, shortest), 6) if success else 0.0,
        "shortest_path": shortest, "steps": steps,
        "num_steps": num_steps, "path_length": path, "category": category,
        "fallbacks": rng.randint(0, 2),
    }


HEADER = json.dumps({"format": "hsgon_results/v2", "header": {}}) + "\n"  # a report reads files with their header


def write_jsonl(path: Path, records: list[dict[str, Any]]) -> Path:
    path.write_text(HEADER + "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    return path


def test_sr_and_spl_equal_a_direct_computation(tmp_path: Path) -> None:
    records = make_records()
    path = write_jsonl(tmp_path / "results.jsonl", records)
    lines = [json.loads(line) for line in path.read_text().splitlines()[1:]]  # after the header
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
    records.append({**records[0], "job": "odd|constrained|semantic", "episode_id": "odd", "category": ""})  # neither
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
    table = section(text, "## SR and SPL")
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


def section(text: str, heading: str) -> list[str]:
    """The table lines of one markdown section."""
    lines = text.split(heading, 1)[1].split("\n## ", 1)[0].splitlines()
    return [line for line in lines if line.startswith("| ") and not line.startswith("| **")]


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
    assert set(paths) == {"markdown", "csv", "json", "chart", "by_step"}
    assert all(p.parent == tmp_path / "report" and p.exists() for p in paths.values())
    rows = json.loads(paths["json"].read_text())["rows"]
    assert [(r["ranker"], r["setting"]) for r in rows] == list(GROUPS)
    assert all(r["seconds_per_episode"] == pytest.approx(1.5) for r in rows)
    assert len(list(csv.DictReader(io.StringIO(paths["csv"].read_text())))) == len(GROUPS)
    assert "different experiment" in paths["markdown"].read_text()
    with Image.open(paths["chart"]) as image:
        assert image.format == "PNG" and image.getextrema() != ((255, 255), (255, 255), (255, 255))
    again = tmp_path / "again"
    write_report(results, again)
    for key in ("markdown", "csv", "json", "chart", "by_step"):
        assert (again / paths[key].name).read_bytes() == paths[key].read_bytes(), key  # reproducible


@pytest.mark.parametrize(("tail", "words"), [("not json at all\n", "not valid JSON"), ('{"job": "x", "su', "truncated")])
def test_write_report_on_a_damaged_file_names_the_line(tmp_path: Path, tail: str, words: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    records = make_records()[:2]
    results = tmp_path / "results.jsonl"
    results.write_text(HEADER + "".join(json.dumps(r) + "\n" for r in records) + tail)
    with pytest.raises(ResultsFileError) as info:
        write_report(results, tmp_path / "out")
    assert str(results) in str(info.value) and "line 4 " in str(info.value) and words in str(info.value)
    assert not (tmp_path / "out" / "report.md").exists()
    assert main(["benchmark", "report", str(results), "--out", str(tmp_path / "out")]) == EXIT_BAD_INPUT
    assert "line 4 " in capsys.readouterr().err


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
    assert {p.name for p in out.iterdir()} == {"report.md", "report.csv", "report.json", "report.png",
                                               "report_by_step.png"}
    assert main(["benchmark", "report", str(results), "--out", str(out), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert Path(listed["chart"]) == out / "report.png"
    assert main(["benchmark", "report", str(tmp_path / "missing.jsonl"), "--out", str(out)]) == EXIT_BAD_INPUT


# ---------------------------------------------------------------- bounds, paired comparisons, success by step


def stepped(episode: str, ranker: str, setting: str, found_at: int | None, budget: int = 5,
            label: str | None = None, **extra: Any) -> dict[str, Any]:
    """A record that walks 1 m per movement and succeeds after movement ``found_at`` (None: never)."""
    count = found_at or budget
    steps = [{"step": i + 1, "walked": 1.0, "success": found_at == i + 1} for i in range(count)]
    record = {"job": f"{episode}|{setting}|{ranker}", "episode_id": episode, "ranker": ranker, "setting": setting,
              "label": label or ranker, "success": found_at is not None, "shortest_path": 1.0, "steps": steps,
              "spl": 1.0 / count if found_at else 0.0, "num_steps": count, "path_length": float(count),
              "category": SMALL, "fallbacks": 0, "max_steps": budget}
    return {**record, **extra}


def bounded_records(setting: str = "constrained") -> list[dict[str, Any]]:
    """Oracle finds all 20 at step 1; semantic 12 at step 1 and 4 at step 3; random 2 at step 1, 10 at step 4."""
    records = []
    for e in range(20):
        episode = f"S{e}/T"
        records.append(stepped(episode, "oracle", setting, 1))
        records.append(stepped(episode, "semantic", setting, 1 if e < 12 else (3 if e < 16 else None)))
        records.append(stepped(episode, "random", setting, 1 if e < 2 else (4 if e < 12 else None)))
    return records


def test_sr_at_k_from_a_built_results_file_equals_a_hand_count(tmp_path: Path) -> None:
    results = write_jsonl(tmp_path / "results.jsonl", bounded_records())
    rows = {r["ranker"]: r for r in json.loads(write_report(results, tmp_path / "rep")["json"].read_text())["rows"]}
    assert rows["oracle"]["sr_at_k"] == pytest.approx([1.0] * 5)
    assert rows["semantic"]["sr_at_k"] == pytest.approx([12 / 20, 12 / 20, 16 / 20, 16 / 20, 16 / 20])
    assert rows["random"]["sr_at_k"] == pytest.approx([2 / 20, 2 / 20, 2 / 20, 12 / 20, 12 / 20])
    # SPL@k: 1 m per movement, 1 m shortest: 1/step of the success
    assert rows["semantic"]["spl_at_k"] == pytest.approx([12 / 20, 12 / 20, (12 + 4 / 3) / 20, (12 + 4 / 3) / 20,
                                                          (12 + 4 / 3) / 20])
    assert rows["random"]["spl_at_k"][-1] == pytest.approx((2 + 10 / 4) / 20) == rows["random"]["spl"]
    text = (tmp_path / "rep" / "report.md").read_text()
    sr_table = section(text, "## Success by step")
    assert "| HSG-ON-semantic | 0.6000 | 0.6000 | 0.8000 | 0.8000 | 0.8000 |" in sr_table
    assert "| Random workspace (chance reference) | 0.1000 | 0.1000 | 0.1000 | 0.6000 | 0.6000 |" in sr_table


def test_headroom_and_paired_comparisons_are_the_paired_statistics() -> None:
    from hsgon_local.bench.stats import compare

    records = bounded_records()
    rows = {r["ranker"]: r for r in summarise(records)}
    group = {name: [r for r in records if r["ranker"] == name] for name in ("oracle", "semantic", "random")}
    expected = compare(group["oracle"], group["random"]).to_dict()
    full = rows["oracle"]["comparisons"]["random"]["full"]
    assert {k: v for k, v in full.items() if k not in ("holm_p", "family")} == expected
    assert expected["delta_sr"] == pytest.approx(1.0 - 12 / 20)
    at_1 = rows["semantic"]["comparisons"]["random"]["at_1"]
    assert {k: v for k, v in at_1.items() if k not in ("holm_p", "family")} == compare(
        group["semantic"], group["random"], k=1).to_dict()
    assert at_1["delta_sr"] == pytest.approx(0.5) and (at_1["only_a"], at_1["only_b"]) == (10, 0)
    assert at_1["mcnemar_p"] == pytest.approx(2 / 2**10)
    assert set(rows["semantic"]["comparisons"]) == {"random"}  # not with itself
    assert set(rows["oracle"]["comparisons"]) == {"random", "semantic"}
    assert rows["random"]["comparisons"] == {}  # the reference: its pairs are already the others' rows
    text = markdown(list(rows.values()), "r.jsonl")
    headroom = section(text, "## References and headroom")
    line = next(line for line in headroom if line.startswith("| episodes | constrained | 20 |"))
    assert f"| {expected['delta_sr']:+.3f} [{expected['sr_ci'][0]:+.3f}, {expected['sr_ci'][1]:+.3f}] |" in line
    paired = section(text, "## Exploratory paired comparisons")
    assert any(line.startswith("| HSG-ON-semantic | constrained | Random workspace (chance reference) | 20 | ")
               and f"{at_1['delta_sr']:+.3f} [{at_1['sr_ci'][0]:+.3f}, {at_1['sr_ci'][1]:+.3f}]" in line
               for line in paired)


def test_references_are_labelled_in_every_table() -> None:
    text = markdown(summarise(bounded_records() + bounded_records("unconstrained")), "r.jsonl")
    for heading in ("## SR and SPL", "## Exploratory paired comparisons", "## Success by step", "## Small/movable"):
        lines = section(text, heading)
        named = [line for line in lines if "Oracle" in line or "Random" in line]
        assert named, heading
        for line in named:
            assert ("Oracle workspace (oracle reference)" in line) or ("Random workspace (chance reference)" in line), line
    assert RANKER_LABELS["oracle"].endswith("(oracle reference)") and RANKER_LABELS["random"].endswith("(chance reference)")
    assert "bound" not in text.lower()


def test_findings_are_exploratory_and_never_say_beats() -> None:
    sentences = findings(summarise(bounded_records()))
    headroom = next(s for s in sentences if "headroom" in s)
    assert "+0.400 SR" in headroom and "+0.900 at first-choice success SR@1" in headroom
    semantic = next(s for s in sentences if s.startswith("HSG-ON-semantic:"))
    assert "Exploratory, HSG-ON-semantic − Random workspace (chance reference): SR +0.200" in semantic
    assert "SR@1 +0.500 [" in semantic and "beats" not in " ".join(sentences)
    assert "lies inside random's 95 % interval [0.400, 0.800]" in semantic  # unpaired overlap, yet paired apart
    assert "closes" not in " ".join(sentences)  # the headroom share had no interval: it went (issue 25)
    same = [r for r in bounded_records() if r["ranker"] == "random"]
    nearest = [{**r, "ranker": "nearest", "label": "nearest", "job": r["job"] + "n"} for r in same]
    words = " ".join(findings(summarise(same + nearest)))
    assert "beats" not in words and "inside random's 95 % interval" in words
    assert "no headroom is measured" in words


def test_a_local_llm_row_is_named_after_its_model_never_the_papers_gpt4o_row() -> None:
    local = [stepped(f"S{e}/T", "llm", "constrained", 1, label="llm (smollm2-135m-instruct-q4_1)") for e in range(3)]
    cloud = [stepped(f"S{e}/T", "llm", "constrained", 2, label="llm (gpt-4o)", config_digest="other")
             for e in range(3)]
    rows = summarise(local + cloud)
    assert [r["method"] for r in rows] == ["HSG-ON-LLM (smollm2-135m-instruct-q4_1)", "HSG-ON-LLM (gpt-4o)"]
    assert rows[0]["paper_sr"] is None and rows[0]["paper_spl"] is None
    assert (rows[1]["paper_sr"], rows[1]["paper_spl"]) == PAPER_TABLE3[("llm", "constrained")]
    text = markdown(rows, "r.jsonl")
    line = next(line for line in section(text, "## SR and SPL") if "smollm2" in line)
    assert "| — | — |" in line and "0.4859" not in line
    paper = section(text, "## The paper's Table 3")
    assert "| HSG-ON-LLM (GPT-4o, paper) | constrained | 0.4859 | 0.4720 |" in paper


def test_episode_sets_are_kept_apart_with_their_own_headroom(tmp_path: Path) -> None:
    from hsgon_local.bench.benchmark import RESULTS_FORMAT

    files = []
    for name, scenes in (("rooms.jsonl", "<built-in>"), ("houses.jsonl", "houses.json.gz")):
        header = {"format": RESULTS_FORMAT, "header": {"config": {"environment": {"scenes": scenes},
                                                                  "protocol": {"max_steps": 7}},
                                                       "scenes": {"files": [{"file": "rooms.json.gz"}]}}}
        records = [{**{k: v for k, v in r.items() if k != "max_steps"}, "job": f"{scenes}|{r['job']}",
                    "config_digest": scenes} for r in bounded_records()]
        files.append(tmp_path / name)
        files[-1].write_text(json.dumps(header) + "\n" + "".join(json.dumps(r) + "\n" for r in records))
    rows = json.loads(write_report(files, tmp_path / "rep")["json"].read_text())["rows"]
    assert {r["set"] for r in rows} == {"built-in scenes (rooms.json.gz)", "houses.json.gz"}  # built-in: its files
    assert all(r["budget"] == 7 and len(r["sr_at_k"]) == 7 for r in rows)  # the header's budget, not the steps run
    assert all(r["method"].startswith(("HSG-ON", "Oracle", "Random")) and "[config" not in r["method"] for r in rows)
    text = (tmp_path / "rep" / "report.md").read_text()
    headroom = section(text, "## References and headroom")
    assert sum(line.startswith("| built-in scenes (rooms.json.gz) | constrained | 20 |") for line in headroom) == 1
    assert sum(line.startswith("| houses.json.gz | constrained | 20 |") for line in headroom) == 1


def test_by_step_chart_draws_a_curve_per_method(tmp_path: Path) -> None:
    rows = summarise(bounded_records() + bounded_records("unconstrained"))
    colours = curve_colours(rows)
    assert colours["Oracle workspace (oracle reference)"] == (0, 0, 0)
    assert colours["Random workspace (chance reference)"] == (150, 150, 150)
    pixels = np.asarray(by_step_chart(rows).convert("RGB"))
    for method, colour in colours.items():
        assert (pixels == colour).all(axis=2).sum() > 200, method  # legend plus four curves


def test_an_episode_twice_in_one_configuration_is_refused_by_name() -> None:
    records = bounded_records()
    records.append({**records[1], "job": "again"})  # semantic's first episode, a second time
    with pytest.raises(ResultsFileError, match="S0/T"):
        summarise(records)


# ---------------------------------------------------------------- references and the primary comparison (issue 25)


def random_beats_oracle(setting: str = "unconstrained") -> list[dict[str, Any]]:
    """Random finds 8 of 10 at step 1, the oracle 5 at step 1 and none after; semantic 6 at step 2."""
    records = []
    for e in range(10):
        episode = f"R{e}/T"
        records.append(stepped(episode, "oracle", setting, 1 if e < 5 else None))
        records.append(stepped(episode, "random", setting, 1 if e < 8 else None))
        records.append(stepped(episode, "semantic", setting, 2 if e < 6 else None))
    return records


def test_random_beating_the_oracle_is_reported_without_calling_either_a_bound(tmp_path: Path) -> None:
    results = write_jsonl(tmp_path / "results.jsonl", random_beats_oracle())
    paths = write_report(results, tmp_path / "rep")
    text = paths["markdown"].read_text()
    for path in paths.values():
        if path.suffix != ".png":
            assert "bound" not in path.read_text().lower(), path.name
    assert "Oracle workspace (oracle reference)" in text and "Random workspace (chance reference)" in text
    assert "not an optimum" in text
    headroom = section(text, "## References and headroom")
    assert any(line.startswith("| episodes | unconstrained | 10 | 0.5000 | 0.8000 | -0.300 [") for line in headroom)
    assert any("Random scored above the oracle reference" in line for line in findings(summarise(random_beats_oracle())))
    rows = json.loads(paths["json"].read_text())["rows"]
    assert {r["ranker"]: r["reference"] for r in rows} == {"oracle": "oracle reference", "random": "chance reference",
                                                          "semantic": None}
    assert {r["ranker"]: r["reference"] for r in csv.DictReader(io.StringIO(paths["csv"].read_text()))} == {
        "oracle": "oracle reference", "random": "chance reference", "semantic": ""}


def test_without_primary_the_default_is_stated_in_the_header_and_recorded(tmp_path: Path) -> None:
    results = write_jsonl(tmp_path / "results.jsonl", bounded_records() + bounded_records("unconstrained"))
    paths = write_report(results, tmp_path / "rep")
    text = paths["markdown"].read_text()
    header = text.split("## ")[0]
    assert "**Primary comparison**: HSG-ON-semantic − Random workspace (chance reference) at SR, unconstrained" in header
    assert "the default, `semantic:random:SR:unconstrained`" in header
    assert text.index("## Primary comparison") < text.index("## References and headroom")  # stated first
    primary = json.loads(paths["json"].read_text())["primary"]
    assert primary["spec"] == "semantic:random:SR:unconstrained" and primary["declared"] is False
    # only constrained rows: the default falls back to constrained; no semantic/random pair: none, said so
    constrained = write_report(write_jsonl(tmp_path / "c.jsonl", bounded_records()), tmp_path / "c")
    assert json.loads(constrained["json"].read_text())["primary"]["spec"] == "semantic:random:SR:constrained"
    lonely = [r for r in bounded_records() if r["ranker"] != "random"]
    none = write_report(write_jsonl(tmp_path / "n.jsonl", lonely), tmp_path / "n")
    assert "**Primary comparison: none.**" in none["markdown"].read_text()
    assert json.loads(none["json"].read_text())["primary"] is None


def test_the_primary_metric_equals_a_hand_count_and_says_beats_only_when_its_interval_excludes_zero(
        tmp_path: Path) -> None:
    results = write_jsonl(tmp_path / "results.jsonl", bounded_records())

    def primary(spec: str) -> tuple[dict[str, Any], str]:
        paths = write_report(results, tmp_path / spec.replace(":", "_").replace("@", "at"), spec)
        return json.loads(paths["json"].read_text())["primary"], paths["markdown"].read_text()

    # SR@1: semantic finds 12 of 20 at step 1, random 2 (both of them among semantic's 12): 10 discordant, all A's
    at_1, text = primary("semantic:random:SR@1:constrained")
    assert (at_1["a_value"], at_1["b_value"], at_1["episodes"]) == (pytest.approx(0.6), pytest.approx(0.1), 20)
    assert at_1["delta"] == pytest.approx(0.5) and (at_1["only_a"], at_1["only_b"]) == (10, 0)
    assert at_1["mcnemar_p"] == pytest.approx(2 / 2**10) and at_1["declared"] is True
    assert "declared with `--primary semantic:random:SR@1:constrained`" in text
    assert "HSG-ON-semantic beats Random workspace (chance reference) on SR@1, constrained (+0.500" in text
    # SR@2 random vs the oracle by full label: 2 vs 20 at step 2; SPL: semantic 1/step of success, random 1/4
    sr2, _ = primary("Random workspace (chance reference):oracle:SR@2:constrained")
    assert (sr2["a_value"], sr2["b_value"], sr2["only_b"]) == (pytest.approx(0.1), pytest.approx(1.0), 18)
    spl, text = primary("semantic:random:SPL:constrained")
    assert spl["a_value"] == pytest.approx((12 + 4 / 3) / 20) and spl["b_value"] == pytest.approx((2 + 10 / 4) / 20)
    assert spl["mcnemar_p"] is None and "SPL: no McNemar test" in text
    # a primary whose interval includes 0: no "beats" anywhere in the report
    never = [r for r in bounded_records() if r["ranker"] == "random"]
    twin = [{**r, "ranker": "nearest", "label": "nearest", "job": r["job"] + "n"} for r in never]
    tie = write_jsonl(tmp_path / "tie.jsonl", never + twin)
    paths = write_report(tie, tmp_path / "tie", "nearest:random:SR:constrained")
    text = paths["markdown"].read_text()
    assert "beats" not in text and "do not show a difference between Nearest workspace and Random workspace" in text
    assert json.loads(paths["json"].read_text())["primary"]["excludes_zero"] is False


def test_the_exploratory_p_values_are_holm_adjusted_per_stated_family() -> None:
    from hsgon_local.bench.report import analyse
    from hsgon_local.bench.stats import holm

    analysis = analyse(bounded_records(), primary=parse_primary("semantic:random:SR@1:constrained"))
    rows = {r["ranker"]: r for r in analysis.rows}
    family = next(f for f in analysis.families if f["metric"] == "SR@1")
    assert family["size"] == 2 and "primary comparison excepted" in family["rule"]  # oracle-semantic, oracle-random
    raw = [rows["oracle"]["comparisons"][name]["at_1"]["mcnemar_p"] for name in ("semantic", "random")]
    assert [rows["oracle"]["comparisons"][name]["at_1"]["holm_p"] for name in ("semantic", "random")] == holm(raw)
    assert rows["semantic"]["comparisons"]["random"]["at_1"]["holm_p"] is None  # the primary: not exploratory
    assert next(f for f in analysis.families if f["metric"] == "SR")["size"] == 3
    text = markdown(analysis.rows, "r.jsonl", analysis.primary, analysis.families)
    assert ("Holm families: episodes | constrained | SR (3 comparisons); "
            "episodes | constrained | SR@1 (2 comparisons)") in text


@pytest.mark.parametrize("spec, words", [
    ("semantic:random:SR", "--primary wants A:B:METRIC:SETTING"),
    ("semantic:random:SR:constrained:x", "--primary wants A:B:METRIC:SETTING"),
    (":random:SR:constrained", "--primary: A is empty"),
    ("semantic:random:HIT@1:constrained", "--primary: METRIC must be SR, SPL or SR@K"),
    ("semantic:random:SR@0:constrained", "--primary: METRIC must be SR, SPL or SR@K"),
    ("semantic:random:SR@x:constrained", "--primary: METRIC must be SR, SPL or SR@K"),
    ("semantic:random:SR:indoors", "--primary: SETTING must be constrained or unconstrained"),
    ("semantic:semantic:SR:constrained", "--primary: A and B are both 'semantic'"),
    ("llm:random:SR:constrained", "--primary: A 'llm' names no row of the constrained setting"),
    ("semantic:HSG-ON-LLM:SR:constrained", "--primary: B 'HSG-ON-LLM' names no row"),
    ("semantic:random:SR:unconstrained", "--primary: SETTING 'unconstrained' has no rows in the results"),
    ("semantic:random:SR@6:constrained", "--primary: METRIC SR@6 counts more movements than the budget (5)"),
    ("semantic:random:SR:constrained", "--primary: A 'semantic' is ambiguous: it names 2 rows"),
])
def test_a_bad_primary_is_refused_naming_the_part_before_anything_is_written(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], spec: str, words: str) -> None:
    records = bounded_records()
    other = [{**r, "job": r["job"] + "|b", "config_digest": "other"} for r in records if r["ranker"] == "semantic"]
    results = write_jsonl(tmp_path / "results.jsonl", [{**r, "config_digest": "one"} for r in records] + (
        other if "ambiguous" in words else []))
    out = tmp_path / "rep"
    assert main(["benchmark", "report", str(results), "--out", str(out), "--primary", spec]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (out / "report.md").exists()


def rule_files(tmp_path: Path) -> list[Path]:
    """The same 20 episodes under the path rule (bounded_records) and under the radius rule, where semantic finds 4
    more at step 2 (episodes 16-19) and random is as before; each file's header says its rule (absent: path)."""
    from hsgon_local.bench.benchmark import RESULTS_FORMAT

    files = []
    for rule in ("path", "radius"):
        protocol = {"max_steps": 5, **({"constrained_rule": "radius"} if rule == "radius" else {})}
        header = {"format": RESULTS_FORMAT, "header": {"config": {"protocol": protocol}}}
        records = []
        for r in bounded_records():
            if r["ranker"] == "oracle":
                continue
            if rule == "radius" and r["ranker"] == "semantic" and not r["success"]:
                r = stepped(r["episode_id"], "semantic", "constrained", 2)
            records.append({**r, "job": f"{r['job']}|{rule}", "config_digest": f"{r['ranker']}-{rule}"})
        files.append(tmp_path / f"{rule}.jsonl")
        files[-1].write_text(json.dumps(header) + "\n" + "".join(json.dumps(r) + "\n" for r in records))
    return files


def test_two_constrained_rules_are_labelled_by_rule_and_paired_with_each_other(tmp_path: Path) -> None:
    spec = "HSG-ON-semantic [radius rule]:HSG-ON-semantic [path rule]:SR:constrained"
    paths = write_report(rule_files(tmp_path), tmp_path / "rep", spec)
    report = json.loads(paths["json"].read_text())
    rows = {r["method"]: r for r in report["rows"]}
    assert set(rows) == {f"{m} [{rule} rule]" for m in ("HSG-ON-semantic", "Random workspace (chance reference)")
                         for rule in ("path", "radius")}
    radius = rows["HSG-ON-semantic [radius rule]"]
    assert radius["comparisons"]["random"]["method"] == "Random workspace (chance reference) [radius rule]"
    assert set(radius["comparisons"]) == {"random", "HSG-ON-semantic [path rule]"}
    assert set(rows["Random workspace (chance reference) [radius rule]"]["comparisons"]) == {
        "Random workspace (chance reference) [path rule]"}
    primary = report["primary"]  # semantic: 20 of 20 under radius, 16 of 20 under path; 4 discordant, all radius's
    assert (primary["a_value"], primary["b_value"]) == (pytest.approx(1.0), pytest.approx(0.8))
    assert (primary["only_a"], primary["only_b"], primary["mcnemar_p"]) == (4, 0, pytest.approx(0.125))
    twin = radius["comparisons"]["HSG-ON-semantic [path rule]"]["full"]
    assert twin["holm_p"] is None  # the primary's own cell
    assert "| HSG-ON-semantic [radius rule] | constrained | HSG-ON-semantic [path rule] | 20 |" in paths[
        "markdown"].read_text()
