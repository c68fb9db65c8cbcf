"""``hsgon benchmark run``: rankers x settings over an episode file, resumable and parallel.

Results go to a JSONL file, one line per (episode, setting, ranker) job, in job order, each line
written whole with one ``write`` and flushed as soon as it and every job before it are done. So a
run killed at any moment leaves a prefix of the final file, ``--resume`` continues after it, and
``--workers N`` gives the same bytes as one worker. Wall times, which differ run to run, go to a
``.timing.jsonl`` file beside it.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from hsgon_local.evaluation import SETTINGS, EpisodeSpec

RESULTS_FORMAT = "hsgon_results/v1"


@dataclass(frozen=True)
class Job:
    episode: EpisodeSpec
    setting: str
    ranker: str

    @property
    def key(self) -> str:
        return f"{self.episode.episode_id}|{self.setting}|{self.ranker}"


def plan_jobs(episodes: Sequence[EpisodeSpec], rankers: Sequence[str], settings: Sequence[str]) -> list[Job]:
    """Episode-major order, so one worker's caches serve a scene's consecutive jobs."""
    for setting in settings:
        if setting not in SETTINGS:
            raise LookupError(f"unknown setting {setting!r}; choose from {', '.join(SETTINGS)}")
    return [Job(e, s, r) for e in episodes for s in settings for r in rankers]


class ResultsFileError(ValueError):
    """A results file with a line that is not a complete result; names the file and the line."""


def read_results(path: Path) -> list[dict[str, Any]]:
    """Every line of a results JSONL file, checked: a truncated or corrupt line is an error naming it."""
    records = []
    with open(path, "rb") as handle:
        for number, raw in enumerate(handle, start=1):
            text = raw.decode("utf-8", errors="replace")
            if not text.endswith("\n"):
                raise ResultsFileError(f"{path}: line {number} is truncated (no newline at the end): {text[:80]!r}")
            try:
                record = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ResultsFileError(f"{path}: line {number} is not valid JSON ({exc.msg}): {text[:80]!r}") from exc
            if not isinstance(record, dict) or "job" not in record or "success" not in record:
                raise ResultsFileError(f"{path}: line {number} is not a result record: {text[:80]!r}")
            records.append(record)
    return records


def timing_path(results: Path) -> Path:
    return results.with_name(results.name.removesuffix(".jsonl") + ".timing.jsonl")


# ---------------------------------------------------------------- the worker side


@dataclass(frozen=True)
class RunConfig:
    """Everything a worker needs to rebuild the world and the backend in its own process."""

    scenes_path: str | None
    backend: str = "local"
    perception: str = "oracle"
    llm_model: str | None = None
    llm_threads: int = 1
    base_url: str | None = None
    cache_dir: str | None = None


class _Worker:
    """One process's world: scenes, environment, text encoder, rankers and caches, built once."""

    def __init__(self, config: RunConfig) -> None:
        from hsgon_local.backends import make_adapter
        from hsgon_local.envs.offline import OfflineEnvironment
        from hsgon_local.scenes import load_scenes

        self.config = config
        self.env = OfflineEnvironment(load_scenes(config.scenes_path))
        self.encoder = make_adapter("minilm")
        self.backends: dict[str, Any] = {}
        self.caches: dict[str, Any] = {}

    def backend(self, ranker: str) -> Any:
        from hsgon_local.backends import BackendOptions, make_backend

        if ranker not in self.backends:
            options = BackendOptions(llm_model=self.config.llm_model, llm_threads=self.config.llm_threads,
                                     base_url=self.config.base_url, cache_dir=self.config.cache_dir)
            self.backends[ranker] = make_backend(self.config.backend, ranker, self.config.perception, options,
                                                 text_encoder=self.encoder)
        return self.backends[ranker]

    def run(self, job: Job) -> tuple[str, str]:
        from hsgon_local.evaluation import run_episode
        from hsgon_local.navigation import HSGONAgent, PerceptionCache

        backend = self.backend(job.ranker)
        if job.episode.scene not in self.caches:
            self.caches = {job.episode.scene: PerceptionCache()}  # one scene at a time bounds memory
        cache = self.caches[job.episode.scene] if self.config.perception == "oracle" else None
        agent = HSGONAgent(backend.perception, backend.ranker, cache=cache)
        result = run_episode(self.env, agent, job.episode, SETTINGS[job.setting])
        record = {"job": job.key, **result.to_json(with_timing=False)}
        timing = {"job": job.key, "seconds": round(result.seconds, 6), "timing": result.timing}
        return json.dumps(record, sort_keys=True) + "\n", json.dumps(timing, sort_keys=True) + "\n"


