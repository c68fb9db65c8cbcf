"""The benchmark runner: job plan, one JSON line per job, workers=1 == workers=2 byte for byte,
resume after a real SIGKILL and after a simulated one, and the refusals (corrupt or torn file,
existing output without --resume, a different job list)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hsgon_local.bench.benchmark import (
    ResultsFileError,
    pending_jobs,
    plan_jobs,
    read_results,
    read_results_file,
    run_benchmark,
    timing_path,
)
from hsgon_local.cli import EXIT_BAD_INPUT, main
from hsgon_local.config.run_config import profile
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import EpisodeSpec
from hsgon_local.types.errors import UserError
from hsgon_local.world.scenes import SCENES_ENV_VAR

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "benchmarks" / "episodes_ithor_v1.json"
RANKERS = ("semantic", "random")
SETTINGS = ("constrained", "unconstrained")
TINY_EPISODES = ("FloorPlan1/CoffeeMachine", "FloorPlan1/Lettuce", "FloorPlan301/")  # the last: first of the scene


# ---------------------------------------------------------------- no real data needed


def _spec(episode_id: str) -> EpisodeSpec:
    scene, target = episode_id.split("/")
    return EpisodeSpec(scene=scene, target=target, episode_id=episode_id)


BASE = profile("local")


def test_plan_jobs_is_episode_major_and_keys_carry_the_config_digest() -> None:
    episodes = [_spec("A/Egg"), _spec("B/Bread")]
    plan = plan_jobs(episodes, BASE, ["semantic", "random"], ["constrained", "unconstrained"])
    stems = [j.key.rsplit("|", 1)[0] for j in plan.jobs]
    assert stems == [
        "A/Egg|constrained|semantic", "A/Egg|constrained|random", "A/Egg|unconstrained|semantic",
        "A/Egg|unconstrained|random", "B/Bread|constrained|semantic", "B/Bread|constrained|random",
        "B/Bread|unconstrained|semantic", "B/Bread|unconstrained|random",
    ]
    digests = {(j.setting, j.ranker): j.digest for j in plan.jobs}
    assert len(set(digests.values())) == 4  # one configuration per (setting, ranker)
    assert all(j.key.endswith("|" + j.digest) for j in plan.jobs)
    # what all jobs share sits in the header; each job keeps only what is its own
    assert plan.header["config"]["backend"] == "local" and "ranker" not in plan.header["config"]
    assert plan.jobs[0].own["config"]["ranker"]["type"] == "semantic"
    assert plan.jobs[0].own["config"]["protocol"]["setting"] == "constrained"


@pytest.mark.parametrize(("rankers", "settings", "words"), [
    (["semantic"], ["constrained", "far"], "unknown far"),
    (["semantic", "semantic"], ["constrained"], "more than once"),
    ([""], ["constrained"], "without empty items"),
    (["semantic", ""], ["constrained"], "without empty items"),
    (["semantic"], [""], "--settings"),
    (["psychic"], ["constrained"], "unknown psychic"),
    (["likelihood"], ["constrained"], None),
])
def test_plan_jobs_refuses_bad_lists(rankers: list[str], settings: list[str], words: str | None) -> None:
    episodes = [_spec("A/Egg")]
    if words is None:  # served locally, but not by the openai backend: named
        with pytest.raises(UserError, match="not served by the openai backend"):
            plan_jobs(episodes, profile("openai"), rankers, settings)
        return
    with pytest.raises(UserError, match=words):
        plan_jobs(episodes, BASE, rankers, settings)


def test_plan_jobs_refuses_no_episodes() -> None:
    with pytest.raises(UserError, match="no episodes"):
        plan_jobs([], BASE, ["semantic"], ["constrained"])


def test_timing_path() -> None:
    assert timing_path(Path("/x/results.jsonl")) == Path("/x/results.timing.jsonl")
    assert timing_path(Path("out.txt")) == Path("out.txt.timing.jsonl")


def _record(job: str, **extra: Any) -> str:
    return json.dumps({"job": job, "success": True, **extra}, sort_keys=True) + "\n"


@pytest.mark.parametrize(("body", "line", "words"), [
    (_record("a") + "garbage\n" + _record("c"), 2, "not valid JSON"),
    (_record("a") + _record("b") + '{"job": "c", "succ', 3, "truncated"),
    (_record("a") + _record("b")[:-1], 2, "truncated"),
    ("\n", 1, "not valid JSON"),
    (_record("a") + "[1, 2]\n", 2, "not a result record"),
    (_record("a") + '{"job": "b"}\n', 2, "not a result record"),
    (_record("a") + '{"success": false}\n', 2, "not a result record"),
])
def test_read_results_names_the_bad_line(tmp_path: Path, body: str, line: int, words: str) -> None:
    path = tmp_path / "results.jsonl"
    path.write_text(body)
    with pytest.raises(ResultsFileError) as info:
        read_results(path)
    message = str(info.value)
    assert str(path) in message and f"line {line} " in message and words in message


def test_read_results_good_file(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    path.write_text(_record("a", spl=0.5) + _record("b"))
    assert read_results(path) == [{"job": "a", "success": True, "spl": 0.5}, {"job": "b", "success": True}]
    path.write_text(json.dumps({"format": "hsgon_results/v2", "header": {"x": 1}}) + "\n" + _record("a"))
    header, records = read_results_file(path)
    assert header == {"format": "hsgon_results/v2", "header": {"x": 1}} and records == [{"job": "a", "success": True}]
    path.write_text("")
    assert read_results(path) == []


def test_read_results_refuses_a_repeated_job(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    path.write_text(_record("a") + _record("b") + _record("a"))
    with pytest.raises(ResultsFileError, match="line 3 repeats job 'a' of line 1"):
        read_results(path)


def _header(plan: Any) -> str:
    from hsgon_local.bench.benchmark import header_line

    return header_line(plan)


def _own_record(job: Any) -> str:
    return json.dumps({"job": job.key, "success": True, "config": job.own}, sort_keys=True) + "\n"


def test_pending_jobs_without_running(tmp_path: Path) -> None:
    plan = plan_jobs([_spec("A/Egg"), _spec("B/Bread")], BASE, ["semantic", "random"], ["constrained"])
    jobs = plan.jobs
    out = tmp_path / "r.jsonl"
    assert pending_jobs(plan, out, resume=True) == jobs  # no file yet
    out.write_text("")
    assert pending_jobs(plan, out, resume=False) == jobs  # an empty file holds nothing to protect
    out.write_text(_header(plan) + "".join(_own_record(j) for j in jobs[:3]))
    timing_path(out).write_text(
        "".join(json.dumps({"job": j.key, "seconds": 1.0}) + "\n" for j in jobs[:2])
        + json.dumps({"job": "stale|x|y", "seconds": 1.0}) + "\n" + '{"job": "B/Br')
    assert pending_jobs(plan, out, resume=True) == jobs[3:]
    assert [json.loads(t)["job"] for t in timing_path(out).read_text().splitlines()] == [j.key for j in jobs[:2]]
    with pytest.raises(ResultsFileError, match="--resume"):
        pending_jobs(plan, out, resume=False)
    shorter = plan_jobs([_spec("A/Egg")], BASE, ["semantic", "random"], ["constrained"])
    with pytest.raises(ResultsFileError, match="more than"):
        pending_jobs(shorter, out, resume=True)
    other = plan_jobs([_spec("A/Egg"), _spec("B/Bread")], BASE, ["semantic", "nearest"], ["constrained"])
    with pytest.raises(ResultsFileError, match="config.ranker_choice was 'random', this run has 'nearest'"):
        pending_jobs(other, out, resume=True)


def test_pending_jobs_refuses_an_old_format_file(tmp_path: Path) -> None:
    plan = plan_jobs([_spec("A/Egg")], BASE, ["semantic"], ["constrained"])
    out = tmp_path / "old.jsonl"
    out.write_text(_record("A/Egg|constrained|semantic"))
    with pytest.raises(ResultsFileError, match="another results format"):
        pending_jobs(plan, out, resume=True)


# ---------------------------------------------------------------- real runs on a tiny episode file


@pytest.fixture(scope="module")
def tiny(ithor_path: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Three episodes from two real scenes, their 12 jobs and an uninterrupted one-worker run."""
    content = json.loads(COMMITTED.read_text())
    chosen = [next(e for e in content["episodes"] if e["episode_id"].startswith(prefix)) for prefix in TINY_EPISODES]
    assert len({e["scene"] for e in chosen}) == 2
    folder = tmp_path_factory.mktemp("tiny")
    episodes = folder / "episodes.json"
    episodes.write_text(json.dumps({**content, "episodes": chosen}))
    from dataclasses import replace

    base = replace(BASE, environment=replace(BASE.environment, scenes=str(ithor_path)))
    plan = plan_jobs(load_episodes(episodes), base, RANKERS, SETTINGS)
    jobs = plan.jobs
    out = folder / "baseline.jsonl"
    seen: list[tuple[int, int]] = []
    ran = run_benchmark(plan, out, workers=1, progress=lambda done, total, _s: seen.append((done, total)))
    assert ran == len(jobs)
    assert seen == [(k, len(jobs)) for k in range(1, len(jobs) + 1)]
    return {"episodes": episodes, "plan": plan, "jobs": jobs, "out": out, "bytes": out.read_bytes(),
            "ithor_path": ithor_path}


