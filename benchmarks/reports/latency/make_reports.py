"""The latency figures of issue 15: ``hsgon bench latency`` for the local and the openai backends at --cpus 2,
the episode cost model beside the paper's 73.32 s, and benchmark throughput with the local and Ray executors.

The local backend runs the models preset (CenterNet ONNX detector, the support-surface namer as LVLM, the
depth-plane segmenter), MiniLM and the SmolLM2-135M ranker. The openai backend (simulator boxes, GPT-4o as
LVLM and ranker) talks to a loopback fake OpenAI server (``tests/adapters/fake_openai_server.py``) that
answers at once: its figures are our client's own cost (request building, PNG and base64 encoding of the
frame, HTTP on 127.0.0.1, parsing), not GPT-4o's; the cost model prices GPT-4o with the paper's latencies.

    .venv/bin/python benchmarks/reports/latency/make_reports.py [--repeat 10] [--skip-throughput]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
OUT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from tests.adapters.fake_openai_server import FakeOpenAIServer, reply  # noqa: E402

RESULTS = ROOT / "benchmarks" / "reports" / "ithor_llm" / "results.jsonl"
EPISODES = ROOT / "benchmarks" / "episodes_ithor_v1.json"


def answer(body: dict):
    """A valid answer to whatever our adapters ask: the ranking schema's keys, numbered names, or one name."""
    schema = ((body.get("response_format") or {}).get("json_schema") or {}).get("schema") or {}
    properties = schema.get("properties", {})
    if "ranking" in properties:
        return reply(json.dumps({"ranking": properties["ranking"]["items"]["enum"]}))
    if properties:
        return reply(json.dumps({key: "countertop" for key in properties}))
    return reply("countertop")


def hsgon(*args: str, env: dict | None = None) -> None:
    command = [sys.executable, "-m", "hsgon_local", *args]
    print("$", " ".join(command[2:]), file=sys.stderr, flush=True)
    subprocess.run(command, cwd=ROOT, check=True, env=env, stdout=subprocess.DEVNULL)


def latency(repeat: int) -> None:
    common = ["bench", "latency", "--cpus", "2", "--repeat", str(repeat), "--out", str(OUT.relative_to(ROOT))]
    hsgon(*common, "--name", "local", "--backend", "local", "--perception", "models", "--ranker", "llm")
    with FakeOpenAIServer() as server:
        server.responder = answer
        env = {**os.environ, "OPENAI_API_KEY": "fake-key-for-the-loopback-server"}
        hsgon(*common, "--name", "openai", "--backend", "openai", "--perception", "oracle-boxes", "--ranker", "llm",
              "--base-url", server.base_url, env=env)


def cost() -> None:
    hsgon("bench", "cost", str(RESULTS.relative_to(ROOT)), str((OUT / "local.json").relative_to(ROOT)),
          str((OUT / "openai.json").relative_to(ROOT)), "--out", str(OUT.relative_to(ROOT)))


def throughput(episodes: int) -> None:
    """Episodes per second of one small benchmark with each executor, on this machine (byte-identical files)."""
    import tempfile

    content = json.loads(EPISODES.read_text())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        subset = Path(tmp) / "episodes.json"
        subset.write_text(json.dumps({**content, "episodes": content["episodes"][:episodes]}))
        outputs = {}
        for name, extra in (("local, 1 worker", []), ("local, 2 workers", ["--workers", "2"]),
                            ("ray, local cluster of 2 CPUs", ["--executor", "ray", "--workers", "2"])):
            out = Path(tmp) / f"{len(outputs)}.jsonl"
            command = [sys.executable, "-m", "hsgon_local", "benchmark", "run", "--episodes", str(subset), "--out",
                       str(out), "--rankers", "semantic,random", *extra]
            started = time.perf_counter()
            process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                       start_new_session=True)
            process.wait()
            seconds = time.perf_counter() - started
            try:
                os.killpg(process.pid, 9)  # Ray agents the run may leave behind (its own process group)
            except (ProcessLookupError, PermissionError):
                pass
            jobs = out.read_bytes().count(b"\n") - 1
            outputs[name] = out.read_bytes()
            rows.append((name, jobs, seconds))
        same = len(set(outputs.values())) == 1
    load = os.getloadavg()
    lines = ["# Benchmark throughput: local and Ray executors", "",
             f"`benchmarks/reports/latency/make_reports.py`: `hsgon benchmark run` on the first {episodes} episodes of "
             "`benchmarks/episodes_ithor_v1.json`, rankers semantic and random, both settings, oracle perception, "
             f"each executor in a fresh process (start-up included). Machine: {os.cpu_count()} CPUs, shared; load "
             f"average after the runs {', '.join(f'{x:.2f}' for x in load)}.", "",
             "| executor | jobs | wall s | jobs / s |", "|---|---:|---:|---:|"]
    lines += [f"| {name} | {jobs} | {seconds:.1f} | {jobs / seconds:.2f} |" for name, jobs, seconds in rows]
    lines += ["", f"The three results files are {'byte-identical' if same else 'NOT identical'}.",
              "Ray pays for starting its local cluster (GCS, raylet, workers) and shipping each scene's jobs; on one "
              "2-core machine that start-up is most of the difference. It pays off when `--ray-address` points at a "
              "cluster with more cores than one machine has.", ""]
    (OUT / "executors.md").write_text("\n".join(lines))
    print("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=12, help="episodes of the throughput run")
    parser.add_argument("--skip-latency", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args()
    if not args.skip_latency:
        latency(args.repeat)
    cost()
    if not args.skip_throughput:
        throughput(args.episodes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
