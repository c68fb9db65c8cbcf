"""``hsgon benchmark run``: rankers x settings over an episode file, resumable and parallel.

Results go to a JSONL file, one line per (episode, setting, ranker) job, in job order, each line
written whole with one ``write`` and flushed as soon as it and every job before it are done. So a
run killed at any moment leaves a prefix of the final file, ``--resume`` continues after it, and
``--workers N`` gives the same bytes as one worker. Wall times, which differ run to run, go to a
``.timing.jsonl`` file beside it.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from hsgon_local.bench.provenance import digest, first_difference, provenance, split_shared
from hsgon_local.bench.result_records import RESULTS_FORMAT, header_problem, record_problem
from hsgon_local.config.run_config import EnvironmentConfig, RunConfig
from hsgon_local.evaluation.runner import EpisodeSpec
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import read_user_file, write_atomic

RESULTS_LIMIT_BYTES = 512 * 1024 * 1024  # a results file read whole: ~100x the committed 1,900-job iTHOR run (4 MB)


@dataclass(frozen=True)
class Job:
    episode: EpisodeSpec
    config: RunConfig
    digest: str  # of the job's provenance: part of its key, so two configurations never share a key
    own: dict[str, Any]  # the job's provenance less what every job of the run shares (the header)

    @property
    def setting(self) -> str:
        return self.config.protocol.setting

    @property
    def ranker(self) -> str:
        return self.config.ranker_choice

    @property
    def key(self) -> str:
        return f"{self.episode.episode_id}|{self.setting}|{self.ranker}|{self.digest}"


@dataclass(frozen=True)
class BenchmarkPlan:
    jobs: list[Job]
    header: dict[str, Any]  # provenance shared by every job


def check_choice_list(values: Sequence[str], option: str, allowed: Sequence[str]) -> list[str]:
    """A comma list from the command line: not empty, no repeats, every item known."""
    items = [v.strip() for v in values]
    if not items or any(not v for v in items):
        raise UserError(f"{option} needs a comma-separated list without empty items, e.g. {','.join(allowed[:2])}")
    repeated = sorted({v for v in items if items.count(v) > 1})
    if repeated:
        raise UserError(f"{option} lists {', '.join(repeated)} more than once: every job would run twice")
    unknown = [v for v in items if v not in allowed]
    if unknown:
        raise UserError(f"{option}: unknown {', '.join(unknown)}; choose from {', '.join(allowed)}")
    return items


def plan_jobs(episodes: Sequence[EpisodeSpec], make_config: Callable[[str, str], RunConfig] | RunConfig,
              rankers: Sequence[str], settings: Sequence[str]) -> BenchmarkPlan:
    """Episode-major order, so one worker's caches serve a scene's consecutive jobs. ``make_config(ranker,
    setting)`` gives each job's config (or pass one base config). Every job's model and scene files are
    resolved and hashed here, before any work starts."""
    from hsgon_local.config.run_config import RANKER_CHOICES
    from hsgon_local.types.protocol import SETTINGS

    rankers = check_choice_list(rankers, "--rankers", RANKER_CHOICES)
    settings = check_choice_list(settings, "--settings", tuple(SETTINGS))
    if not episodes:
        raise UserError("no episodes to run (the episode file is empty or --limit is 0)")
    if isinstance(make_config, RunConfig):
        base = make_config
        make_config = lambda ranker, setting: base.with_ranker(ranker).with_setting(setting)  # noqa: E731
    configs = {(s, r): make_config(r, s) for s in settings for r in rankers}
    environments = {json.dumps(c.environment.__dict__, sort_keys=True) for c in configs.values()}
    if len(environments) > 1:
        raise UserError("the jobs of one benchmark must share one environment configuration")
    records = {key: provenance(config) for key, config in configs.items()}
    header, owns = split_shared(list(records.values()))
    parts = {key: (digest(record), own) for (key, record), own in zip(records.items(), owns, strict=True)}
    jobs = [Job(e, configs[(s, r)], *parts[(s, r)]) for e in episodes for s in settings for r in rankers]
    return BenchmarkPlan(jobs, header)


class ResultsFileError(UserError, ValueError):
    """A results file with a line that is not a complete result; names the file and the line."""


def read_results(path: Path) -> list[dict[str, Any]]:
    """Every result record of a results JSONL file, checked (the header line is skipped)."""
    return read_results_file(path)[1]


def read_results_file(path: Path, for_report: bool = False) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """(header, records) of a results file; a truncated, corrupt or repeated line, a header of another format or a
    record field of the wrong type or range (``result_records``) is an error naming the file, the line and the field.
    ``for_report``: the header line and every field a report computes from are required too."""
    from hsgon_local.types.files import UserFileError, open_user_file

    if path.is_dir():
        raise ResultsFileError(f"{path} is a directory, not a results file (give the .jsonl file)")
    header = None
    records = []
    seen: dict[str, int] = {}
    try:
        handle = open_user_file(path, RESULTS_LIMIT_BYTES, "results file")
    except UserFileError as exc:
        raise ResultsFileError(str(exc)) from None
    with handle:
        read = 0
        for number, raw in enumerate(handle, start=1):
            read += len(raw)
            if read > RESULTS_LIMIT_BYTES:  # it grew while we read
                raise ResultsFileError(f"{path}: over the {RESULTS_LIMIT_BYTES >> 20} MiB a results file may hold")
            text = raw.decode("utf-8", errors="replace")
            if not text.endswith("\n"):
                raise ResultsFileError(f"{path}: line {number} is truncated (no newline at the end): {text[:80]!r}")
            try:
                record = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ResultsFileError(f"{path}: line {number} is not valid JSON ({exc.msg}): {text[:80]!r}") from exc
            if number == 1 and isinstance(record, dict) and "format" in record and "job" not in record:
                problem = header_problem(record)
                if problem is not None:
                    raise ResultsFileError(f"{path}: line 1 {problem}")
                header = record
                continue
            if number == 1 and for_report:
                raise ResultsFileError(f"{path}: line 1 is not a header line ({{\"format\": \"{RESULTS_FORMAT}\", ...}}): "
                                       "not a results file of `hsgon benchmark run`, or its start was cut off")
            if not isinstance(record, dict) or "job" not in record or "success" not in record:
                raise ResultsFileError(f"{path}: line {number} is not a result record: {text[:80]!r}")
            problem = record_problem(record, for_report)
            if problem is not None:
                raise ResultsFileError(f"{path}: line {number}: {problem}")
            if record["job"] in seen:
                raise ResultsFileError(f"{path}: line {number} repeats job {record['job']!r} of line {seen[record['job']]} "
                                       "(two runs wrote to one file?); remove the duplicates before reporting")
            seen[record["job"]] = number
            records.append(record)
    return header, records


def timing_path(results: Path) -> Path:
    return results.with_name(results.name.removesuffix(".jsonl") + ".timing.jsonl")


def read_timing_file(results: Path) -> dict[str, dict[str, Any]]:
    """Job key -> its line of the ``.timing.jsonl`` beside a results file (``seconds``, per-stage ``timing``).

    Wall times are best effort; the results are what must be whole. So an absent file gives nothing, and a line
    that is torn, not JSON or not a timing entry (a job key, finite seconds, each stage a table with finite
    seconds) is skipped, not refused."""
    from hsgon_local.types.files import UserFileError, read_user_file

    path = timing_path(Path(results))
    if not path.is_file():
        return {}
    try:
        text = read_user_file(path, RESULTS_LIMIT_BYTES, "timing file").decode("utf-8", errors="replace")
    except UserFileError:
        return {}  # best effort: an odd timing file only loses the timing table
    entries: dict[str, dict[str, Any]] = {}
    for raw in text.splitlines():
        try:
            entry = json.loads(raw)
        except json.JSONDecodeError:
            continue  # a torn last line of a killed run
        if _is_timing_entry(entry):
            entries[entry["job"]] = entry
    return entries


def _is_timing_entry(entry: Any) -> bool:
    def seconds(value: Any) -> bool:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

    if not isinstance(entry, dict) or not isinstance(entry.get("job"), str) or not seconds(entry.get("seconds")):
        return False
    stages = entry.get("timing")
    return isinstance(stages, dict) and all(isinstance(v, dict) and seconds(v.get("seconds")) for v in stages.values())


def mean_stage_seconds(entries: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Seconds per stage (all but the whole ``episode``) summed over timing entries, over their number."""
    stages: dict[str, float] = {}
    for entry in entries:
        for stage, values in entry["timing"].items():
            if stage != "episode":
                stages[stage] = stages.get(stage, 0.0) + float(values["seconds"])
    return {stage: total / len(entries) for stage, total in stages.items()} if entries else {}


