"""LVLM queries per episode: the paper's per-object mode vs one query per frame, with the instance cache.

No vision-language GGUF can be had offline here, so the VLM is a fake at the ``llama_cpp.Llama``
boundary that answers with each box's true furniture (read from the simulator, as the oracle does);
everything else is the real local backend: prompts, images, grammar, parsing, the agent's instance keys
and the cache. Counts, not seconds, are the point.

    .venv/bin/python benchmarks/lvlm_queries.py [--scenes FILE] [--episodes N] [--out benchmarks/reports/lvlm_queries.md]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from statistics import mean
from typing import Any

from hsgon_local.adapters import llamacpp

from hsgon_local.backends import BackendOptions, make_backend
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.episodes import load_episodes
from hsgon_local.evaluation import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.navigation import HSGONAgent
from hsgon_local.scenes import default_scenes_path, load_scenes


class FakeVLM:
    """``create_chat_completion`` answering "countertop" per object, or a JSON map per numbered frame."""

    def create_chat_completion(self, messages: list[dict], **_: Any) -> dict:
        text = next(part["text"] for part in messages[0]["content"] if part["type"] == "text")
        numbered = re.findall(r"(\d+): ([a-z ]+)", text)
        answer = json.dumps({n: "countertop" for n, _ in numbered}) if numbered else "countertop"
        return {"choices": [{"message": {"content": answer}}], "usage": {"prompt_tokens": 700, "completion_tokens": 4}}


def install_fake() -> None:
    llamacpp.clear_llama_cache()
    llamacpp.make_chat_handler = lambda family, mmproj: ("fake-handler", family)  # type: ignore[assignment]
    llamacpp.create_llama = lambda path, **kwargs: FakeVLM()  # type: ignore[assignment]
    llamacpp.make_grammar = lambda schema: None  # type: ignore[assignment]


def run(scenes_path: str | None, episodes: list[EpisodeSpec], mode: str, tmp: Path) -> list[dict[str, Any]]:
    fake_model = tmp / "fake-vlm.gguf"
    fake_model.write_bytes(b"GGUF")
    options = BackendOptions(vlm_model=str(fake_model), mmproj=str(fake_model), lvlm_mode=mode)
    backend = make_backend("local", "semantic", "oracle-boxes", options)
    env = OfflineEnvironment(load_scenes(scenes_path))
    rows = []
    for spec in episodes:
        result = run_episode(env, HSGONAgent(backend.perception, backend.ranker), spec, SETTINGS["unconstrained"])
        lvlm = result.timing.get("lvlm", {})
        rows.append({"episode": spec.episode_id, "objects": lvlm.get("objects", 0), "requests": lvlm.get("requests", 0),
                     "cache_hits": lvlm.get("cache_hits", 0), "frames": result.queries.get("frames", 0)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=default_scenes_path())
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--episode-file", type=Path, default=Path("benchmarks/episodes_ithor_v1.json"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/reports/lvlm_queries.md"))
    args = parser.parse_args()
    episodes = load_episodes(args.episode_file)[: args.episodes]
    install_fake()
    tmp = Path("/tmp/hsgon-lvlm-queries")
    tmp.mkdir(exist_ok=True)
    results = {mode: run(args.scenes, episodes, mode, tmp) for mode in ("per_object", "batched")}
    lines = ["# LVLM queries per episode: per-object vs batched (counted with a fake VLM)", "",
             f"`{' '.join(['benchmarks/lvlm_queries.py', '--episodes', str(args.episodes)])}`: the first "
             f"{len(episodes)} episodes of `{args.episode_file}`, unconstrained, semantic ranker, simulator boxes,",
             "the local llama.cpp LVLM adapter behind a fake `Llama` (no VLM weights offline). The paper's GPT-4o made",
             "16.3 LVLM queries per episode at 3.584 s each.", "",
             "| mode | frames / episode | objects seen / episode | LVLM requests / episode | cache hits / episode |",
             "|---|---:|---:|---:|---:|"]
    for mode, rows in results.items():
        lines.append(f"| {mode} | {mean(r['frames'] for r in rows):.1f} | {mean(r['objects'] for r in rows):.1f} | "
                     f"{mean(r['requests'] for r in rows):.1f} | {mean(r['cache_hits'] for r in rows):.1f} |")
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
