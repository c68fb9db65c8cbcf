"""The committed results files of ``hsgon benchmark run`` read back as the run that made them, with today's code.

A results file's header and each record's own part are the configuration of every job, so the plan of the whole
file can be rebuilt from the file alone (``plan_of``): the configuration from the header, the scene file by name
(from benchmarks/, else a packaged file of that name), the episodes from the committed episode file that holds them.
``tests/bench/test_committed_results.py`` reruns the first scene of every file this way.

``rerun`` remakes a committed file under today's defaults when a change acts in one setting only (the constrained
rule acts only in the constrained setting):

    .venv/bin/python benchmarks/committed_results.py rerun benchmarks/reports/ithor_llm/results.jsonl \\
        --settings constrained --constrained-rule radius [--workers 2]

It reruns every job of the given settings (resumable: the jobs go to ``FILE.rerun.jsonl`` first, with the whole
plan's header and job keys, exactly the lines a full run writes) and keeps each other job's committed outcome,
under its new key, only where the job's configuration differs from the committed one in nothing but fields that
job does not read (``INERT``: ``protocol.constrained_rule`` in the unconstrained setting); any other difference
stops it, naming the field. Then it writes the whole file in job order (gzipped again where it was), and its
timing file likewise (kept jobs keep their committed wall times, so a report's time table mixes the two runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hsgon_local.bench.benchmark import BenchmarkPlan, Job, header_line, plan_jobs, run_benchmark, timing_path
from hsgon_local.bench.provenance import first_difference, flatten, provenance
from hsgon_local.config.run_config import RunConfig
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import EpisodeSpec

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
# Configuration fields a job of a setting never reads: a change there leaves its outcome as it was.
INERT = {"unconstrained": ("config.protocol.constrained_rule",)}


def committed_files() -> list[Path]:
    return sorted(p for p in BENCHMARKS.rglob("results.jsonl*") if p.name in ("results.jsonl", "results.jsonl.gz"))


def read_lines(path: Path) -> list[str]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as handle:
        return handle.read().splitlines(keepends=True)


def _merged(base: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in own.items():
        merged[key] = _merged(merged[key], value) if isinstance(value, dict) and isinstance(merged.get(key), dict) else value
    return merged


def config_of(header: dict[str, Any], record: dict[str, Any]) -> RunConfig:
    """The run configuration of a job: the header's shared part with the record's own (its ranker and setting as
    they were, model threads included); the scene file by name from benchmarks/ (a packaged file by its bare name,
    the built-in set as none)."""
    data = _merged(json.loads(json.dumps(header["config"])), record["config"]["config"])
    scenes = data["environment"]["scenes"]
    if scenes == "<built-in>":
        data["environment"]["scenes"] = None
    elif (BENCHMARKS / scenes).is_file():
        data["environment"]["scenes"] = str(BENCHMARKS / scenes)
    return RunConfig.from_dict(data, recorded=True)


def episodes_of(ids: list[str]) -> list[EpisodeSpec]:
    """The episodes of these ids, from the committed episode file that holds them all."""
    for path in sorted(BENCHMARKS.glob("episodes_*.json")):
        by_id = {e.episode_id: e for e in load_episodes(path)}
        if all(i in by_id for i in ids):
            return [by_id[i] for i in ids]
    raise ValueError(f"no committed episode file holds {ids[:3]}...")


def plan_of(header: dict[str, Any], records: Sequence[dict[str, Any]],
            protocol: dict[str, dict[str, Any]] | None = None) -> BenchmarkPlan:
    """The plan of these records' jobs (each ranker x setting of the records, their episodes in file order).
    ``protocol``: per setting, protocol fields to set in its jobs' configurations (a rerun under another rule)."""
    rankers = list(dict.fromkeys(r["ranker"] for r in records))
    settings = list(dict.fromkeys(r["setting"] for r in records))
    episodes = episodes_of(list(dict.fromkeys(r["episode_id"] for r in records)))
    own = {(r["ranker"], r["setting"]): r for r in records}

    def config(ranker: str, setting: str) -> RunConfig:
        made = config_of(header, own[(ranker, setting)])
        changes = (protocol or {}).get(setting)
        return dataclasses.replace(made, protocol=dataclasses.replace(made.protocol, **changes)) if changes else made

    return plan_jobs(episodes, config, rankers, settings)


def _identity(record: dict[str, Any]) -> tuple[str, str, str]:
    return record["episode_id"], record["setting"], record["ranker"]