# ---------------------------------------------------------------- the worker side


class _Worker:
    """One process's world: the environment, text encoders, backends and caches, built once. ``share_work=False``
    turns off what jobs share (rendered frames, perception, scans), which changes nothing but wall time."""

    def __init__(self, environment: EnvironmentConfig, share_work: bool = True) -> None:
        from hsgon_local.evaluation.runs import make_environment

        self.env = make_environment(environment, share_frames=share_work)
        self.share_work = share_work
        self.encoders: dict[str, Any] = {}
        self.backends: dict[str, Any] = {}
        self.caches: dict[str, Any] = {}

    def backend(self, job: Job) -> Any:
        from hsgon_local.agent.assembly import make_backend
        from hsgon_local.config.adapter_registry import BuildContext

        if job.digest not in self.backends:
            key = json.dumps(job.config.text_encoder.to_dict(), sort_keys=True)
            if key not in self.encoders:  # one encoder (and its cache) serves every ranker of the worker
                self.encoders[key] = job.config.text_encoder.build(BuildContext(seed=job.config.seed))
            self.backends[job.digest] = make_backend(job.config, text_encoder=self.encoders[key])
        return self.backends[job.digest]

    def perception_cache(self, job: Job) -> Any:
        """The cache of the job's scene and perception configuration (``agent.perception_cache``), or None where
        perception isn't deterministic or the run shares no work. One scene at a time bounds memory."""
        from hsgon_local.agent.perception_cache import PerceptionCache
        from hsgon_local.evaluation.runs import perception_is_deterministic

        if not self.share_work or not perception_is_deterministic(job.config):
            return None
        roles = (job.config.detector, job.config.lvlm, job.config.segmenter)
        key = json.dumps([job.episode.scene, *(role.to_dict() for role in roles)], sort_keys=True)
        if key not in self.caches:
            scene = job.episode.scene
            self.caches = {k: v for k, v in self.caches.items() if json.loads(k)[0] == scene}
            self.caches[key] = PerceptionCache()
        return self.caches[key]

    def run(self, job: Job) -> tuple[str, str]:
        from hsgon_local.evaluation.runs import run_configured_episode

        backend = self.backend(job)
        result = run_configured_episode(self.env, backend, job.episode, cache=self.perception_cache(job))
        record = {"job": job.key, "config_digest": job.digest, "label": job.config.ranker_label(), "config": job.own,
                  **result.to_json(with_timing=False)}
        timing = {"job": job.key, "seconds": round(result.seconds, 6), "timing": result.timing}
        return json.dumps(record, sort_keys=True, allow_nan=False) + "\n", json.dumps(timing, sort_keys=True) + "\n"


