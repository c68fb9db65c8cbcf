"""``hsgon bench latency``: every requested component has cold, median, p90 and memory figures, each from its own
pinned process; a model ranker's fresh and follow-up decisions are reported apart; bad requests are refused
(exit 2, naming the option) before any measuring process starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hsgon_local.bench.latency import (
    LatencyError,
    LatencyRequest,
    check_components,
    check_request,
    measure,
    summarise,
    write_report,
)
from hsgon_local.config.run_config import make_run_config

ROOT = Path(__file__).resolve().parents[2]


def _hsgon(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hsgon_local", *args], capture_output=True, text=True, timeout=600,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def small_report() -> dict:
    request = LatencyRequest(make_run_config(), ("detect", "segment", "graph", "plan", "render"), repeat=3, cpus=1)
    return measure(request)


def test_every_component_has_cold_warm_and_memory_figures(small_report: dict) -> None:
    assert list(small_report["components"]) == ["detect", "segment", "graph", "plan", "render"]
    for name, entry in small_report["components"].items():
        assert "error" not in entry, (name, entry)
        assert entry["cold_s"] >= 0 and entry["first_call_s"] > 0
        assert entry["warm"]["n"] == 3
        assert 0 < entry["warm"]["median_s"] <= entry["warm"]["p90_s"] <= entry["warm"]["max_s"]
        assert entry["peak_rss_mib"] >= entry["baseline_rss_mib"] > 10  # a Python process with numpy: > 10 MiB


def test_cpus_really_pins_each_measuring_process(small_report: dict) -> None:
    allowed = sorted(os.sched_getaffinity(0))
    assert small_report["cpus"] == {"requested": 1, "pinned": allowed[:1], "threads": 1}
    for entry in small_report["components"].values():
        assert entry["affinity"] == allowed[:1]  # read by the child itself, after pinning


def test_the_report_records_machine_load_and_configuration(small_report: dict, tmp_path: Path) -> None:
    assert small_report["machine"]["model"] and small_report["machine"]["logical_cpus"] >= 1
    assert len(small_report["load_average"]["before"]) == 3 and len(small_report["load_average"]["after"]) == 3
    assert small_report["provenance"]["config"]["backend"] == "local"
    assert small_report["provenance"]["config"]["text_encoder"]["threads"] == 1  # --cpus 1 set the thread fields
    paths = write_report(small_report, tmp_path, "hsgon bench latency --cpus 1")
    data = json.loads(paths["json"].read_text())
    assert data["components"] == small_report["components"] and data["command"] == "hsgon bench latency --cpus 1"
    text = paths["markdown"].read_text()
    assert all(f"| {name} |" in text for name in small_report["components"])
    assert paths["chart"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_model_ranker_reports_fresh_and_follow_up_decisions() -> None:
    from hsgon_local.models.files import resolve_model
    from hsgon_local.models.registry import ModelError

    try:
        resolve_model("smollm2-135m-instruct-q4_1", "llm", "--llm-model", "gguf")
        import llama_cpp  # noqa: F401
    except (ModelError, ImportError, Exception) as exc:  # noqa: BLE001 - any missing piece skips
        from tests.conftest import skip_or_fail

        skip_or_fail(f"the local LLM is not usable here: {exc}")
    report = measure(LatencyRequest(make_run_config("local", "llm"), ("rank",), repeat=2, cpus=1))
    entry = report["components"]["rank"]
    assert "error" not in entry, entry
    assert set(entry["variants"]) == {"fresh", "follow_up"}
    assert entry["variants"]["fresh"]["n"] == entry["variants"]["follow_up"]["n"] == 2
    assert entry["warm"]["n"] == 4 and entry["model_bytes"] > 1_000_000


def test_summary_percentiles() -> None:
    stats = summarise([0.5, 0.1, 0.4, 0.2, 0.3, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert stats == {"n": 10, "median_s": 0.55, "p90_s": 0.9, "min_s": 0.1, "max_s": 1.0}
    assert summarise([2.0])["p90_s"] == 2.0


@pytest.mark.parametrize(("text", "word"), [("", "empty"), ("detect,,plan", "empty"), ("detect,detect", "more than once"),
                                            ("detect,gpu", "gpu")])
def test_bad_component_lists(text: str, word: str) -> None:
    with pytest.raises(LatencyError, match=word):
        check_components(text)


@pytest.mark.parametrize(("kwargs", "word"), [({"repeat": 0}, "--repeat"), ({"repeat": 10**6}, "--repeat"),
                                              ({"cpus": 0}, "--cpus"), ({"cpus": 10**4}, "--cpus")])
def test_bad_requests(kwargs: dict, word: str) -> None:
    with pytest.raises(LatencyError, match=word):
        check_request(LatencyRequest(make_run_config(), ("plan",), **{"repeat": 3, **kwargs}))


@pytest.mark.parametrize(("args", "word"), [
    (["--components", "plan,teleport"], "teleport"),
    (["--cpus", "100000"], "--cpus"),
    (["--repeat", "-1"], "--repeat"),
    (["--out", "/proc/latency"], "--out"),
    (["--name", "../escape"], "--name"),
    (["--llm-threads", "2"], "--llm-threads"),  # not used by the semantic ranker's run
])
def test_cli_refuses_before_measuring(args: list[str], word: str, tmp_path: Path) -> None:
    argv = ["bench", "latency", "--out", str(tmp_path / "out"), *args]
    result = _hsgon(*argv)
    assert result.returncode == 2, result.stderr
    assert word in result.stderr and "Traceback" not in result.stderr
    assert "measuring" not in result.stderr
    assert not (tmp_path / "out" / "latency.json").exists()


def test_openai_without_a_key_is_refused_before_measuring(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "OPENAI_API_KEY"}
    result = subprocess.run([sys.executable, "-m", "hsgon_local", "bench", "latency", "--backend", "openai", "--ranker",
                             "llm", "--components", "rank", "--out", str(tmp_path)], capture_output=True, text=True,
                            timeout=120, cwd=ROOT, env=env)
    assert result.returncode == 2 and "OPENAI_API_KEY" in result.stderr and "measuring" not in result.stderr


def test_cli_writes_the_three_files(tmp_path: Path) -> None:
    result = _hsgon("bench", "latency", "--components", "plan", "--repeat", "2", "--cpus", "1", "--out",
                    str(tmp_path), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["components"]["plan"]["warm"]["n"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latency.json", "latency.md", "latency.png"]
    assert str(tmp_path) not in report.get("command", "") + (tmp_path / "latency.md").read_text()  # no machine path
    assert "--out DIR/" in json.loads((tmp_path / "latency.json").read_text())["command"]


def test_a_recorded_command_names_no_folder_of_the_machine(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from hsgon_local.cli.bench import _command

    monkeypatch.chdir(tmp_path)
    command = _command(["bench", "latency", "--out", "/somewhere/else/lat", f"--config={tmp_path}/run.toml",
                        str(tmp_path / "sub" / "x"), "--base-url", "http://127.0.0.1:8000/v1"])
    assert command == ("hsgon bench latency --out DIR/lat --config=run.toml sub/x "
                       "--base-url http://127.0.0.1:8000/v1")


@pytest.mark.parametrize(("role", "note"), [
    ({"type": "openai-llm", "model": "gpt-4o", "base_url": "http://127.0.0.1:36231/v1"}, "loopback server, not gpt-4o"),
    ({"type": "openai-lvlm", "model": "gpt-4o", "base_url": "http://localhost:1/v1"}, "loopback server, not gpt-4o"),
    ({"type": "openai-llm", "model": "gpt-4o", "base_url": "https://api.openai.com/v1"}, ""),
    ({"type": "openai-llm", "model": "gpt-4o", "base_url": None}, ""),
    ({"type": "llamacpp-llm", "model": "x", "base_url": "http://127.0.0.1:1"}, ""),
])
def test_rows_served_by_a_loopback_server_say_so(role: dict, note: str) -> None:
    from hsgon_local.bench.latency import markdown, served_by

    assert served_by(role) == note
    committed = json.loads((ROOT / "benchmarks/reports/latency/openai.json").read_text())
    table = markdown(committed, committed["command"])
    assert all("loopback server, not gpt-4o" in line for line in table.splitlines() if "(gpt-4o)" in line)


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def test_sigterm_stops_the_run_and_its_measuring_process(tmp_path: Path) -> None:
    import signal
    import time

    process = subprocess.Popen([sys.executable, "-m", "hsgon_local", "bench", "latency", "--components", "encode,render",
                                "--repeat", "1000", "--cpus", "1", "--out", str(tmp_path)], cwd=ROOT,
                               stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        children: list[int] = []
        while not children and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
            children = _children(process.pid)
        assert children, "no measuring process started"
        time.sleep(0.5)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr
    time.sleep(0.5)
    assert not [c for c in children if Path(f"/proc/{c}").exists() and "Z" not in
                Path(f"/proc/{c}/stat").read_text().rsplit(")", 1)[1].split()[0]], "the measuring process outlived the run"
    assert not (tmp_path / "latency.json").exists()
