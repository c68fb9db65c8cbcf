"""``hsgon benchmark run --executor ray``: a local Ray cluster (``ray.init(num_cpus=2)``, what ``--workers 2``
starts) writes the same bytes as the local executor, a SIGKILLed Ray run resumes to the same bytes, and the
options are checked before any work. Each run is a real process in its own session, so the Ray helper
processes it started (agents a killed driver leaves behind) are ended with it, by its process group."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import skip_or_fail

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "benchmarks" / "episodes_ithor_v1.json"
TINY_EPISODES = ("FloorPlan1/CoffeeMachine", "FloorPlan1/Lettuce", "FloorPlan301/")
RANKERS = "semantic,random"


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    content = json.loads(COMMITTED.read_text())
    chosen = [next(e for e in content["episodes"] if e["episode_id"].startswith(p)) for p in TINY_EPISODES]
    path = tmp_path_factory.mktemp("ray") / "episodes.json"
    path.write_text(json.dumps({**content, "episodes": chosen}))
    return path


def _command(episodes: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "hsgon_local", "benchmark", "run", "--episodes", str(episodes), "--out", str(out),
            "--rankers", RANKERS, *extra]


def _run(command: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    finally:
        _end_group(process)
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def _end_group(process: subprocess.Popen) -> None:
    """End what the run started and left (Ray's agents), by the process group of the process we started."""
    if process.poll() is None:
        process.kill()
        process.wait()
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


@pytest.fixture(scope="module")
def ray_available() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        skip_or_fail("ray is not installed (pip install 'hsgon-local[ray]')")


@pytest.fixture(scope="module")
def local_bytes(episodes: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    out = tmp_path_factory.mktemp("local") / "local.jsonl"
    result = _run(_command(episodes, out))
    assert result.returncode == 0, result.stderr
    return out.read_bytes()


def test_ray_gives_the_local_executors_bytes(ray_available: None, episodes: Path, local_bytes: bytes,
                                             tmp_path: Path) -> None:
    out = tmp_path / "ray.jsonl"
    result = _run(_command(episodes, out, "--executor", "ray", "--workers", "2"))
    assert result.returncode == 0, result.stderr
    assert out.read_bytes() == local_bytes
    assert len(local_bytes.splitlines()) == 1 + 3 * 2 * 2  # the header and 12 jobs
    timing = [json.loads(line)["job"] for line in (tmp_path / "ray.timing.jsonl").read_text().splitlines()]
    assert timing == [json.loads(line)["job"] for line in local_bytes.splitlines()[1:]]


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_a_killed_ray_run_resumes_to_the_same_bytes(ray_available: None, episodes: Path, local_bytes: bytes,
                                                    tmp_path: Path) -> None:
    out = tmp_path / "killed.jsonl"
    process = subprocess.Popen(_command(episodes, out, "--executor", "ray", "--workers", "2"), cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while _lines(out) < 2 and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        process.send_signal(signal.SIGKILL)
        process.wait()
    finally:
        _end_group(process)
    have = _lines(out) - 1
    assert 1 <= have, "the run was killed before its first result"
    assert local_bytes.startswith(out.read_bytes()), "a killed run must leave a prefix of the final file"
    refused = _run(_command(episodes, out, "--executor", "ray", "--workers", "2"))
    assert refused.returncode == 2 and "--resume" in refused.stderr
    resumed = _run(_command(episodes, out, "--executor", "ray", "--workers", "2", "--resume"))
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_bytes() == local_bytes, f"killed after {have} results"


def test_a_ray_run_and_a_local_run_on_one_file_exclude_each_other(ray_available: None, episodes: Path,
                                                                  tmp_path: Path) -> None:
    """The lock is the same whatever the executor: a second writer gets exit 2 naming the holder's PID."""
    out = tmp_path / "locked.jsonl"
    from hsgon_local.bench.benchmark import ResultsLock

    with ResultsLock(out):
        result = _run(_command(episodes, out, "--executor", "ray"))
    assert result.returncode == 2 and f"PID {os.getpid()}" in result.stderr


@pytest.mark.parametrize(("extra", "word"), [
    (["--ray-address", "10.0.0.1:6379"], "--executor ray"),
    (["--executor", "ray", "--ray-address", "not an address"], "--ray-address"),
    (["--executor", "dask"], "--executor"),
])
def test_bad_executor_options_exit_2_before_work(episodes: Path, tmp_path: Path, extra: list[str], word: str) -> None:
    out = tmp_path / "none.jsonl"
    result = _run(_command(episodes, out, *extra), timeout=120)
    assert result.returncode == 2 and word in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()