_WORKER: _Worker | None = None


def _init_worker(environment: EnvironmentConfig, share_work: bool = True) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = _Worker(environment, share_work)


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


EXECUTORS = ("local", "ray")
RAY_CONNECT_TIMEOUT_S = 15.0  # how long a --ray-address may take to accept a connection before the run is refused
_RAY_ADDRESS = re.compile(r"(ray://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})")


class RayAddressError(UserError):
    """A --ray-address of the wrong form, or one where no Ray cluster answers."""


class RayStartError(RuntimeError):
    """Ray could not start its local cluster (not the user's input: the machine or the installation)."""


def check_ray_address(address: str | None, connect: bool = False, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> str | None:
    """``--ray-address``: None (a local cluster), ``auto`` (the cluster ``ray start`` left on this machine), HOST:PORT
    or ray://HOST:PORT (Ray Client, the ``ray-client`` extra) with a port 1..65535. With ``connect``, the address must
    answer as a gRPC server (Ray's GCS and its client server both are) within ``timeout_s``: Ray itself retries a
    dead address, or one where something else listens, for minutes or for ever. Errors name the address."""
    if address is None:
        return None
    match = _RAY_ADDRESS.fullmatch(address)
    if address != "auto" and (match is None or not 1 <= int(match[3]) <= 65535):
        raise RayAddressError(f"--ray-address must be auto, HOST:PORT or ray://HOST:PORT with a port 1..65535, got "
                              f"{address[:80]!r}")
    if match is not None and match[1]:
        import importlib.util

        if importlib.util.find_spec("grpc") is None:  # what ray[client] adds to Ray
            from hsgon_local.types.errors import missing_extra

            raise missing_extra("ray[client]", "ray-client", f"--ray-address {address[:80]}")
    if not connect:
        return address
    host, port = _running_cluster() if match is None else (match[2].strip("[]"), int(match[3]))
    try:
        speaks_grpc = _answers_http2(host, port, timeout_s)
    except TimeoutError:
        raise RayAddressError(f"--ray-address {address}: {host}:{port} did not answer within {timeout_s:.0f} s; is the "
                              "Ray head running and reachable from here?") from None
    except OSError as exc:
        raise RayAddressError(f"--ray-address {address}: can't connect to {host}:{port} ({exc.strerror or exc}); start "
                              "the cluster (`ray start --head`), or leave out --ray-address for a local one") from None
    if not speaks_grpc:
        raise RayAddressError(f"--ray-address {address}: something listens at {host}:{port}, but it is not a Ray cluster "
                              "(no gRPC answer); give the head's GCS port (6379 by default) or its ray:// client port")
    return address


def _answers_http2(host: str, port: int, timeout_s: float) -> bool:
    """Whether the server at host:port answers an HTTP/2 connection preface with its SETTINGS frame, as every gRPC
    server must (a TLS-only cluster, $RAY_USE_TLS, is only checked for a connection)."""
    import socket

    deadline = time.monotonic() + timeout_s
    with socket.create_connection((host, port), timeout=timeout_s) as connection:
        if os.environ.get("RAY_USE_TLS", "0") not in ("", "0"):
            return True
        connection.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
        head = b""
        while len(head) < 9:
            connection.settimeout(max(0.001, deadline - time.monotonic()))
            chunk = connection.recv(9 - len(head))
            if not chunk:
                break
            head += chunk
    return len(head) == 9 and head[3] == 4  # frame type 4: SETTINGS


def _running_cluster() -> tuple[str, int]:
    """``auto``: the address in $RAY_ADDRESS or the one the last ``ray start`` on this machine recorded."""
    try:
        from ray._private.services import canonicalize_bootstrap_address  # Ray's own lookup for "auto"

        found = canonicalize_bootstrap_address("auto")
    except ImportError:
        from hsgon_local.types.errors import missing_extra

        raise missing_extra("ray", "ray", "--executor ray") from None
    except Exception:  # noqa: BLE001 - Ray says "no running instance" in several ways
        found = None
    if not found:
        raise RayAddressError("--ray-address auto: no Ray cluster is running on this machine ($RAY_ADDRESS is unset and "
                              "`ray start` recorded none); start one with `ray start --head`, or leave out --ray-address")
    host, _, port = found.rpartition(":")
    return host.strip("[]"), int(port)


_RAY_WORKER_ENVIRONMENT: list[tuple[EnvironmentConfig, bool]] = []  # what this Ray worker's world was built for


def _ray_scene(environment: EnvironmentConfig, jobs: list[Job], share_work: bool = True) -> list[tuple[str, str]]:
    """A Ray task: one scene's jobs in a Ray worker process, whose world is built once and kept."""
    if _WORKER is None or _RAY_WORKER_ENVIRONMENT != [(environment, share_work)]:
        _init_worker(environment, share_work)
        _RAY_WORKER_ENVIRONMENT[:] = [(environment, share_work)]
    for job in {job.digest: job for job in jobs}.values():
        _check_same_files(job)
    return _run_scene(jobs)


def _check_same_files(job: Job) -> None:
    """A Ray node must run a job with the model and scene files the driver hashed (same sha256), or its
    results would carry a configuration digest they were not made with."""
    import socket

    if digest(provenance(job.config)) != job.digest:
        raise ResultsWriteError(f"Ray node {socket.gethostname()} has other model or scene files than the driver for "
                                f"job {job.key}: install the same files (same sha256) on every node")


def _ray_results(groups: list[list[Job]], environment: EnvironmentConfig, workers: int,
                 address: str | None, share_work: bool = True) -> Iterator[tuple[str, str]]:
    """Result lines in job order from Ray tasks, one per scene; a scene's lines are yielded when it and every
    scene before it are done (as the local pool does). Pending tasks are cancelled when the run stops."""
    from hsgon_local.types.errors import import_extra

    ray = import_extra("ray", "ray", "--executor ray")
    started_here = not ray.is_initialized()
    if started_here:  # a cluster address, or a local one sized by --workers (every core when not given)
        options = {"address": address} if address else {"num_cpus": workers if workers > 1 else os.cpu_count()}
        try:
            ray.init(**options, include_dashboard=False, log_to_driver=False, configure_logging=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        except (OSError, ValueError, RuntimeError) as exc:  # ConnectionError and TimeoutError are OSErrors
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
            if address:
                raise RayAddressError(f"--ray-address {address}: Ray could not connect ({reason})") from None
            raise RayStartError(f"Ray could not start a local cluster ({reason})") from None
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_scene)
    refs = [task.remote(environment, group, share_work) for group in groups]
    done = 0
    try:
        for ref in refs:
            lines = ray.get(ref)
            done += 1
            yield from lines
    finally:
        for ref in refs[done:]:  # a stopped run: the scenes not yet collected (never a finished task: Ray aborts)
            ray.cancel(ref)
        if started_here:
            ray.shutdown()


def _results_in_order(jobs: Sequence[Job], environment: EnvironmentConfig, workers: int, executor: str = "local",
                      ray_address: str | None = None, share_work: bool = True) -> Iterator[tuple[str, str]]:
    """Result lines in job order. One worker yields each job as it ends; several yield a scene's
    jobs when that scene (and every scene before it) is done; Ray tasks take one scene each."""
    if executor == "ray":
        yield from _ray_results(_scene_groups(jobs), environment, workers, ray_address, share_work)
        return
    if workers <= 1:
        _init_worker(environment, share_work)
        for job in jobs:
            yield _run_job(job)
        return
    with get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(environment, share_work)) as pool:
        for lines in pool.imap(_run_scene, _scene_groups(jobs), chunksize=1):
            yield from lines