def _kept_line(old: dict[str, Any], old_header: dict[str, Any], job: Job) -> str:
    """The committed outcome of a job under its new key, refused unless only fields it does not read changed."""
    was = _merged(old_header, old["config"])  # as recorded (today's defaults may read the old header otherwise)
    now = provenance(job.config)
    inert = INERT.get(job.setting, ())
    changed = [k for k in set(flatten(was)) | set(flatten(now))
               if flatten(was).get(k, "<absent>") != flatten(now).get(k, "<absent>")]
    if any(k not in inert for k in changed):
        field, a, b = first_difference(was, now) or ("?", "?", "?")
        raise SystemExit(f"{job.key}: its configuration changed in {field} ({a!r} -> {b!r}), which a "
                         f"{job.setting} job reads: rerun the {job.setting} setting too")
    outcome = {k: v for k, v in old.items() if k not in ("job", "config_digest", "label", "config")}
    record = {"job": job.key, "config_digest": job.digest, "label": job.config.ranker_label(), "config": job.own,
              **outcome}
    return json.dumps(record, sort_keys=True, allow_nan=False) + "\n"


def rerun(path: Path, settings: Sequence[str], workers: int, rule: str | None = None,
          rankers: Sequence[str] = ()) -> None:
    """Rerun the jobs of ``settings`` (and, whatever their setting, of ``rankers``: a ranker whose code changed)."""
    lines = read_lines(path)
    old_header, records = json.loads(lines[0])["header"], [json.loads(line) for line in lines[1:]]
    plan = plan_of(old_header, records, {s: {"constrained_rule": rule} for s in settings} if rule else None)
    unknown = set(settings) - {job.setting for job in plan.jobs}
    if unknown:
        raise SystemExit(f"--settings: {path} has no {', '.join(sorted(unknown))} jobs")
    fresh = BenchmarkPlan([job for job in plan.jobs if job.setting in settings or job.ranker in rankers], plan.header)
    work = path.with_name("results.rerun.jsonl")
    if fresh.jobs:
        run_benchmark(fresh, work, workers=workers, resume=True)
    rerun_lines = {json.loads(line)["job"]: line for line in (work.read_text().splitlines(keepends=True)[1:]
                                                                if fresh.jobs else [])}
    old_by_identity = {_identity(r): r for r in records}
    old_timing = _timing(timing_path(path.with_suffix("") if path.suffix == ".gz" else path))
    new_timing = _timing(timing_path(work))
    out_lines, out_timing = [header_line(plan)], []
    for job in plan.jobs:
        if job.setting in settings or job.ranker in rankers:
            out_lines.append(rerun_lines[job.key])
            if job.key in new_timing:
                out_timing.append(new_timing[job.key])
            continue
        old = old_by_identity[(job.episode.episode_id, job.setting, job.ranker)]
        out_lines.append(_kept_line(old, old_header, job))
        if old["job"] in old_timing:
            out_timing.append(json.dumps({**json.loads(old_timing[old["job"]]), "job": job.key}, sort_keys=True) + "\n")
    _write(path, "".join(out_lines))
    if old_timing:  # a file committed without its timing stays without
        plain = path.with_suffix("") if path.suffix == ".gz" else path
        timing_path(plain).write_text("".join(out_timing))
    work.unlink(missing_ok=True)
    timing_path(work).unlink(missing_ok=True)
    print(f"{path}: {len(fresh.jobs)} jobs rerun ({', '.join(settings) or 'none'}), "
          f"{len(plan.jobs) - len(fresh.jobs)} kept", file=sys.stderr)


def _timing(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    return {json.loads(line)["job"]: line for line in path.read_text().splitlines(keepends=True) if line.strip()}


def _write(path: Path, text: str) -> None:
    if path.suffix == ".gz":
        with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as handle:
            handle.write(text.encode())
    else:
        path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="action", required=True)
    again = sub.add_parser("rerun", help="rerun the jobs of some settings of a committed results file")
    again.add_argument("results", type=Path)
    again.add_argument("--settings", default="constrained", help="comma list; empty: rerun nothing, rekey every job")
    again.add_argument("--workers", type=int, default=1)
    again.add_argument("--rankers", default="", help="comma list: also rerun these rankers' jobs in every setting")
    again.add_argument("--constrained-rule", choices=("path", "radius"), default=None,
                       help="rerun those settings' jobs under this rule (a header that names none means path)")
    args = parser.parse_args(argv)
    rerun(args.results, [s for s in args.settings.split(",") if s], args.workers, args.constrained_rule,
          [r for r in args.rankers.split(",") if r])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
