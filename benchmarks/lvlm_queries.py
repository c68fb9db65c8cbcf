"""LVLM queries per episode: one query per frame (``--lvlm-mode batched``) against one per object (``per_object``).

Each episode runs the real agent with oracle boxes and the oracle segmenter, and names workspaces through the real
llama.cpp VLM adapter (``LlamaCppWorkspaceLVLM``: its prompts, grammar and answer parsing) behind the core's
per-instance answer cache (``perception/lvlm_cache.py``), exactly as ``make_backend`` assembles a local run. Only
the model is fake: a stand-in for ``llama_cpp.Llama`` that answers each question with the oracle's workspace of the
boxes asked about (in the format the adapter's grammar forces), so the agent walks as a perfect namer would lead it,
and the queries it costs are counted where the adapter counts them (its ``requests``). Nothing here is a time: the
counts are a pure function of the episodes, the same on any machine.

    .venv/bin/python benchmarks/lvlm_queries.py [--episodes benchmarks/episodes_ithor_v1.json] [--every 9]
        [--settings unconstrained,constrained] [--out benchmarks/reports/lvlm_queries.md]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hsgon_local.adapters.llamacpp.runtime import LlamaRuntime
from hsgon_local.adapters.llamacpp.vlm import LlamaCppWorkspaceLVLM
from hsgon_local.adapters.oracle.perception import OracleWorkspaceLVLM

from hsgon_local.agent.assembly import make_backend
from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.config.run_config import make_run_config
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.perception.lvlm_cache import InstanceCachedLVLM
from hsgon_local.ranking import prompts
from hsgon_local.types import Detection, Observation
from hsgon_local.world.scenes import load_scenes

ROOT = Path(__file__).resolve().parents[1]
EPISODES = ROOT / "benchmarks" / "episodes_ithor_v1.json"
REPORT = ROOT / "benchmarks" / "reports" / "lvlm_queries.md"
MODES = ("per_object", "batched")


class OracleAnsweringLlama:
    """``llama_cpp.Llama`` as the VLM adapter uses it (``create_chat_completion``), answering from the oracle: the
    workspace names of the boxes of the adapter's current call, in order (``pending``, set by ``OracleTap``)."""

    def __init__(self) -> None:
        self.pending: list[str] = []
        self.calls = 0

    def create_chat_completion(self, messages: list[dict[str, Any]], **kwargs: Any) -> dict[str, Any]:
        self.calls += 1
        text = next(part["text"] for part in messages[0]["content"] if part["type"] == "text")
        if "numbered red boxes" in text:  # batched: every box of the call, as the grammar's JSON object
            answer = json.dumps({str(i + 1): name for i, name in enumerate(self.pending)})
            self.pending = []
        else:  # per object: the adapter asks about the call's boxes one by one, in order
            answer = json.dumps(self.pending.pop(0))
        return {"choices": [{"message": {"content": answer}}], "usage": {"prompt_tokens": 0, "completion_tokens": 0}}

    def reset(self) -> None:
        self.pending = []


class OracleTap:
    """Between the instance cache and the adapter: tells the fake model the oracle's names of exactly the boxes the
    cache passes on. A real model under the grammar always answers an allowed name, so a true workspace the default
    list lacks is added to the adapter's allowed names (else the adapter would drop the answer and the instance
    would be asked about again); a box with no true workspace gets the first allowed name, as the grammar would."""

    def __init__(self, adapter: LlamaCppWorkspaceLVLM, llama: OracleAnsweringLlama) -> None:
        self.adapter, self.llama, self.oracle = adapter, llama, OracleWorkspaceLVLM()
        self.name = adapter.name
        self.asked_boxes = 0
        self.frames_asked = 0  # calls with at least one box: one query each in batched mode

    def infer(self, observation: Observation, detections: Sequence[Detection]) -> dict[int, str]:
        truth = {i: prompts.normalise_workspace_name(n) for i, n in self.oracle.infer(observation, detections).items()}
        allowed = self.adapter.workspace_names or ()
        self.adapter.workspace_names = (*allowed, *sorted({n for n in truth.values() if n and n not in allowed}))
        self.llama.pending = [truth.get(i) or self.adapter.workspace_names[0] for i in range(len(detections))]
        self.asked_boxes += len(detections)
        self.frames_asked += bool(detections)
        return self.adapter.infer(observation, detections)

    def reset(self, seed: int) -> None:
        self.adapter.reset(seed)

    def pop_usage(self) -> dict[str, float]:
        return self.adapter.pop_usage()