def header_line(plan: BenchmarkPlan) -> str:
    return json.dumps({"format": RESULTS_FORMAT, "header": plan.header}, sort_keys=True, allow_nan=False) + "\n"


def pending_jobs(plan: BenchmarkPlan, out: Path, resume: bool) -> list[Job]:
    """The jobs still to run; the output so far must be this run's header and exactly its first jobs.

    An empty file, or (without ``--resume``) one holding only a header line, holds no result to protect: every
    job is pending and the run starts it afresh."""
    jobs = plan.jobs
    if not out.exists() or out.stat().st_size == 0:
        return list(jobs)
    if not resume:
        if _header_only(out):
            return list(jobs)
        raise ResultsFileError(f"{out} already holds results: pass --resume to continue it, or choose another --out")
    header, done = read_results_file(out)
    if header is None or header.get("format") != RESULTS_FORMAT:
        raise ResultsFileError(f"--resume: {out} was written by another results format "
                               f"({(header or {}).get('format', 'hsgon_results/v1, no header')}); start a new --out")
    difference = first_difference(header.get("header", {}), plan.header)
    if difference is not None:
        raise ResultsFileError(_changed(out, *difference))
    for number, (record, job) in enumerate(zip(done, jobs, strict=False), start=2):
        if record.get("config") != job.own:
            field, old, new = first_difference(record.get("config") or {}, job.own) or ("config", "?", "?")
            raise ResultsFileError(_changed(out, field, old, new, f" (line {number})"))
        if record["job"] != job.key:
            raise ResultsFileError(
                f"{out}: line {number} is job {record['job']!r}, but this run's job {number - 1} is {job.key!r}: "
                "the episodes, rankers or settings differ from the run that wrote it"
            )
    if len(done) > len(jobs):
        raise ResultsFileError(f"{out} holds {len(done)} results, more than this run's {len(jobs)} jobs")
    _trim_timing(timing_path(out), {r["job"] for r in done})
    return list(jobs[len(done):])