def test_one_json_line_per_job_and_a_timing_sidecar(tiny: dict[str, Any]) -> None:
    jobs = tiny["jobs"]
    assert len(jobs) == 3 * len(RANKERS) * len(SETTINGS)
    lines = tiny["bytes"].decode().splitlines(keepends=True)
    assert len(lines) == 1 + len(jobs) and all(line.endswith("\n") for line in lines)
    header = json.loads(lines[0])
    assert header["format"] == "hsgon_results/v2"
    assert header["header"]["scenes"]["files"][0]["file"] == tiny["ithor_path"].name
    assert len(header["header"]["scenes"]["files"][0]["sha256"]) == 64
    records = read_results(tiny["out"])
    for record, job in zip(records, jobs, strict=True):
        assert record["job"] == job.key
        assert (record["episode_id"], record["setting"], record["ranker"]) == (job.episode.episode_id, job.setting,
                                                                             job.ranker)
        assert record["category"] == job.episode.category
        assert isinstance(record["success"], bool) and 0.0 <= record["spl"] <= 1.0
        assert "seconds" not in record and "timing" not in record  # wall time stays out of the results
        assert record["config_digest"] == job.digest and record["config"] == job.own and record["label"] == job.ranker
    timing = [json.loads(line) for line in timing_path(tiny["out"]).read_text().splitlines()]
    assert [t["job"] for t in timing] == [j.key for j in jobs]
    assert all(isinstance(t["seconds"], float) and t["seconds"] >= 0.0 for t in timing)