@dataclass
class Counts:
    """One episode's LVLM counts."""

    queries: int
    frames_asked: int
    boxes_asked: int
    sightings: int
    cache_hits: int
    frames: int
    objects: int


@dataclass
class ModeRun:
    mode: str
    setting: str
    episodes: list[Counts] = field(default_factory=list)


def make_agent(mode: str, model_file: str) -> tuple[HSGONAgent, OracleTap]:
    """The local run's agent as ``make_backend`` assembles it, with the model behind the VLM adapter faked."""
    config = make_run_config("local", "semantic", "oracle-boxes", vlm_model=model_file, mmproj=model_file, lvlm_mode=mode)
    backend = make_backend(config)
    cache = backend.perception.lvlm
    if not isinstance(cache, InstanceCachedLVLM) or not isinstance(cache.inner, LlamaCppWorkspaceLVLM):
        raise SystemExit(f"make_backend gave {type(cache).__name__}, not the cached llama.cpp VLM this counts")
    llama = OracleAnsweringLlama()
    cache.inner._runtime = LlamaRuntime(llama)  # the model, loaded: the adapter's own code runs on the fake
    tap = OracleTap(cache.inner, llama)
    cache.inner = tap
    return HSGONAgent(backend.perception, backend.ranker), tap


def run_mode(mode: str, setting: str, specs: Sequence[EpisodeSpec], env: OfflineEnvironment, model_file: str) -> ModeRun:
    agent, tap = make_agent(mode, model_file)
    run = ModeRun(mode, setting)
    for spec in specs:
        tap.asked_boxes = tap.frames_asked = 0
        result = run_episode(env, agent, spec, SETTINGS[setting])
        lvlm = result.timing.get("lvlm", {})
        run.episodes.append(Counts(int(lvlm.get("requests", 0)), tap.frames_asked, tap.asked_boxes,
                                   int(lvlm.get("objects", 0)), int(lvlm.get("cache_hits", 0)),
                                   int(result.queries.get("frames", 0)), len(agent.graph.objects)))
    return run


def _mean(values: Sequence[float]) -> float:
    return statistics.fmean(values) if values else 0.0


def _findings(by: dict[tuple[str, str], ModeRun], settings: Sequence[str]) -> list[str]:
    """What the counts say about issue 22's target (batched <= 1/3 of per-object), computed from them."""
    lines = ["## Against issue 22's target (batched <= 1/3 of the per-object queries)", ""]
    for setting in settings:
        per_object, batched = by.get(("per_object", setting)), by.get(("batched", setting))
        if per_object is None or batched is None:
            continue
        queries = [sum(c.queries for c in run.episodes) for run in (per_object, batched)]
        boxes = sum(c.boxes_asked for c in per_object.episodes)
        objects = max(1, sum(c.objects for c in per_object.episodes))
        ratio = queries[1] / max(1, queries[0])
        lines.append(f"- {setting}: {ratio:.2f} ({'reached' if ratio <= 1 / 3 else 'not reached'}); the cache passes "
                     f"on {boxes / objects:.1f} boxes per graph object (a box with no depth within the setting's "
                     "range has no graph object to key it by, so it is asked about on every frame it is seen).")
    lines += [
        "",
        "A frame whose boxes all have their names costs no query, and a frame with new instances asks about those",
        "alone, in one query (the cache and the batched adapter, as measured above). What is left is one query per",
        "frame that brings a new instance: the scan's overlapping views bring one into most frames. Fewer queries",
        "need the naming moved from the frame to the scan position (one query naming the new instances of all its",
        "views), a change to the agent's order of perceiving and merging, not made here.",
        "",
    ]
    return lines