def _header_only(path: Path) -> bool:
    """Whether a results file is one whole header line and nothing else (a run that stopped before its first job)."""
    with open(path, "rb") as handle:
        head = handle.read(1_000_001)
    if len(head) > 1_000_000 or head.count(b"\n") != 1 or not head.endswith(b"\n"):
        return False
    try:
        record = json.loads(head)
    except ValueError:
        return False
    return isinstance(record, dict) and str(record.get("format", "")).startswith("hsgon_results/") and "job" not in record


def _changed(out: Path, field: str, old: Any, new: Any, where: str = "") -> str:
    if field.endswith("protocol.map"):  # recorded only when not the default: absent means given
        old, new = ("given" if v == "<absent>" else v for v in (old, new))
        field += " (--map)"
    if field.endswith("protocol.constrained_rule"):  # recorded only when radius: absent means path
        old, new = ("path" if v == "<absent>" else v for v in (old, new))
        field += " (--constrained-rule)"
    return (f"--resume: {out}{where} was made with a different configuration: {field} was {old!r}, this run has "
            f"{new!r}; resume with the same options, or choose another --out")


def _trim_timing(path: Path, keep: set[str]) -> None:
    """Timing lines are best effort: keep those of finished jobs, drop a torn last line."""
    if not path.exists():
        return
    lines = []
    text = read_user_file(path, RESULTS_LIMIT_BYTES, "timing file").decode("utf-8", errors="replace")
    for raw in text.splitlines(keepends=True):
        try:
            if raw.endswith("\n") and json.loads(raw).get("job") in keep:
                lines.append(raw)
        except (json.JSONDecodeError, AttributeError):
            continue
    write_atomic(path, "".join(lines))


