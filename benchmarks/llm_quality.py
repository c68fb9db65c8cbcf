"""Hit@1 of the local LLM rankers on real iTHOR graphs, against chance and the semantic score.

A decision: a graph built from a real iTHOR scene (``hsgon_local.world.receptacles``: furniture-level
receptacles as workspaces, objects under their furniture parent, the target's own instances left
out; 4 to 24 workspaces, holders first), a target type that sits on a workspace of that graph, no
workspace visited. A hit: the ranker's first workspace holds a target instance. Chance is the mean
share of holders among the candidates. Every variant sees the same decisions, in the same order.

Variants (``--variants``, per model):

- ``llm-paper`` / ``llm-compact``: HSG-ON-LLM as the ranker runs it (top-1: the grammar allows one key,
  generation stops when it is complete); ``llm3-paper`` / ``llm3-compact``: the ranking under the grammar
  (at most 3 entries), as before top-1; its first entry is what hit@1 scores;
- ``lik-paper`` / ``lik-compact``: the likelihood ranker (log-probability of naming each key first);
- ``pmi-compact`` (and ``pmi-paper``): the likelihood calibrated by the same question with a
  content-free target (pointwise mutual information);
- ``cooc``: the co-occurrence ranker (log-probability of the target's name after a plain list of
  each workspace's objects; every workspace in one batched decode); ``cooc-seq``: the same scored one
  workspace at a time (the way it ran before the batch);
- ``top3-X``: the semantic score's top 3, re-ranked by variant X (``pmi``, ``lik``, ``cooc``; no
  extra model call);
- ``fusion-X``: the semantic score plus variant X, each standardised over the candidates (fixed
  equal weights, not fitted on these decisions).

    .venv/bin/python benchmarks/llm_quality.py [--decisions 100] [--models smollm2,gemma]
        [--variants llm-compact,lik-compact,pmi-compact] [--json out.json] [--out benchmarks/reports/llm_quality.md]

Models are registry names (``smollm2`` and ``gemma`` are short for the packaged two; a requantised
copy is used by its user-registry name). Seconds are wall-clock per decision on ``--threads``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types.vocabulary import STRUCTURAL_TYPES, natural_name
from hsgon_local.world.receptacles import receptacle_graph, target_holders
from hsgon_local.world.scenes import load_scenes

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = ROOT.parent / "shared" / "ithor" / "ithor_kitchens_bedrooms_v1.json.gz"
SIZES = (4, 6, 8, 10, 12, 14, 16, 18, 20, 24)
SHORT_NAMES = {"smollm2": "smollm2-135m-instruct-q4_1", "gemma": "gemma3-270m-q4_k_m"}
MODEL_VARIANTS = ("llm-paper", "llm-compact", "llm3-paper", "llm3-compact", "lik-paper", "lik-compact", "pmi-paper",
                  "pmi-compact", "cooc", "cooc-seq")
DERIVED = {"top3-pmi": "pmi-compact", "fusion-pmi": "pmi-compact", "top3-cooc": "cooc", "fusion-cooc": "cooc",
           "top3-lik": "lik-compact", "fusion-lik": "lik-compact"}


@dataclass
class Decision:
    scene: str
    target: str
    graph: HierarchicalSceneGraph
    holders: set[str]

    @property
    def chance(self) -> float:
        return len(self.holders) / len(self.graph.workspaces)


def build_decisions(scenes_path: Path, count: int, seed: int = 0) -> list[Decision]:
    """``count`` decisions over the scenes in turn, one target type per scene per round."""
    scenes = load_scenes(scenes_path)
    rng = random.Random(seed)
    pools = {}
    for name in scenes:
        scene = scenes[name]
        types = sorted({o.type for o in scene.objects if o.pickupable and o.type not in STRUCTURAL_TYPES})
        rng.shuffle(types)
        pools[name] = types
    decisions: list[Decision] = []
    names = list(scenes)
    round_ = 0
    while len(decisions) < count and any(pools.values()):
        for index, name in enumerate(names):
            if len(decisions) >= count or not pools[name]:
                continue
            scene = scenes[name]
            size = SIZES[(index + round_) % len(SIZES)]
            while pools[name]:
                target_type = pools[name].pop()
                ids: dict[str, str] = {}
                graph = receptacle_graph(scene, max_workspaces=size, exclude_types=[target_type], source_ids=ids)
                holders = target_holders(scene, ids, target_type)
                if holders and len(holders) < len(graph.workspaces):
                    decisions.append(Decision(name, natural_name(target_type), graph, holders))
                    break
        round_ += 1
    return decisions


def make_semantic():
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    from hsgon_local.ranking.rankers import SemanticRanker

    return SemanticRanker(MiniLMTextEncoder(threads=1))


def make_model_ranker(variant: str, model_path: str, threads: int):
    from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker, LlamaCppLikelihoodRanker
    from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
    from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

    config = LlamaCppConfig(model_path, n_threads=threads, timeout_s=None, max_tokens=64)
    if variant in ("cooc", "cooc-seq"):
        return LlamaCppCooccurrenceRanker(config, batched=variant == "cooc")
    kind, style = variant.split("-")
    if kind == "llm":
        return LlamaCppRanker(config, prompt_style=style)
    if kind == "llm3":
        return LlamaCppRanker(config, max_ranked=3, prompt_style=style)
    return LlamaCppLikelihoodRanker(config, prompt_style=style, calibration="pmi" if kind == "pmi" else "none")


def run_ranker(ranker, decisions: list[Decision]) -> list[dict]:
    rows = []
    ranker.rank(decisions[0].target, decisions[0].graph, set())  # load, touch pages, first static head
    for d in decisions:
        start, cpu = time.perf_counter(), time.process_time()
        try:
            ranking = ranker.rank(d.target, d.graph, set())
            error = None
        except Exception as exc:  # noqa: BLE001 - a benchmark reports failures instead of stopping
            ranking, error = None, f"{type(exc).__name__}: {exc}"
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        scores = {c.node_id: c.score for c in ranking.candidates} if ranking else {}
        best = ranking.best.node_id if ranking and ranking.best else None
        info = ranking.info if ranking else {}
        rows.append({"best": best, "hit": best in d.holders, "seconds": seconds, "cpu_seconds": cpu, "scores": scores,
                     "prompt_tokens": int(info.get("prompt_tokens", 0)), "error": error})
    return rows


def standardised(scores: dict[str, float]) -> dict[str, float]:
    values = np.array(list(scores.values()), dtype=float)
    spread = float(values.std()) or 1.0
    return {k: (v - float(values.mean())) / spread for k, v in scores.items()}


def derived_rows(variant: str, semantic: list[dict], base: list[dict], decisions: list[Decision]) -> list[dict]:
    rows = []
    for d, sem, llm in zip(decisions, semantic, base, strict=True):
        if not llm["scores"]:
            rows.append({**llm, "hit": False})
            continue
        if variant.startswith("top3-"):
            top = sorted(sem["scores"], key=lambda k: -sem["scores"][k])[:3]
            best = max(top, key=lambda k: llm["scores"][k])
        else:
            zs, zl = standardised(sem["scores"]), standardised(llm["scores"])
            best = max(zs, key=lambda k: zs[k] + zl[k])
        rows.append({"best": best, "hit": best in d.holders, "seconds": sem["seconds"] + llm["seconds"],
                     "cpu_seconds": sem["cpu_seconds"] + llm["cpu_seconds"], "prompt_tokens": llm["prompt_tokens"],
                     "scores": {}, "error": None})
    return rows


def summary(rows: list[dict]) -> dict[str, float]:
    hits = [r["hit"] for r in rows]
    n = len(hits)
    p = sum(hits) / n
    return {
        "n": n,
        "hit1": p,
        "se": (p * (1 - p) / n) ** 0.5,
        "median_s": statistics.median(r["seconds"] for r in rows),
        "median_cpu_s": statistics.median(r["cpu_seconds"] for r in rows),
        "prompt_tokens": statistics.median(r["prompt_tokens"] for r in rows),
        "errors": sum(1 for r in rows if r["error"]),
        "first_key_share": sum(1 for r in rows if r["best"] == "ws_0") / n,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=Path, default=Path(os.environ.get("HSGON_ITHOR_SCENES") or DEFAULT_SCENES))
    parser.add_argument("--decisions", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--models", default="smollm2,gemma")
    parser.add_argument("--variants", default="llm-compact,lik-compact,pmi-compact,top3-pmi,fusion-pmi")
    parser.add_argument("--json", type=Path, default=None, help="write every decision's outcome here")
    parser.add_argument("--out", type=Path, default=None, help="write a Markdown table here")
    args = parser.parse_args(argv)
    from hsgon_local.models.registry import load_registry

    decisions = build_decisions(args.scenes, args.decisions)
    print(f"{len(decisions)} decisions; chance hit@1 {statistics.mean(d.chance for d in decisions):.3f}", flush=True)
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in MODEL_VARIANTS and v not in DERIVED]
    if unknown:
        print(f"--variants: unknown {unknown}; known {MODEL_VARIANTS + tuple(DERIVED)}", file=sys.stderr)
        return 2
    results: dict[str, dict[str, list[dict]]] = {"-": {"semantic": run_ranker(make_semantic(), decisions)}}
    print("semantic", _fmt(summary(results["-"]["semantic"])), flush=True)
    registry = load_registry()
    for short in [m for m in args.models.split(",") if m]:
        path = str(registry.get(SHORT_NAMES.get(short, short)).resolve())
        results[short] = {}
        for variant in [v for v in variants if v in MODEL_VARIANTS]:
            results[short][variant] = run_ranker(make_model_ranker(variant, path, args.threads), decisions)
            print(short, variant, _fmt(summary(results[short][variant])), flush=True)
        for variant in [v for v in variants if v in DERIVED and DERIVED[v] in results[short]]:
            results[short][variant] = derived_rows(variant, results["-"]["semantic"], results[short][DERIVED[variant]],
                                                   decisions)
            print(short, variant, _fmt(summary(results[short][variant])), flush=True)
    chance = statistics.mean(d.chance for d in decisions)
    if args.json:
        args.json.write_text(json.dumps({"chance": chance, "decisions": [
            {"scene": d.scene, "target": d.target, "workspaces": len(d.graph.workspaces), "holders": sorted(d.holders)}
            for d in decisions], "results": results}, indent=1))
    if args.out:
        args.out.write_text(table(results, chance, len(decisions), args))
    return 0


def _fmt(s: dict[str, float]) -> str:
    return (f"hit@1 {s['hit1']:.3f} ± {s['se']:.3f}  median {s['median_s']:.2f} s (cpu {s['median_cpu_s']:.2f})  "
            f"prompt {s['prompt_tokens']:.0f} tok  ws_0 first {s['first_key_share']:.2f}  errors {s['errors']}")


def table(results: dict[str, dict[str, list[dict]]], chance: float, n: int, args: argparse.Namespace) -> str:
    lines = [f"{n} decisions, chance hit@1 {chance:.3f}; {platform.machine()}, {os.cpu_count()} cores, "
             f"--threads {args.threads}, load {os.getloadavg()[0]:.1f} at the end", "",
             "| model | variant | hit@1 | ± se | median s | median cpu s | prompt tokens | ws_0 first | errors |",
             "|---|---|---|---|---|---|---|---|---|"]
    for model, variants in results.items():
        for variant, rows in variants.items():
            s = summary(rows)
            lines.append(f"| {model} | {variant} | {s['hit1']:.3f} | {s['se']:.3f} | {s['median_s']:.2f} | "
                         f"{s['median_cpu_s']:.2f} | {s['prompt_tokens']:.0f} | {s['first_key_share']:.2f} | "
                         f"{s['errors']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