def report(runs: list[ModeRun], specs: Sequence[EpisodeSpec], command: str) -> str:
    by = {(r.mode, r.setting): r for r in runs}
    settings = list(dict.fromkeys(r.setting for r in runs))
    lines = [
        "# LVLM queries per episode: one query per frame against one per object",
        "",
        "The real agent (semantic ranker, oracle boxes and segments) with the llama.cpp VLM adapter behind the",
        "per-instance answer cache, as `make_backend` assembles a local run; only the model is a fake that answers",
        "with the oracle's workspace of each box asked about (the answer format the adapter's grammar forces). A query",
        "is one model call (the adapter's `requests`). Counts, not times: the same on any machine. Command:",
        "",
        f"    {command}",
        "",
        f"{len(specs)} episodes of `{EPISODES.relative_to(ROOT)}` (every selected one in both modes):",
        "",
        "| setting | mode | LVLM queries per episode | frames asked | boxes asked | detections seen | cache hits |"
        " frames | graph objects | queries / per-object queries | queries / detections seen |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for setting in settings:
        base = by.get(("per_object", setting))
        for mode in MODES:
            run = by.get((mode, setting))
            if run is None:
                continue
            queries = sum(c.queries for c in run.episodes)
            ratio = f"{queries / sum(c.queries for c in base.episodes):.2f}" if base and base.episodes else "n/a"
            paper = f"{queries / max(1, sum(c.sightings for c in run.episodes)):.2f}"
            cells = [_mean([getattr(c, name) for c in run.episodes]) for name in
                     ("queries", "frames_asked", "boxes_asked", "sightings", "cache_hits", "frames", "objects")]
            lines.append(f"| {setting} | {mode} | " + " | ".join(f"{v:.2f}" for v in cells) + f" | {ratio} | {paper} |")
    lines += [
        "",
        "*LVLM queries*: model calls (the adapter's `requests`); *frames asked*: frames on which the cache passed at",
        "least one box on to the adapter (batched: one query each); *boxes asked*: those boxes (per object: one query",
        "each); *detections seen*: every box the detector gave (asked or answered from the cache: what the paper's",
        "per-object protocol without a cache asks about, one query each); *cache hits*: boxes whose graph object",
        "already had its name; *frames*: frames perceived; *graph objects*: object nodes at the end. The ratios sum",
        "over the episodes: the mode's queries over the per-object mode's (both with the instance cache), and over",
        "the detections seen.",
        "",
        *_findings(by, settings),
        "Episodes: " + ", ".join(s.episode_id or s.scene for s in specs) + ".",
        "",
        "Regenerate: `benchmarks/regenerate.sh lvlm_queries` (about a minute of CPU; the machine's load changes",
        "nothing here: the counts are the same on any machine, only the time to make them differs).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", default=str(EPISODES), help="episode file (default: the iTHOR room set)")
    parser.add_argument("--every", type=int, default=9, help="take every K-th episode of the file (default 9)")
    parser.add_argument("--settings", default="unconstrained,constrained", help="comma-separated settings")
    parser.add_argument("--out", default=str(REPORT))
    args = parser.parse_args(argv)
    if args.every < 1:
        parser.error(f"--every must be >= 1, got {args.every}")
    settings = [s for s in args.settings.split(",") if s]
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown or not settings:
        parser.error(f"--settings: unknown {unknown or 'none given'}; choose from {', '.join(SETTINGS)}")
    specs = load_episodes(Path(args.episodes))[:: args.every]
    env = OfflineEnvironment(load_scenes(None))
    runs = []
    with tempfile.TemporaryDirectory(prefix="lvlm-queries-") as tmp:
        model_file = Path(tmp) / "fake-vlm.gguf"  # never loaded: the adapter's model is the fake above
        model_file.write_bytes(b"GGUF" + bytes(4096))
        for setting in settings:
            for mode in MODES:
                runs.append(run_mode(mode, setting, specs, env, str(model_file)))
                run = runs[-1]
                print(f"{setting} {mode}: {_mean([c.queries for c in run.episodes]):.2f} queries/episode", flush=True)
    command = "python benchmarks/lvlm_queries.py " + " ".join(argv if argv is not None else sys.argv[1:])
    Path(args.out).write_text(report(runs, specs, command.strip()), encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