class ResultsLockedError(UserError):
    """Another process is writing the same results file."""


class ResultsLock:
    """An exclusive ``flock`` on the results file itself, so every name of that file (the one given, a symlink, a
    hard link) meets the same lock; the kernel releases it when the holder dies, so a killed run leaves none.

    The holder's PID is recorded beside the file (``FILE.lock``, FILE with symlinks resolved) for the refusal to
    name; a second writer that reaches the file by another name finds the holder in ``/proc/locks`` instead.
    ``fd`` is the file, open for appending. A file this lock created and that is still empty when it is released
    (a run that failed before its first result) is removed."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.record = Path(os.path.realpath(out) + ".lock")
        self.fd: int | None = None
        self.created = False

    def __enter__(self) -> ResultsLock:
        import fcntl

        for _ in range(10):  # the file may be replaced between our open and our lock: lock the one that is there
            fd, created = _open_results(self.out)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _holder(fd, self.record)
                os.close(fd)
                raise ResultsLockedError(f"{self.out} is being written by another hsgon process (PID {holder}); wait "
                                         "for it, or choose another --out") from None
            if _names_this_file(self.out, fd):
                break
            os.close(fd)
        else:
            raise ResultsWriteError(f"{self.out} keeps being replaced by another process; choose another --out")
        self.fd, self.created = fd, created
        info = os.fstat(fd)
        try:  # best effort: the record only helps the refusal name the holder
            write_atomic(self.record, f"{os.getpid()} {info.st_dev}:{info.st_ino}\n")
        except OSError:
            pass
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is None:
            return
        if self.created and os.fstat(self.fd).st_size == 0:
            self.out.unlink(missing_ok=True)  # still locked: nobody else can have started writing it
        if _recorded_pid(self.record, os.fstat(self.fd)) == str(os.getpid()):
            self.record.unlink(missing_ok=True)
        os.close(self.fd)
        self.fd = None


def _open_results(out: Path) -> tuple[int, bool]:
    """The results file open for appending (created if absent), and whether this call created it."""
    import stat

    try:
        return os.open(out, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o644), True
    except FileExistsError:
        pass
    fd = os.open(out, os.O_RDWR | os.O_APPEND | os.O_NONBLOCK)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ResultsFileError(f"--out {out} is not a regular file; give a results file name")
    return fd, False


def _names_this_file(out: Path, fd: int) -> bool:
    try:
        named, held = os.stat(out), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (named.st_dev, named.st_ino) == (held.st_dev, held.st_ino)


def _recorded_pid(record: Path, held: os.stat_result) -> str | None:
    """The PID in a lock record, if the record is about this very file (device and inode)."""
    try:
        pid, _, key = read_user_file(record, 100, "lock record").decode("utf-8").strip().partition(" ")
    except (UserError, UnicodeDecodeError):
        return None
    return pid if pid.isdigit() and key == f"{held.st_dev}:{held.st_ino}" else None


def _holder(fd: int, record: Path) -> str:
    """Who holds the flock on the open file ``fd``: the record beside it, else the kernel's lock table."""
    held = os.fstat(fd)
    pid = _recorded_pid(record, held)
    if pid is not None:
        return pid
    key = f"{os.major(held.st_dev):02x}:{os.minor(held.st_dev):02x}:{held.st_ino}"
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as table:
            for line in table:
                fields = line.split()
                if "->" not in fields and len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == key:
                    return fields[4]
    except OSError:
        pass
    return "unknown"


