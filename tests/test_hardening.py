"""Hostile but fair input, by class (issue #10): every case asserts the exit code, that stderr names the
thing and the fix, that no traceback appears, and that no result already written is lost or changed.
The lock, the torn-write recovery, SIGTERM and closed pipes are tested with real processes."""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hsgon_local.cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, main

ROOT = Path(__file__).resolve().parents[1]
EPISODES = ROOT / "benchmarks" / "episodes_ithor_v1.json"


def hsgon(*argv: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hsgon_local", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def refused(argv: list[str], capsys, *words: str) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT, (argv, err)
    assert "Traceback" not in err
    for word in words:
        assert word in err, (argv, err)
    return err


@pytest.fixture(scope="module")
def few_episodes(tmp_path_factory) -> Path:
    """Four episodes over two scenes: enough for a run that takes a few seconds."""
    content = json.loads(EPISODES.read_text())
    path = tmp_path_factory.mktemp("few") / "episodes.json"
    path.write_text(json.dumps({**content, "episodes": content["episodes"][:4]}))
    return path


def bench(episodes: Path, out: Path, *extra: str) -> list[str]:
    return ["benchmark", "run", "--episodes", str(episodes), "--out", str(out), *extra]


EPISODE = ["episode", "--scene", "DemoKitchen", "--target", "Bread"]


# ---------------------------------------------------------------- 1. unbounded resources


def test_workers_are_capped_at_the_scenes_to_run(few_episodes: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.jsonl"
    result = hsgon(*bench(few_episodes, out, "--workers", "100000", "--limit", "1", "--rankers", "semantic"))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and len(out.read_text().splitlines()) == 1 + 2


@pytest.mark.parametrize(("argv", "words"), [
    ([*EPISODE, "--width", "100000", "--height", "100000"], "--width must be 16..4096 pixels"),
    ([*EPISODE, "--width", "8"], "--width"),
    ([*EPISODE, "--max-steps", "0"], "--max-steps must be 1..100"),
    ([*EPISODE, "--max-steps", "100000"], "--max-steps"),
    ([*EPISODE, "--fov", "180"], "--fov"),
    (["scenes", "render", "FloorPlan1", "--out", "OUT", "--width", "100000", "--height", "100000"], "--width/--height"),
])
def test_frame_sizes_and_counts_are_refused_before_allocating(argv: list[str], words: str, tmp_path: Path,
                                                              capsys) -> None:
    argv = [str(tmp_path / "o") if a == "OUT" else a for a in argv]
    refused(argv, capsys, words)


# ---------------------------------------------------------------- 2. two writers, duplicated jobs


def _wait_for(path: Path, lines: int, process: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and process.poll() is None:
        if path.exists() and path.read_bytes().count(b"\n") >= lines:
            return
        time.sleep(0.01)


@pytest.mark.parametrize("second", [(), ("--resume",)])
def test_a_second_writer_is_refused_naming_the_pid(few_episodes: Path, tmp_path: Path, second: tuple[str, ...]) -> None:
    out = tmp_path / "r.jsonl"
    first = subprocess.Popen([sys.executable, "-m", "hsgon_local", *bench(few_episodes, out)], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(out, 2, first)
        assert first.poll() is None, "the first run ended before the second could try"
        other = hsgon(*bench(few_episodes, out, *second))
        assert other.returncode == EXIT_BAD_INPUT, other.stderr
        assert f"PID {first.pid}" in other.stderr and "another --out" in other.stderr
        assert "Traceback" not in other.stderr
        assert first.wait(timeout=300) == 0, first.stderr.read()
    finally:
        first.kill()
        first.wait()
    lines = out.read_text().splitlines()
    jobs = [json.loads(line)["job"] for line in lines[1:]]
    assert len(jobs) == len(set(jobs)) == 4 * 6 * 2  # 4 episodes x 6 default rankers x 2 settings, each once
    assert not (tmp_path / "r.jsonl.lock").exists()


@pytest.mark.parametrize(("extra", "words"), [
    (["--rankers", "nearest,nearest"], "more than once"),
    (["--rankers", ","], "without empty items"),
    (["--settings", ""], "--settings"),
    (["--settings", "constrained,,unconstrained"], "without empty items"),
    (["--limit=-178"], "--limit must be a positive"),
    (["--limit", "0"], "--limit"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--workers", "-3"], "--workers"),
])
def test_duplicate_empty_and_negative_lists_are_refused(few_episodes: Path, tmp_path: Path, extra: list[str], words: str,
                                                        capsys) -> None:
    out = tmp_path / "r.jsonl"
    refused(bench(few_episodes, out, *extra), capsys, words)
    assert not out.exists()


# ---------------------------------------------------------------- 3. a dead or refusing model backend


def _dead_openai_config(tmp_path: Path) -> Path:
    path = tmp_path / "dead.toml"
    path.write_text('backend = "openai"\nranker_choice = "llm"\n\n[ranker]\ntype = "openai-llm"\n'
                    'base_url = "http://user:hunter2@127.0.0.1:9/v1"\nmax_retries = 0\ntimeout_s = 2.0\n')
    return path


def test_a_dead_server_fails_the_run_naming_the_cause(tmp_path: Path, monkeypatch) -> None:
    env = {**os.environ, "OPENAI_API_KEY": "sk-test"}
    result = hsgon(*EPISODE, "--config", str(_dead_openai_config(tmp_path)), env=env)
    assert result.returncode == EXIT_FAILED, result.stderr
    assert "answered none of the" in result.stderr and "could not connect" in result.stderr
    assert "--on-model-failure fallback" in result.stderr
    assert "hunter2" not in result.stderr and "Traceback" not in result.stderr


def test_with_fallback_the_run_goes_on_and_labels_every_fallback(tmp_path: Path) -> None:
    env = {**os.environ, "OPENAI_API_KEY": "sk-test"}
    out = tmp_path / "e.json"
    result = hsgon(*EPISODE, "--config", str(_dead_openai_config(tmp_path)), "--on-model-failure", "fallback",
                   "--out", str(out), env=env)
    assert result.returncode == 0, result.stderr
    record = json.loads(out.read_text())
    workspace_steps = [s for s in record["steps"] if s["kind"] == "workspace"]
    assert record["fallbacks"] == len(workspace_steps) > 0
    assert all("used semantic" in s["fallback"] for s in workspace_steps)
    assert "the model ranker failed" in result.stdout and "hunter2" not in out.read_text()


def test_a_benchmark_stopped_by_a_dead_model_keeps_its_results_and_resumes(few_episodes: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OPENAI_API_KEY": "sk-test"}
    config = _dead_openai_config(tmp_path)
    out = tmp_path / "r.jsonl"
    result = hsgon(*bench(few_episodes, out, "--config", str(config), "--rankers", "semantic,llm", "--limit", "1"), env=env)
    assert result.returncode == EXIT_FAILED and "answered none" in result.stderr
    kept = out.read_bytes()
    assert kept.count(b"\n") == 2  # the header and the semantic job before the failing llm job
    resumed = hsgon(*bench(few_episodes, out, "--config", str(config), "--rankers", "semantic,llm", "--limit", "1",
                           "--resume", "--on-model-failure", "fallback"), env=env)
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_bytes().startswith(kept)
    records = [json.loads(line) for line in out.read_text().splitlines()[1:]]
    assert [r["ranker"] for r in records] == ["semantic", "llm", "semantic", "llm"]
    assert all(r["fallbacks"] > 0 for r in records if r["ranker"] == "llm")


# ---------------------------------------------------------------- 4. model files


@pytest.mark.parametrize(("content", "words"), [
    (os.urandom(5000), "is not a GGUF file"),
    (b"", "is empty"),
    (b"GGUF\x03\x00\x00\x00", "truncated"),
    (None, "is a directory"),
    (b"PK\x03\x04" + bytes(5000), "is not a GGUF file"),
])
def test_bad_model_files_are_refused_before_loading(content: bytes | None, words: str, tmp_path: Path, capsys) -> None:
    path = tmp_path / "model.gguf"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    refused([*EPISODE, "--ranker", "llm", "--llm-model", str(path)], capsys, "--llm-model", str(path), words)


def test_a_known_but_absent_model_says_where_to_get_it(capsys) -> None:
    refused([*EPISODE, "--ranker", "llm", "--llm-model", "qwen2.5-0.5b-instruct-q4_k_m"], capsys,
            "qwen2.5-0.5b-instruct-q4_k_m", "huggingface")


def test_a_same_size_corrupted_registry_model_is_caught_by_its_checksum(tmp_path: Path, monkeypatch, capsys) -> None:
    registry = json.loads((ROOT / "models" / "registry.json").read_text())
    entry = next(m for m in registry["models"] if m["name"] == "smollm2-135m-instruct-q4_1")
    fake = {**entry, "name": "smollm2-corrupted", "sources": [s for s in entry["sources"] if s["kind"] != "pypi"]}
    registry["models"] = [*registry["models"], fake]
    registry.pop("profiles", None)
    (tmp_path / "registry.json").write_text(json.dumps(registry))
    folder = tmp_path / "models" / "smollm2-corrupted"
    folder.mkdir(parents=True)
    (folder / entry["file"]).write_bytes(b"GGUF" + bytes(4092))  # not the real bytes, but a GGUF header
    monkeypatch.setenv("HSGON_MODEL_REGISTRY", str(tmp_path / "registry.json"))
    monkeypatch.setenv("HSGON_MODELS_DIR", str(tmp_path / "models"))
    monkeypatch.setenv("HSGON_CACHE_DIR", str(tmp_path / "cache"))
    refused([*EPISODE, "--ranker", "llm", "--llm-model", "smollm2-corrupted"], capsys,
            "is not the registry's smollm2-corrupted", "damaged or replaced")
    # the verified-digest cache remembers the file by path, size and mtime: a second process need not hash it
    cache = json.loads((tmp_path / "cache" / "verified_sha256.json").read_text())
    assert any(key.startswith(str(folder.resolve())) for key in cache)


# ---------------------------------------------------------------- 5. output paths, checked before the work


@pytest.mark.parametrize(("extra", "words"), [
    (["--out", "/proc/x/result.json"], "--out"),
    (["--out", "DIR"], "is a directory"),
    (["--viz", "FILE"], "--viz"),
    (["--out", "FILE/inside.json"], "is a file, so the folder can't be made"),
])
def test_bad_output_paths_are_refused_before_the_episode(extra: list[str], words: str, tmp_path: Path, capsys) -> None:
    (tmp_path / "FILE").write_text("keep me")
    (tmp_path / "DIR").mkdir()
    extra = [str(tmp_path / e) if e.startswith(("DIR", "FILE")) else e for e in extra]
    started = time.perf_counter()
    refused([*EPISODE, *extra], capsys, words)
    assert time.perf_counter() - started < 5  # refused before any rendering
    assert (tmp_path / "FILE").read_text() == "keep me"


def test_report_paths_are_checked(few_episodes: Path, tmp_path: Path, capsys) -> None:
    (tmp_path / "file").write_text("x")
    refused(["benchmark", "report", str(tmp_path), "--out", str(tmp_path / "rep")], capsys, "is a directory")
    results = tmp_path / "r.jsonl"
    results.write_text("")
    refused(["benchmark", "report", str(results), "--out", str(tmp_path / "file")], capsys, "is a file, not a folder")
    refused(bench(few_episodes, tmp_path, "--limit", "1"), capsys, "is a directory")


# ---------------------------------------------------------------- 6. a full disk


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_a_full_disk_keeps_whole_lines_and_resume_finishes(few_episodes: Path, tmp_path: Path) -> None:
    whole = tmp_path / "whole.jsonl"
    assert hsgon(*bench(few_episodes, whole, "--rankers", "semantic,random")).returncode == 0
    out = tmp_path / "r.jsonl"
    limit = len(whole.read_bytes()) // 2
    cut = subprocess.run([sys.executable, "-m", "hsgon_local", *bench(few_episodes, out, "--rankers", "semantic,random")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=_limit_file_size(limit))
    assert cut.returncode == EXIT_FAILED, cut.stderr
    assert "cut back to its last whole line" in cut.stderr and "--resume" in cut.stderr
    assert "Traceback" not in cut.stderr
    kept = out.read_bytes()
    assert kept.endswith(b"\n") and whole.read_bytes().startswith(kept) and 0 < len(kept) <= limit
    assert hsgon(*bench(few_episodes, out, "--rankers", "semantic,random", "--resume")).returncode == 0
    assert out.read_bytes() == whole.read_bytes()


# ---------------------------------------------------------------- 7. non-finite and absurd geometry


def _episode_file(tmp_path: Path, start: dict) -> Path:
    content = json.loads(EPISODES.read_text())
    episode = {**content["episodes"][0], "start": start}
    path = tmp_path / "eps.json"
    path.write_text(json.dumps({**content, "episodes": [episode]}))
    return path


@pytest.mark.parametrize(("start", "words"), [
    ({"x": float("nan"), "y": 0.9, "z": 0.0, "yaw": 0.0}, "start.x must be a finite number"),
    ({"x": 0.0, "y": 0.9, "z": float("inf"), "yaw": 0.0}, "start.z must be a finite number"),
    ({"x": 1e9, "y": 0.9, "z": 0.0, "yaw": 0.0}, "outside any room"),
    ({"x": 0.0, "y": 0.9, "z": 0.0}, "start.yaw must be a finite number"),
    ({"x": "1", "y": 0.9, "z": 0.0, "yaw": 0.0}, "start.x"),
])
def test_episode_files_with_absurd_starts_are_refused(start: dict, words: str, tmp_path: Path, capsys) -> None:
    refused(bench(_episode_file(tmp_path, start), tmp_path / "r.jsonl"), capsys, "eps.json", words)


def test_a_start_far_outside_the_room_is_refused(tmp_path: Path, capsys) -> None:
    content = json.loads(EPISODES.read_text())
    episode = content["episodes"][0]
    far = {**episode["start"], "x": episode["start"]["x"] + 40.0}
    refused(bench(_episode_file(tmp_path, far), tmp_path / "r.jsonl"), capsys, "from the free space")


@pytest.mark.parametrize(("mutate", "words"), [
    (lambda s: s["scene_bounds"].update(min={"x": 5, "y": 0, "z": 5}, max={"x": 1, "y": 3, "z": 1}), "is not below"),
    (lambda s: s.update(grid_size=0.0), "grid_size"),
    (lambda s: s["agent_start"]["position"].update(x=float("nan")), "finite"),
])
def test_scene_files_with_absurd_geometry_are_refused(mutate, words: str, tmp_path: Path, capsys) -> None:
    from hsgon_local.world.scenes import builtin_scene_files

    content = json.loads(builtin_scene_files()[1].read_text())
    mutate(content["scenes"][0])
    path = tmp_path / "scenes.json"
    path.write_text(json.dumps(content))
    refused(["scenes", "show", content["scenes"][0]["scene"], "--scenes", str(path)], capsys, "scenes.json", words)


def test_non_finite_flags_are_refused(capsys) -> None:
    refused([*EPISODE, "--horizon", "nan"], capsys, "--horizon must be a finite number")
    with pytest.raises(SystemExit) as info:  # argparse refuses a bad --pose before the handler runs
        main(["scenes", "render", "FloorPlan1", "--pose", "nan,1", "--out", "/tmp/x"])
    assert info.value.code == EXIT_BAD_INPUT
    assert "--pose wants finite numbers" in capsys.readouterr().err


# ---------------------------------------------------------------- 8. signals and pipes


def test_sigterm_leaves_whole_lines_and_resume_gives_the_same_file(few_episodes: Path, tmp_path: Path) -> None:
    whole = tmp_path / "whole.jsonl"
    assert hsgon(*bench(few_episodes, whole, "--workers", "2")).returncode == 0
    out = tmp_path / "r.jsonl"
    process = subprocess.Popen([sys.executable, "-m", "hsgon_local", *bench(few_episodes, out, "--workers", "2")],
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for(out, 3, process)
    process.send_signal(signal.SIGTERM)
    err = process.communicate(timeout=60)[1]
    assert process.returncode == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "BrokenPipe" not in err and "--resume" in err
    assert whole.read_bytes().startswith(out.read_bytes()) and out.read_bytes().endswith(b"\n")
    assert hsgon(*bench(few_episodes, out, "--workers", "2", "--resume")).returncode == 0
    assert out.read_bytes() == whole.read_bytes()


@pytest.mark.parametrize("command", [
    "-m hsgon_local scenes show FloorPlan1 --json | head -c 10",
    "-m hsgon_local models list | head -1",
    "-m hsgon_local scenes list | head -2",
])
def test_a_closed_pipe_ends_quietly(command: str) -> None:
    result = subprocess.run(f"set -o pipefail; {sys.executable} {command}", shell=True, cwd=ROOT, capture_output=True,
                            text=True, timeout=60, executable="/bin/bash")
    assert result.stderr == "", result.stderr
    assert result.stdout


# ---------------------------------------------------------------- 9. messages


def test_a_negative_pose_is_read_as_numbers(tmp_path: Path, capsys) -> None:
    assert main(["scenes", "render", "FloorPlan1", "--pose", "-1,1", "--out", str(tmp_path)]) == 0
    assert main(["scenes", "render", "FloorPlan1", "--pose", "-1.5,-0.25,90", "--out", str(tmp_path)]) == 0


def test_a_huge_target_is_not_echoed_whole(capsys) -> None:
    err = refused(["episode", "--scene", "DemoKitchen", "--target", "x" * 100_000], capsys, "--target")
    assert len(err) < 2000


def test_a_huge_unknown_scene_is_cut(capsys) -> None:
    err = refused(["episode", "--scene", "S" * 100_000, "--target", "Bread"], capsys, "unknown scene")
    assert len(err) < 2000


def test_credentials_in_urls_are_never_shown_or_recorded(tmp_path: Path, capsys) -> None:
    assert main(["config", "show", "--backend", "openai", "--ranker", "llm", "--base-url",
                 "http://alice:s3cret@127.0.0.1:9/v1", "--provenance"]) == 0
    out = capsys.readouterr().out
    assert "s3cret" not in out and "alice" not in out and "127.0.0.1:9/v1" in out
    refused(["episode", "--scene", "DemoKitchen", "--target", "Bread", "--backend", "openai", "--ranker", "llm",
             "--base-url", "ftp://alice:s3cret@h/v1"], capsys, "--base-url must be an http")


# ---------------------------------------------------------------- 10. files a user already has (issue #23)


def test_scenes_compose_on_a_full_disk_leaves_the_old_file_intact(tmp_path: Path) -> None:
    out = tmp_path / "houses.json"
    out.write_text('{"the": "old houses"}\n')
    result = subprocess.run([sys.executable, "-m", "hsgon_local", "scenes", "compose", "--out", str(out), "--count", "2"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=_limit_file_size(20_000))
    assert result.returncode == EXIT_FAILED, result.stderr
    assert "size limit" in result.stderr and str(out) in result.stderr and "Traceback" not in result.stderr
    assert out.read_text() == '{"the": "old houses"}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["houses.json"]  # no temporary left behind


# ---------------------------------------------------------------- 11. the results lock is on the file, not its name


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_a_second_writer_through_another_name_is_refused(few_episodes: Path, tmp_path: Path, link: str) -> None:
    out = tmp_path / "r.jsonl"
    out.write_text("")  # the file must exist for a link to name it; an empty file holds nothing to protect
    other_name = tmp_path / "elsewhere" / "same.jsonl"
    other_name.parent.mkdir()
    other_name.symlink_to(out) if link == "symlink" else os.link(out, other_name)
    first = subprocess.Popen([sys.executable, "-m", "hsgon_local", *bench(few_episodes, out)], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(out, 2, first)
        assert first.poll() is None, "the first run ended before the second could try"
        other = hsgon(*bench(few_episodes, other_name, "--resume"))
        assert other.returncode == EXIT_BAD_INPUT, other.stderr
        assert f"PID {first.pid}" in other.stderr and str(other_name) in other.stderr and "Traceback" not in other.stderr
        assert first.wait(timeout=300) == 0, first.stderr.read()
    finally:
        first.kill()
        first.wait()
    jobs = [json.loads(line)["job"] for line in out.read_text().splitlines()[1:]]
    assert len(jobs) == len(set(jobs)) == 4 * 6 * 2  # exactly one run wrote it, each job once
    assert other_name.read_bytes() == out.read_bytes()
    assert not list(tmp_path.glob("*.lock")) and not list(other_name.parent.glob("*.lock"))


def test_a_timing_path_that_is_a_folder_is_refused_and_leaves_nothing(few_episodes: Path, tmp_path: Path,
                                                                      capsys) -> None:
    out = tmp_path / "r.jsonl"
    (tmp_path / "r.timing.jsonl").mkdir()
    refused(bench(few_episodes, out, "--limit", "1"), capsys, "r.timing.jsonl", "is a directory", "wall times")
    assert not out.exists()


def test_a_run_that_fails_before_its_first_job_leaves_nothing(few_episodes: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r.jsonl"
    config = tmp_path / "broken.toml"
    config.write_text('backend = "local"\nranker_choice = "llm"\n\n[ranker]\ntype = "llamacpp-llm"\n'
                      f'model = "{tmp_path / "missing.gguf"}"\n')
    refused(bench(few_episodes, out, "--config", str(config), "--rankers", "llm", "--limit", "1"), capsys, "missing.gguf")
    assert not out.exists() and not (tmp_path / "r.timing.jsonl").exists()


def test_a_header_only_file_is_started_afresh(few_episodes: Path, tmp_path: Path) -> None:
    """A file an older version left with a header and no result holds nothing to protect: no --resume needed."""
    whole = tmp_path / "whole.jsonl"
    assert main(bench(few_episodes, whole, "--limit", "1", "--rankers", "random")) == 0
    out = tmp_path / "r.jsonl"
    out.write_text(whole.read_text().splitlines(keepends=True)[0])
    assert main(bench(few_episodes, out, "--limit", "1", "--rankers", "random")) == 0
    assert out.read_bytes() == whole.read_bytes()


# ---------------------------------------------------------------- 12. external services fail fast (--ray-address)


@pytest.mark.parametrize(("address", "words"), [
    ("127.0.0.1:1", "--ray-address 127.0.0.1:1: can't connect to 127.0.0.1:1"),
    ("127.0.0.1:99999", "a port 1..65535"),
    ("127.0.0.1:0", "a port 1..65535"),
    ("auto", "--ray-address auto"),
])
def test_a_ray_address_without_a_cluster_is_refused_fast(address: str, words: str, few_episodes: Path,
                                                         tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "r.jsonl"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    result = hsgon(*bench(few_episodes, out, "--executor", "ray", "--ray-address", address, "--limit", "1"),
                   timeout=90, env=env)  # Ray alone retries 127.0.0.1:1 until killed
    assert result.returncode == EXIT_BAD_INPUT, result.stderr
    assert words in result.stderr and "Traceback" not in result.stderr and len(result.stderr.splitlines()) == 1
    assert not out.exists()


def test_ray_client_without_its_extra_names_the_extra(few_episodes: Path, tmp_path: Path, capsys) -> None:
    pytest.importorskip("ray")
    import importlib.util

    if importlib.util.find_spec("grpc") is not None:
        pytest.skip("ray[client] is installed here")
    refused(bench(few_episodes, tmp_path / "r.jsonl", "--executor", "ray", "--ray-address", "ray://127.0.0.1:10001"),
            capsys, "ray[client] is not installed", "hsgon-local[ray-client]", "--ray-address ray://127.0.0.1:10001")


def test_a_ray_address_that_never_answers_is_bounded() -> None:
    """A listener whose accept queue is full drops new connections unanswered, as a firewalled head does."""
    import socket

    from hsgon_local.bench.benchmark import RayAddressError, check_ray_address

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(0)
        port = server.getsockname()[1]
        waiting = [socket.socket() for _ in range(4)]
        for client in waiting:
            client.setblocking(False)
            client.connect_ex(("127.0.0.1", port))
        try:
            with pytest.raises(RayAddressError, match=rf"--ray-address 127.0.0.1:{port}: .* did not answer within 1 s"):
                check_ray_address(f"127.0.0.1:{port}", connect=True, timeout_s=1.0)
        finally:
            for client in waiting:
                client.close()


def test_a_ray_address_where_something_else_listens_is_refused(few_episodes: Path, tmp_path: Path) -> None:
    """An HTTP server is no Ray cluster: refused naming the address (Ray itself can wait on it for ever)."""
    pytest.importorskip("ray")
    import http.server
    import threading

    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    out = tmp_path / "r.jsonl"
    try:
        address = f"127.0.0.1:{server.server_address[1]}"
        result = hsgon(*bench(few_episodes, out, "--executor", "ray", "--ray-address", address, "--limit", "1"),
                       timeout=120)
    finally:
        server.shutdown()
    assert result.returncode == EXIT_BAD_INPUT, result.stderr
    assert f"--ray-address {address}: something listens" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()


def test_a_ray_start_that_fails_after_the_lock_leaves_nothing(few_episodes: Path, tmp_path: Path) -> None:
    """The local Ray cluster can't start (its temp folder can't be made): exit 1 naming Ray, and no results file
    (not even a header) is left, so the rerun needs no --resume."""
    pytest.importorskip("ray")
    out = tmp_path / "r.jsonl"
    result = hsgon(*bench(few_episodes, out, "--executor", "ray", "--limit", "1"), timeout=120,
                   env={**os.environ, "RAY_TMPDIR": "/proc/no-such-folder"})
    assert result.returncode == EXIT_FAILED, result.stderr
    assert "Ray could not start a local cluster" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists() and not list(tmp_path.glob("r.*"))
    assert hsgon(*bench(few_episodes, out, "--limit", "1", "--rankers", "random")).returncode == 0


# ---------------------------------------------------------------- 13. files a report reads


@pytest.fixture(scope="module")
def one_run(few_episodes: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "r.jsonl"
    assert main(bench(few_episodes, out, "--limit", "1", "--rankers", "semantic,random")) == 0
    return out


def _edited(results: Path, tmp_path: Path, line: int, change) -> Path:
    lines = results.read_text().splitlines()
    record = json.loads(lines[line - 1])
    change(record)
    lines[line - 1] = json.dumps(record)
    path = tmp_path / "edited.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(("line", "change", "words"), [
    (2, lambda r: r.update(spl=float("nan")), "line 2: field 'spl' must be a finite number in [0, 1], got nan"),
    (2, lambda r: r.update(spl=7.5), "line 2: field 'spl' must be a finite number in [0, 1], got 7.5"),
    (3, lambda r: r.update(success="yes"), "line 3: field 'success' must be true or false, got 'yes'"),
    (2, lambda r: r.update(path_length=-3.0), "line 2: field 'path_length' must be a finite number in [0, 1e+06]"),
    (2, lambda r: r["steps"][0].update(walked=-1.0), "line 2: field 'steps' must be a list of steps whose 'walked'"),
    (2, lambda r: r.pop("spl"), "line 2: not a result record (no 'spl')"),
    (1, lambda r: r.update(format="hsgon_results/v9"), "line 1 is a header of results format 'hsgon_results/v9'"),
])
def test_a_report_refuses_records_it_cannot_count(one_run: Path, tmp_path: Path, capsys, line: int, change,
                                                  words: str) -> None:
    path = _edited(one_run, tmp_path, line, change)
    refused(["benchmark", "report", str(path), "--out", str(tmp_path / "rep")], capsys, str(path), words)
    assert not (tmp_path / "rep" / "report.md").exists()


def test_a_report_refuses_a_file_without_its_header(one_run: Path, tmp_path: Path, capsys) -> None:
    path = tmp_path / "headless.jsonl"
    path.write_text("".join(one_run.read_text().splitlines(keepends=True)[1:]))
    refused(["benchmark", "report", str(path), "--out", str(tmp_path / "rep")], capsys, str(path),
            "line 1 is not a header line")


@pytest.mark.parametrize("argv", [
    ["benchmark", "report", "/dev/zero", "--out", "OUT"],
    ["config", "show", "--config", "/dev/zero"],
    ["episode", "--scene", "DemoKitchen", "--target", "Bread", "--config", "/dev/zero"],
    ["benchmark", "run", "--episodes", "/dev/zero", "--out", "OUT/r.jsonl"],
    ["scenes", "list", "--scenes", "/dev/zero"],
])
def test_devices_are_refused_before_a_byte_is_read(argv: list[str], tmp_path: Path, capsys) -> None:
    """Read without a bound, /dev/zero would fill the memory (MemoryError); every user file is checked first."""
    argv = [a.replace("OUT", str(tmp_path / "o")) for a in argv]
    refused(argv, capsys, "/dev/zero", "is a character device, not a regular file")


def test_a_report_of_two_runs_sharing_identical_jobs_counts_them_once(few_episodes: Path, tmp_path: Path,
                                                                    capsys) -> None:
    """Two runs that differ only in --room-weight: their random-ranker jobs have one configuration (the same key)
    and the same record; the report counts each once instead of refusing (the rule is in report.read_many)."""
    first, second = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main(bench(few_episodes, first, "--limit", "1", "--rankers", "semantic,random")) == 0
    assert main(bench(few_episodes, second, "--limit", "1", "--rankers", "semantic,random", "--room-weight", "0")) == 0
    assert main(["benchmark", "report", str(first), str(second), "--out", str(tmp_path / "rep"), "--json"]) == 0
    rows = json.loads((tmp_path / "rep" / "report.json").read_text())["rows"]
    random_rows = [r for r in rows if r["ranker"] == "random"]
    assert [r["episodes"] for r in random_rows] == [1, 1]  # one random row per setting, each job once
    assert len([r for r in rows if r["ranker"] == "semantic"]) == 4  # two configurations, kept apart
    capsys.readouterr()
    changed = _edited(second, tmp_path, 3, lambda r: r.update(success=not r["success"]))
    job = json.loads(changed.read_text().splitlines()[2])["job"]
    assert json.loads(first.read_text().splitlines()[2])["job"] == job  # the random job both runs hold
    refused(["benchmark", "report", str(first), str(changed), "--out", str(tmp_path / "rep2")], capsys,
            "with different results")


# ---------------------------------------------------------------- 14. bad input that was an "internal error"


@pytest.mark.parametrize(("size", "words"), [
    ((1, 1), "IMAGE"),
    ((10000, 10), "each side must be 16..4096 pixels"),
])
def test_perceive_names_the_image_not_width_flags(size: tuple[int, int], words: str, tmp_path: Path, capsys) -> None:
    from PIL import Image

    path = tmp_path / "frame.png"
    Image.new("RGB", size).save(path)
    err = refused(["perceive", str(path)], capsys, words, str(path), f"{size[0]}x{size[1]}")
    assert "--width" not in err and "--height" not in err


def test_perceive_with_oracle_perception_and_no_scene_names_the_fix(tmp_path: Path, capsys) -> None:
    from PIL import Image

    path = tmp_path / "frame.png"
    Image.new("RGB", (64, 48)).save(path)
    refused(["perceive", str(path), "--perception", "oracle"], capsys, "--perception oracle", "ground truth",
            "--scene S --pose", "--perception models")


def test_compose_of_one_room_type_does_not_advise_a_refused_range(tmp_path: Path, capsys) -> None:
    import gzip

    from hsgon_local.world.scenes import builtin_scene_files

    content = json.loads(gzip.decompress(builtin_scene_files()[0].read_bytes()))
    kitchens = [s for s in content["scenes"] if s.get("room_type") == "Kitchen"]
    assert kitchens, "the built-in file has kitchens"
    path = tmp_path / "kitchens.json"
    path.write_text(json.dumps({**content, "scenes": kitchens}))
    err = refused(["scenes", "compose", "--scenes", str(path), "--out", str(tmp_path / "h.json")], capsys,
                  "one room type", "Kitchen", "more room types")
    assert "--rooms 1" not in err and not (tmp_path / "h.json").exists()


def _quantize(*extra: str) -> list[str]:
    return ["models", "quantize", "smollm2-135m-instruct-q4_1", "--type", "q4_0", *extra]


def test_quantize_into_a_file_or_a_system_folder_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "a_file").write_text("keep me")
    refused(_quantize("--folder", str(tmp_path / "a_file")), capsys, "--folder", "is a file, so the folder can't be made")
    refused(_quantize("--folder", str(tmp_path / "a_file" / "sub")), capsys, "--folder", "is a file")
    refused(_quantize("--folder", "/sys/hsgon-models"), capsys, "--folder /sys/hsgon-models", "can't write in /sys")
    assert (tmp_path / "a_file").read_text() == "keep me"


def test_quantize_into_a_read_only_folder_is_refused(tmp_path: Path, monkeypatch, capsys) -> None:
    """A read-only folder (simulated: the tests may run as root, who can write through a chmod)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == folder else real_access(p, mode, **kw))
    refused(_quantize("--folder", str(folder / "models")), capsys, f"--folder {folder / 'models'}",
            f"can't write in {folder}")
    monkeypatch.setenv("HSGON_MODELS_DIR", str(folder))
    refused(_quantize(), capsys, f"$HSGON_MODELS_DIR {folder}", "read-only")
    assert list(folder.iterdir()) == []


def test_a_plugin_that_does_not_import_is_refused_naming_its_line(tmp_path: Path, capsys) -> None:
    plugin = tmp_path / "my_adapters.py"
    plugin.write_text("import os\n\nraise RuntimeError('needs a GPU')\n")
    refused(["serve", "--plugin", str(plugin), "--port", "0"], capsys, f"--plugin {plugin}", "at line 3",
            "RuntimeError: needs a GPU")
    plugin.write_text("def broken(:\n")
    refused(["serve", "--plugin", str(plugin), "--port", "0"], capsys, f"--plugin {plugin}", "SyntaxError")
    assert "my_adapters" not in sys.modules


def test_a_permission_error_on_a_user_path_is_bad_input_not_a_bug(capsys) -> None:
    from hsgon_local.cli import _failed

    code = _failed(PermissionError(13, "Permission denied", "/data/out/r.jsonl"), debug=False)
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and "/data/out/r.jsonl: Permission denied" in err and "bug" not in err


# ---------------------------------------------------------------- 15. the robot library's inputs


@pytest.fixture(scope="module")
def robot_and_frame():
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.evaluation.runs import make_environment
    from hsgon_local.robot import RobotAgent

    config = make_run_config()
    env = make_environment(config.environment)
    observation = env.reset("FloorPlan1", env.start_pose("FloorPlan1"))
    robot = RobotAgent(config)
    robot.reset("Bread", [[0.0, 0.0], [0.25, 0.0], [0.5, 0.0]], "constrained", 0, 0.25)
    return robot, observation


def _depth_with(depth, value: float, where: str):
    changed = np.array(depth, dtype=np.float32)
    if where == "all":
        changed[changed > 0] = value
    else:
        changed[0, 0] = value
    return changed


@pytest.mark.parametrize(("value", "where", "words"), [
    (-1.5, "one", "depth holds negative readings"),
    (1e30, "one", "reads up to 1e+30 m, beyond the 20 m"),
    (1500.0, "all", "median reading of 1500: that is millimetres, not metres"),
    (float("nan"), "one", "non-finite"),
])
def test_robot_float_depth_is_metres_within_range(robot_and_frame, value: float, where: str, words: str) -> None:
    from hsgon_local.robot import RobotInputError
    from hsgon_local.robot.agent import as_depth

    _, o = robot_and_frame
    assert as_depth(o.depth, o.intrinsics).max() <= 20.0  # a real frame passes
    with pytest.raises(RobotInputError, match=re.escape(words)):
        as_depth(_depth_with(o.depth, value, where), o.intrinsics)


@pytest.mark.parametrize(("millimetres", "words"), [
    (20001, "depth reads up to 20001 mm (20.001 m), beyond 20000 mm"),
    (65535, "uint16 depth is millimetres, with 0 for pixels without a reading"),
])
def test_robot_uint16_depth_is_millimetres_up_to_20_m(robot_and_frame, millimetres: int, words: str) -> None:
    from hsgon_local.robot import RobotInputError, decode_png, encode_png
    from hsgon_local.robot.agent import as_depth

    _, o = robot_and_frame
    deep = np.zeros(o.depth.shape, np.uint16)
    assert as_depth(deep, o.intrinsics).max() == 0.0  # 0: no reading
    deep[0, 0] = 20000  # 20 m: the farthest reading taken
    assert as_depth(deep, o.intrinsics)[0, 0] == pytest.approx(20.0)
    deep[1, 1] = millimetres
    with pytest.raises(RobotInputError, match=re.escape(words)):
        as_depth(deep, o.intrinsics)
    with pytest.raises(RobotInputError, match=re.escape(words)):  # the PNG of HTTP and recorded sequences
        decode_png(encode_png(deep), "depth", depth=True)


def test_perceive_refuses_a_depth_png_beyond_20_m(tmp_path: Path) -> None:
    from PIL import Image

    from hsgon_local.cli.perceive import read_depth
    from hsgon_local.types.errors import HsgonInputError

    Image.fromarray(np.full((48, 64), 30000, np.uint16)).save(tmp_path / "depth.png")
    with pytest.raises(HsgonInputError, match=re.escape("depth.png reads up to 30000 mm (30 m), beyond 20000 mm")):
        read_depth(tmp_path / "depth.png", (48, 64))
    Image.fromarray(np.full((48, 64), 20000, np.uint16)).save(tmp_path / "depth.png")
    assert read_depth(tmp_path / "depth.png", (48, 64)).max() == pytest.approx(20.0)


def test_robot_act_on_a_frame_without_ground_truth_names_the_fix(robot_and_frame) -> None:
    from hsgon_local.types import Observation
    from hsgon_local.types.errors import HsgonInputError

    robot, o = robot_and_frame  # oracle perception, as RobotAgent.from_profile() gives
    robot.reset("Bread", [[0.0, 0.0], [0.25, 0.0]], "constrained", 0, 0.25)
    bare = Observation(o.rgb, o.depth, o.pose, o.intrinsics)  # a camera frame: no ground-truth channel
    with pytest.raises(HsgonInputError, match=r"oracle detector reads the simulator's ground truth .*has none.*"
                                              r"perception=\"models\""):
        robot.act_on(bare)


@pytest.mark.parametrize(("intrinsics", "words"), [
    ({"width": 224, "height": 224, "vfov_deg": 90, "fy": 10}, "intrinsics.vfov_deg 90 and intrinsics.fy 10 disagree"),
    ({"width": 224.0, "height": 224, "vfov_deg": 90}, "intrinsics.width must be a whole number"),
    ({"width": True, "height": 224, "vfov_deg": 90}, "intrinsics.width must be a whole number"),
])
def test_robot_intrinsics_must_agree(intrinsics: dict, words: str) -> None:
    from hsgon_local.robot import RobotInputError
    from hsgon_local.robot.agent import as_intrinsics

    with pytest.raises(RobotInputError, match=re.escape(words)):
        as_intrinsics(intrinsics)


def test_robot_numpy_integers_are_whole_numbers(robot_and_frame) -> None:
    from hsgon_local.robot.agent import as_intrinsics

    robot, _ = robot_and_frame
    camera = as_intrinsics({"width": np.int64(224), "height": np.int32(224), "vfov_deg": np.float32(90),
                            "fy": 112.0})  # fy 112 px over 224 px is 90 degrees: they agree
    assert (camera.width, camera.height, round(camera.vfov_deg)) == (224, 224, 90)
    robot.reset("Bread", [[0.0, 0.0], [0.25, 0.0]], "constrained", np.int64(7), np.float64(0.25))


@pytest.mark.parametrize(("call", "words"), [
    (lambda r: r.reset("Bread", [["0", "0"], ["0.25", "0"]]), "free_space must hold numbers (metres), not strings"),
    (lambda r: r.reset("Bread", [[0.0, "0"]]), "free_space must hold numbers"),
    (lambda r: r.reset("Bread", [[True, False]]), "not booleans"),
    (lambda r: r.reset("Bread", [[0.0, 0.0]], seed=np.int64(-1)), "seed must be a whole number in 0..4294967295"),
    (lambda r: r.reset("Bread", [[0.0, 0.0]], seed=1.0), "seed must be a whole number"),
    (lambda r: r.update_free_space([[0.0, 0.0]], grid_size=0), "grid_size must be 0.01..5 metres, got 0"),
    (lambda r: r.update_free_space([["1", "2"]]), "free_space must hold numbers"),
])
def test_robot_free_space_and_seed_are_checked(robot_and_frame, call, words: str) -> None:
    from hsgon_local.robot import RobotInputError

    robot, _ = robot_and_frame
    robot.reset("Bread", [[0.0, 0.0], [0.25, 0.0]], "constrained", 0, 0.25)
    with pytest.raises(RobotInputError, match=re.escape(words)):
        call(robot)


def test_robot_with_oracle_perception_names_the_fix(robot_and_frame) -> None:
    from hsgon_local.robot import RobotInputError

    robot, o = robot_and_frame  # RobotAgent.from_profile()'s default: oracle perception
    with pytest.raises(RobotInputError, match=r"ground truth.*perception=\"models\""):
        robot.act(o.rgb, o.depth, o.pose, o.intrinsics)
    assert robot.timings()["frames"] == 0


# ---------------------------------------------------------------- 16. issue #23's second sweep


@pytest.mark.parametrize(("argv", "words"), [
    (["models", "build-random", "--family", "smolvlm", "--out", "DIR", "--seed", "-1"], "--seed must be a whole number"),
    (["models", "build-random", "--family", "smolvlm", "--out", "DIR", "--threads", "0"], "--threads must be 1..256"),
    (["models", "build-random", "--family", "smolvlm", "--out", "/dev/null"], "--out /dev/null"),
    (["models", "quantize", "centernet-coco80", "--type", "int8", "--folder", "/dev/null"], "--folder /dev/null"),
    (["models", "quantize", "centernet-coco80", "--type", "int8", "--folder", "/proc"], "--folder /proc"),
    (["config", "show", "--perception-noise", ""], "--perception-noise wants key=value items"),
    (["config", "show", "--scenes", ""], "--scenes must not be empty"),
    (["config", "show", "--scenes", "a,,b"], "--scenes 'a,,b' holds an empty file name"),
    (["config", "show", "--image-encoder", "blip-image", "--blip-model", " "], "--blip-model must not be empty"),
    (["config", "show", "--provenance", "--scenes", "nowhere.json"], "nowhere.json: no such scene file"),
    (["benchmark", "run", "--episodes", str(EPISODES), "--out", "OUT", "--scenes", "nowhere.json,other.json"],
     "nowhere.json: no such scene file"),
])
def test_second_sweep_bad_values_are_refused_before_work(argv: list[str], words: str, tmp_path: Path, capsys,
                                                         monkeypatch) -> None:
    monkeypatch.setenv("HSGON_MODELS_DIR", str(tmp_path / "models"))  # nothing reaches the user's model folder
    keep = tmp_path / "keep.json"
    keep.write_text("OLD")
    argv = [{"KEEP": str(keep), "DIR": str(tmp_path / "built"), "OUT": str(tmp_path / "r.jsonl")}.get(a, a) for a in argv]
    refused(argv, capsys, words)
    assert keep.read_text() == "OLD"
    assert not (tmp_path / "built").exists() and not (tmp_path / "models").exists() and not (tmp_path / "r.jsonl").exists()


def test_robot_act_on_refuses_what_is_not_an_observation(robot_and_frame) -> None:
    from hsgon_local.robot import RobotInputError

    robot, _ = robot_and_frame
    robot.reset("Bread", [[0.0, 0.0], [0.25, 0.0]], "constrained", 0, 0.25)
    with pytest.raises(RobotInputError, match="act_on takes an Observation .* got str"):
        robot.act_on("frame.png")


@pytest.mark.parametrize(("args", "words"), [
    (["bogus"], "no report 'bogus' in the table"),
    (["ithor_oracle", "--out"], "--out needs a folder"),
    (["ithor_oracle", "--out", "/dev/null"], "--out /dev/null is not a folder"),
    ([], "benchmarks/regenerate.sh REPORT"),
])
def test_regenerate_refuses_bad_arguments_with_exit_2(args: list[str], words: str) -> None:
    result = subprocess.run(["bash", "benchmarks/regenerate.sh", *args], cwd=ROOT, capture_output=True, text=True,
                            timeout=60, env={**os.environ, "HSGON_VENV": str(Path(sys.executable).parents[1])})
    assert result.returncode == EXIT_BAD_INPUT and words in result.stderr, result.stderr