_WORKER: _Worker | None = None


def _init_worker(config: RunConfig) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = _Worker(config)


def _run_job(job: Job) -> tuple[str, str]:
    assert _WORKER is not None
    return _WORKER.run(job)


def _run_scene(jobs: list[Job]) -> list[tuple[str, str]]:
    return [_run_job(job) for job in jobs]


# ---------------------------------------------------------------- the driver


def _scene_groups(jobs: Sequence[Job]) -> list[list[Job]]:
    """Consecutive jobs of one scene: a worker takes a whole scene so its frame and perception
    caches serve every job there (splitting a scene between workers renders it twice)."""
    groups: list[list[Job]] = []
    for job in jobs:
        if groups and groups[-1][0].episode.scene == job.episode.scene:
            groups[-1].append(job)
        else:
            groups.append([job])
    return groups


def _results_in_order(jobs: Sequence[Job], config: RunConfig, workers: int) -> Iterator[tuple[str, str]]:
    """Result lines in job order. One worker yields each job as it ends; several yield a scene's
    jobs when that scene (and every scene before it) is done."""
    if workers <= 1:
        _init_worker(config)
        for job in jobs:
            yield _run_job(job)
        return
    with get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(config,)) as pool:
        for lines in pool.imap(_run_scene, _scene_groups(jobs), chunksize=1):
            yield from lines


def pending_jobs(jobs: Sequence[Job], out: Path, resume: bool) -> list[Job]:
    """The jobs still to run; the output so far must be exactly the first of them, in order."""
    if not out.exists() or out.stat().st_size == 0:
        return list(jobs)
    if not resume:
        raise ResultsFileError(f"{out} already holds results: pass --resume to continue it, or choose another --out")
    done = read_results(out)
    for number, (record, job) in enumerate(zip(done, jobs, strict=False), start=1):
        if record["job"] != job.key:
            raise ResultsFileError(
                f"{out}: line {number} is job {record['job']!r}, but this run's job {number} is {job.key!r}: "
                "the episodes, rankers or settings differ from the run that wrote it"
            )
    if len(done) > len(jobs):
        raise ResultsFileError(f"{out} holds {len(done)} results, more than this run's {len(jobs)} jobs")
    _trim_timing(timing_path(out), {r["job"] for r in done})
    return list(jobs[len(done):])


def _trim_timing(path: Path, keep: set[str]) -> None:
    """Timing lines are best effort: keep those of finished jobs, drop a torn last line."""
    if not path.exists():
        return
    lines = []
    for raw in path.read_text(errors="replace").splitlines(keepends=True):
        try:
            if raw.endswith("\n") and json.loads(raw).get("job") in keep:
                lines.append(raw)
        except json.JSONDecodeError:
            continue
    path.write_text("".join(lines))


def run_benchmark(
    jobs: Sequence[Job],
    out: Path,
    config: RunConfig,
    workers: int = 1,
    resume: bool = False,
    progress: Callable[[int, int, float], None] | None = None,
) -> int:
    """Run the pending jobs, appending each result line as soon as it is in order; returns how many ran."""
    todo = pending_jobs(jobs, out, resume)
    if not todo:
        return 0  # a finished run resumed: nothing to build workers for
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results_fd = os.open(out, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    timing_fd = os.open(timing_path(out), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    finished = len(jobs) - len(todo)
    try:
        for record, timing in _results_in_order(todo, config, workers):
            os.write(results_fd, record.encode())  # one write per line: a kill leaves whole lines only
            os.write(timing_fd, timing.encode())
            finished += 1
            if progress:
                progress(finished, len(jobs), time.perf_counter() - started)
    finally:
        os.close(results_fd)
        os.close(timing_fd)
    return len(todo)


def progress_bar(stream: Any = sys.stderr) -> Callable[[int, int, float], None]:
    """A one-line progress bar with rate and ETA (a line per 5 % when not on a terminal)."""
    state: dict[str, int] = {"last": -1}

    def show(done: int, total: int, elapsed: float) -> None:
        fraction = done / max(1, total)
        tty = stream.isatty()
        first = state.setdefault("first", done - 1)  # results already on disk before this run
        if not tty and int(fraction * 20) == state["last"] and done != total:
            return
        state["last"] = int(fraction * 20)
        eta = elapsed / max(1, done - first) * (total - done)
        bar = "#" * int(fraction * 30)
        line = f"[{bar:<30}] {done}/{total} episodes, {elapsed:.0f} s elapsed, ETA {eta:.0f} s"
        stream.write(("\r" + line) if tty else line + "\n")
        if tty and done == total:
            stream.write("\n")
        stream.flush()

    return show