class ResultsWriteError(RuntimeError):
    """A result line could not be written (disk full, file too large); the file was cut back to whole lines."""


def append_whole_line(fd: int, data: bytes, path: Path) -> None:
    """Write one line completely (looping on short writes); on failure cut the file back to its last
    whole line, so ``--resume`` can continue it, and raise ``ResultsWriteError`` saying so."""
    start = os.lseek(fd, 0, os.SEEK_END)
    written = 0
    try:
        while written < len(data):
            n = os.write(fd, data[written:])
            if n <= 0:
                raise OSError(errno.ENOSPC, "no progress writing")
            written += n
    except OSError as exc:
        os.ftruncate(fd, start)
        reason = exc.strerror or str(exc)
        raise ResultsWriteError(f"could not write to {path} ({reason}); it was cut back to its last whole line "
                                f"({start} bytes kept): free space, then run again with --resume") from None


def check_results_paths(out: Path) -> None:
    """Before any work: the results file and its wall-times file beside it must be files we can write."""
    if out.is_dir():
        raise ResultsFileError(f"--out {out} is a directory; give a results file name inside it")
    timing = timing_path(out)
    if timing.exists() and not timing.is_file():
        kind = "a directory" if timing.is_dir() else "not a regular file"
        raise ResultsFileError(f"{timing}, where --out {out} keeps its wall times, is {kind}: move it away or choose "
                               "another --out")


def run_benchmark(
    plan: BenchmarkPlan,
    out: Path,
    workers: int = 1,
    resume: bool = False,
    progress: Callable[[int, int, float], None] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    share_work: bool = True,
) -> int:
    """Run the pending jobs, appending each result line as soon as it is in order; returns how many ran.
    ``executor="ray"`` runs each scene's jobs as a Ray task (a local cluster, or the one at ``ray_address``).
    ``share_work=False`` renders and perceives every job afresh: the same bytes, slower (a check of the caches)."""
    if executor not in EXECUTORS:
        raise UserError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "ray":
        ray_address = check_ray_address(ray_address, connect=True)
    elif ray_address is not None:
        raise UserError("--ray-address needs --executor ray")
    check_results_paths(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with ResultsLock(out) as lock:
        assert lock.fd is not None
        todo = pending_jobs(plan, out, resume)
        if not todo:
            return 0  # a finished run resumed: nothing to build workers for
        finished = len(plan.jobs) - len(todo)
        # A fresh file gets its header with its first result, in one write: a run that fails before its first
        # job (a Ray cluster that won't start, a model that won't load) leaves no header-only file behind.
        header = header_line(plan).encode() if finished == 0 else b""
        if finished == 0:
            os.ftruncate(lock.fd, 0)  # empty, or a header line and no result
        started = time.perf_counter()
        timing_fd: int | None = None
        try:
            lines = _results_in_order(todo, plan.jobs[0].config.environment, min(workers, len(_scene_groups(todo))),
                                      executor, ray_address, share_work)
            for record, timing in lines:
                append_whole_line(lock.fd, header + record.encode(), out)  # a kill leaves whole lines only
                header = b""
                timing_fd = _append_timing(timing_fd, timing, out)
                finished += 1
                if progress:
                    progress(finished, len(plan.jobs), time.perf_counter() - started)
        finally:
            if timing_fd is not None:
                os.close(timing_fd)
        return len(todo)


def _append_timing(fd: int | None, line: str, out: Path) -> int | None:
    """Wall times are best effort (results are what must be whole): a timing line that can't be written is dropped."""
    try:
        if fd is None:
            fd = os.open(timing_path(out), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        append_whole_line(fd, line.encode(), timing_path(out))
    except (OSError, ResultsWriteError):
        pass
    return fd


def progress_bar(stream: Any = None) -> Callable[[int, int, float], None]:
    """A one-line progress bar with rate and ETA (a line per 5 % when not on a terminal)."""
    stream = stream or sys.stderr  # looked up now, not at import: a test or a daemon may have replaced it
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