def test_two_workers_give_the_same_bytes(tiny: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "two.jsonl"
    assert run_benchmark(tiny["plan"], out, workers=2) == len(tiny["jobs"])
    assert out.read_bytes() == tiny["bytes"]
    assert [json.loads(t)["job"] for t in timing_path(out).read_text().splitlines()] == [j.key for j in tiny["jobs"]]


def test_shared_work_changes_no_byte(tiny: dict[str, Any], tmp_path: Path) -> None:
    """Rendering, perceiving and merging every job afresh gives the bytes of the run that shares frames, local
    graphs and whole scans between the jobs of a scene (it merged fewer frames: the scans it restored)."""
    out = tmp_path / "unshared.jsonl"
    assert run_benchmark(tiny["plan"], out, workers=1, share_work=False) == len(tiny["jobs"])
    assert out.read_bytes() == tiny["bytes"]

    def graph_spans(path: Path) -> int:
        return sum(json.loads(line)["timing"]["graph"]["calls"] for line in timing_path(path).read_text().splitlines())

    assert graph_spans(tiny["out"]) < graph_spans(out)


def test_resume_after_a_simulated_kill(tiny: dict[str, Any], tmp_path: Path) -> None:
    jobs, n = tiny["jobs"], len(tiny["jobs"])
    k = random.Random(os.getpid()).randint(1, n - 1)
    lines = tiny["bytes"].decode().splitlines(keepends=True)
    out = tmp_path / "cut.jsonl"
    out.write_text("".join(lines[: k + 1]))  # the header and k results
    timing = timing_path(tiny["out"]).read_text().splitlines(keepends=True)
    timing_path(out).write_text("".join(timing[:k]) + timing[k][:10])  # killed half-way through a timing line
    assert run_benchmark(tiny["plan"], out, workers=1, resume=True) == n - k, f"k={k}"
    assert out.read_bytes() == tiny["bytes"], f"k={k}"
    assert [json.loads(t)["job"] for t in timing_path(out).read_text().splitlines()] == [j.key for j in jobs]


def _count_lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def _cli(tiny: dict[str, Any], out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "hsgon_local", "benchmark", "run", "--episodes", str(tiny["episodes"]),
            "--out", str(out), "--rankers", ",".join(RANKERS), "--settings", ",".join(SETTINGS),
            "--scenes", str(tiny["ithor_path"]), *extra]


def test_cli_resume_after_sigkill_reproduces_the_uninterrupted_file(tiny: dict[str, Any], tmp_path: Path) -> None:
    n = len(tiny["jobs"])
    k = random.Random(os.getpid() + 1).randint(1, n - 2)
    out = tmp_path / "killed.jsonl"
    env = {**os.environ, SCENES_ENV_VAR: str(tiny["ithor_path"])}
    process = subprocess.Popen(_cli(tiny, out), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while _count_lines(out) < k + 1 and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        process.send_signal(signal.SIGKILL)
    finally:
        process.kill()
        process.wait()
    have = _count_lines(out) - 1
    assert k <= have < n, f"wanted the kill after {k} of {n} results, the file has {have}"
    assert tiny["bytes"].startswith(out.read_bytes()), "a killed run must leave a prefix of the final file"

    refused = subprocess.run(_cli(tiny, out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert refused.returncode == EXIT_BAD_INPUT and "--resume" in refused.stderr
    resumed = subprocess.run(_cli(tiny, out, "--resume"), cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_bytes() == tiny["bytes"], f"killed after {have} lines"
    timing = [json.loads(t) for t in timing_path(out).read_text().splitlines()]
    keys = [t["job"] for t in timing]
    # the kill may land between a result line and its timing line: that job's wall time is lost
    assert len(keys) == len(set(keys)) and set(keys) <= {j.key for j in tiny["jobs"]} and len(keys) >= n - 1
    assert all(isinstance(t["seconds"], float) for t in timing)


def _run_cli(tiny: dict[str, Any], out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    code = main(["benchmark", "run", "--episodes", str(tiny["episodes"]), "--out", str(out),
                 "--scenes", str(tiny["ithor_path"]), *extra])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("damage", ["garbage line", "torn last line"])
def test_resume_refuses_a_damaged_file_and_leaves_it(tiny: dict[str, Any], tmp_path: Path, damage: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    lines = tiny["bytes"].decode().splitlines(keepends=True)
    out = tmp_path / "damaged.jsonl"
    if damage == "garbage line":
        body, line = "".join(lines[:3]) + "#!garbage\n" + "".join(lines[4:6]), 4
    else:
        body, line = "".join(lines[:5]) + lines[5][: len(lines[5]) // 2], 6
    out.write_text(body)
    timing_path(out).write_text("kept as it is\n")
    with pytest.raises(ResultsFileError, match=f"line {line} "):
        read_results(out)
    code, err = _run_cli(tiny, out, capsys, "--rankers", ",".join(RANKERS), "--resume")
    assert code == EXIT_BAD_INPUT
    assert str(out) in err and f"line {line} " in err
    assert out.read_text() == body
    assert timing_path(out).read_text() == "kept as it is\n"


def test_existing_output_without_resume_is_an_error(tiny: dict[str, Any], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "done.jsonl"
    out.write_bytes(tiny["bytes"][:200] + b"\n")  # not even whole: the check comes first
    code, err = _run_cli(tiny, out, capsys, "--rankers", ",".join(RANKERS))
    assert code == EXIT_BAD_INPUT and str(out) in err and "--resume" in err
    assert out.read_bytes() == tiny["bytes"][:200] + b"\n"


def test_resume_with_other_jobs_is_an_error(tiny: dict[str, Any], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    lines = tiny["bytes"].decode().splitlines(keepends=True)
    out = tmp_path / "part.jsonl"
    out.write_text("".join(lines[:4]))
    for extra, words in ((("--rankers", "semantic,nearest"), "(line 3) was made with a different configuration: "
                           "config.ranker_choice was 'random', this run has 'nearest'"),
                         (("--rankers", "random,semantic"), "(line 2) was made with a different configuration"),
                         (("--rankers", ",".join(RANKERS), "--settings", "unconstrained"),
                          "config.protocol.setting"),
                         # constrained only: the header now holds the radius rule its jobs recorded each
                         (("--rankers", ",".join(RANKERS), "--limit", "1", "--settings", "constrained"),
                          "was made with a different configuration: config.protocol.")):
        code, err = _run_cli(tiny, out, capsys, *extra, "--resume")
        assert code == EXIT_BAD_INPUT, extra
        assert str(out) in err and words in err, (extra, err)
        assert out.read_text() == "".join(lines[:4])


def test_one_timing_file_reader_keeps_whole_entries_and_skips_the_rest(tmp_path: Path) -> None:
    """The report and the cost model read the ``.timing.jsonl`` through one reader: a damaged line never stops them,
    and an entry they could not add up (no job, non-finite or missing seconds, a stage that is no table) is left out."""
    from hsgon_local.bench.benchmark import mean_stage_seconds, read_timing_file, timing_path

    results = tmp_path / "results.jsonl"
    good = {"job": "a", "seconds": 2.0, "timing": {"rank": {"seconds": 0.5}, "episode": {"seconds": 2.0}}}
    lines = [good, {"job": "b", "seconds": 1.0, "timing": {"rank": {"seconds": 1.5}, "detect": {"seconds": 0.25}}},
             {"seconds": 1.0, "timing": {}}, {"job": "c", "seconds": "1", "timing": {}},
             {"job": "d", "seconds": True, "timing": {}}, {"job": "e", "seconds": 1.0, "timing": {"rank": 0.5}},
             {"job": "f", "seconds": 1.0, "timing": {"rank": {"seconds": None}}}, ["job", "g"]]
    text = "".join(json.dumps(line) + "\n" for line in lines) + '{"job": "h", "seconds": NaN, "timing": {}}\n{"job": "to'
    timing_path(results).write_text(text)
    entries = read_timing_file(results)
    assert list(entries) == ["a", "b"] and entries["a"] == good
    assert mean_stage_seconds(list(entries.values())) == {"rank": 1.0, "detect": 0.125}  # the whole episode left out
    assert read_timing_file(tmp_path / "absent.jsonl") == {} and mean_stage_seconds([]) == {}
