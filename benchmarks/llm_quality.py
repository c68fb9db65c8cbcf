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

**Held out** (``--held-out``): the variants above were compared and the winner (``cooc``) chosen on the kitchens
and bedrooms' decisions, so those decisions can't also say how good the winner is. ``--held-out`` keeps them as
the *choosing* set (reported again for reference) and scores the already-chosen winner and the semantic score on
decisions never used for choosing, in the living rooms and bathrooms of the packaged second room file:

- *truth graphs*: the same construction as above (simulator-truth receptacle graphs) over those 30 rooms;
- *agent graphs*: the graphs the agent itself builds in the living-room/bathroom episodes
  (``benchmarks/episodes_livingrooms_bathrooms_v1.json``, oracle perception, unconstrained, semantic steering),
  captured at each of its decisions with what it had visited. A hit there: the chosen workspace's position lies
  within the protocol's success distance (1.2 m, horizontal) of a target instance; decisions where no candidate or
  every candidate is that close are left out (nothing to rank), as the truth graphs leave out such targets.

Each held-out set gets the paired difference cooc - semantic (bootstrap interval over decisions, seed 0) and
McNemar's exact p on the decisions where exactly one of the two hits.

Models are registry names (``smollm2`` and ``gemma`` are short for the packaged two; a requantised
copy is used by its user-registry name). Seconds are wall-clock per decision on ``--threads``.
"""

from __future__ import annotations

import argparse
import copy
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
HELD_OUT_SCENES = "ithor_livingrooms_bathrooms_v1.json.gz"  # packaged: found by its bare name
HELD_OUT_EPISODES = ROOT / "benchmarks" / "episodes_livingrooms_bathrooms_v1.json"
SUCCESS_DISTANCE = 1.2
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
    visited: frozenset[str] = frozenset()

    @property
    def candidates(self) -> list[str]:
        return [w for w in self.graph.workspaces if w not in self.visited]

    @property
    def chance(self) -> float:
        return len(self.holders) / len(self.candidates)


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


class _Capturing:
    """A ranker that records every decision it is asked (target, a copy of the graph, what was visited) and
    answers with the ranker it wraps, which steers the episode."""

    def __init__(self, ranker) -> None:
        self.ranker, self.name, self.asked = ranker, ranker.name, []

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]):
        self.asked.append((target, copy.deepcopy(graph), frozenset(visited)))
        return self.ranker.rank(target, graph, visited)


def agent_decisions(episodes_path: Path, scenes: str) -> list[Decision]:
    """The decisions of the agent's own graphs in these episodes (module docstring: *agent graphs*)."""
    from hsgon_local.agent.assembly import make_agent, make_backend
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.evaluation.episodes import load_episodes
    from hsgon_local.evaluation.runner import run_episode
    from hsgon_local.evaluation.runs import make_environment
    from hsgon_local.types.protocol import SETTINGS

    config = make_run_config("local", "semantic", setting="unconstrained", scenes=scenes)
    env = make_environment(config.environment)
    backend = make_backend(config)
    decisions: list[Decision] = []
    for spec in load_episodes(episodes_path):
        agent = make_agent(backend)
        capture = _Capturing(agent.ranker)
        agent.ranker = capture
        run_episode(env, agent, spec, SETTINGS["unconstrained"])
        targets = env.truth().target_positions(spec.target)  # the evaluator's, after the episode: never the agent's
        for target, graph, visited in capture.asked:
            near = {w.id for w in graph.workspaces.values() if w.id not in visited and float(np.min(np.hypot(
                targets[:, 0] - w.position[0], targets[:, 1] - w.position[2]))) <= SUCCESS_DISTANCE}
            open_ = [w for w in graph.workspaces if w not in visited]
            if near and len(near) < len(open_):
                decisions.append(Decision(spec.scene, target, graph, near, visited))
    return decisions


def paired(a: list[dict], b: list[dict]) -> dict[str, float]:
    """a - b on hit@1 over the same decisions: the difference, its 95 % bootstrap interval, McNemar's exact p."""
    from hsgon_local.bench.stats import mcnemar_exact, paired_bootstrap

    hits_a, hits_b = [r["hit"] for r in a], [r["hit"] for r in b]
    delta, low, high = paired_bootstrap([float(h) for h in hits_a], [float(h) for h in hits_b])
    return {"delta": delta, "low": low, "high": high, "p": mcnemar_exact(hits_a, hits_b),
            "wins": sum(x and not y for x, y in zip(hits_a, hits_b, strict=True)),
            "losses": sum(y and not x for x, y in zip(hits_a, hits_b, strict=True))}


def held_out(args: argparse.Namespace) -> int:
    """The choosing set and the two held-out sets, the chosen winner (cooc) and semantic on each."""
    from hsgon_local.models.registry import load_registry

    started = time.perf_counter()
    sets = {"choosing: kitchens and bedrooms, truth graphs": build_decisions(args.scenes, args.decisions),
            "held out: living rooms and bathrooms, truth graphs": build_decisions(Path(HELD_OUT_SCENES),
                                                                                  args.decisions),
            "held out: living rooms and bathrooms, agent graphs": agent_decisions(HELD_OUT_EPISODES, HELD_OUT_SCENES)}
    semantic = make_semantic()
    registry = load_registry()
    model = SHORT_NAMES.get(args.models.split(",")[0], args.models.split(",")[0])
    cooc = make_model_ranker("cooc", str(registry.get(model).resolve()), args.threads)
    report: dict = {"model": model, "sets": {}}
    for name, decisions in sets.items():
        rows = {"semantic": run_ranker(semantic, decisions), "cooc": run_ranker(cooc, decisions)}
        report["sets"][name] = {
            "decisions": [{"scene": d.scene, "target": d.target, "candidates": len(d.candidates),
                           "holders": sorted(d.holders), "visited": sorted(d.visited)} for d in decisions],
            "chance": statistics.mean(d.chance for d in decisions),
            "summary": {k: summary(v) for k, v in rows.items()},
            "cooc_minus_semantic": paired(rows["cooc"], rows["semantic"]),
            "rows": rows}
        print(name, len(decisions), {k: round(v["hit1"], 3) for k, v in report["sets"][name]["summary"].items()},
              report["sets"][name]["cooc_minus_semantic"], flush=True)
    report["seconds"] = time.perf_counter() - started
    report["load"] = os.getloadavg()
    if args.json:
        text = json.dumps(report, indent=1, sort_keys=True) + "\n"
        if args.json.suffix == ".gz":
            import gzip

            with open(args.json, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as handle:
                handle.write(text.encode())
        else:
            args.json.write_text(text)
    if args.out:
        args.out.write_text(held_out_page(report, args))
    return 0


def held_out_page(report: dict, args: argparse.Namespace) -> str:
    load = ", ".join(f"{x:.1f}" for x in report["load"])
    lines = ["# The chosen local ranker on held-out decisions (issue 25, item 4)", "",
             f"Command: `python benchmarks/llm_quality.py --held-out --models {args.models} --decisions {args.decisions} "
             f"--threads {args.threads} --json {_shown(args.json)} --out {_shown(args.out)}` "
             f"({report['seconds']:.0f} s on {os.cpu_count()} cores, load average {load} at the end). "
             "Regenerate: `benchmarks/regenerate.sh llm_quality_held_out`.", "",
             f"Model: {report['model']} (llama.cpp, `cooc`: the co-occurrence ranker as it runs in episodes). The "
             "winner `cooc` was chosen from the variants of `llm_quality.md` on the kitchens and bedrooms' truth "
             "graphs (the *choosing* set, repeated here for reference); the two held-out sets were never used for "
             "choosing. How the decisions are built and what a hit is: `benchmarks/llm_quality.py`'s docstring. "
             "A decision of the agent graphs is taken from the graph the agent had built at that decision in a "
             "living-room/bathroom episode (oracle perception in the offline box world, unconstrained, the semantic "
             "ranker steering), so both rankers answer the same states.", "",
             "| decisions | n | chance hit@1 | semantic hit@1 | cooc hit@1 | cooc - semantic [95 % CI] | wins / losses | "
             "McNemar p |", "|---|---:|---:|---:|---:|---|---:|---:|"]
    for name, part in report["sets"].items():
        s, c, d = part["summary"]["semantic"], part["summary"]["cooc"], part["cooc_minus_semantic"]
        lines.append(f"| {name} | {s['n']} | {part['chance']:.3f} | {s['hit1']:.3f} | {c['hit1']:.3f} | "
                     f"{d['delta']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}] | {d['wins']} / {d['losses']} | "
                     f"{d['p']:.4f} |")
    lines += ["", "Intervals: 95 % percentile bootstrap of the paired difference over decisions (1000 resamples, seed "
              "0); McNemar's p is exact and two-sided, over the decisions where exactly one of the two hits. "
              "`llm_quality_held_out.json.gz` holds every decision's outcome."]
    return "\n".join(lines) + "\n"


def _shown(path: Path | None) -> str:
    if path is None:
        return "-"
    return str(path.resolve().relative_to(ROOT)) if path.resolve().is_relative_to(ROOT) else path.name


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
    ranker.rank(decisions[0].target, decisions[0].graph, set(decisions[0].visited))  # load, touch pages
    for d in decisions:
        start, cpu = time.perf_counter(), time.process_time()
        try:
            ranking = ranker.rank(d.target, d.graph, set(d.visited))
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
    parser.add_argument("--held-out", action="store_true", help="the chosen winner (cooc) and semantic on held-out "
                        "decisions (module docstring); --models names the model (its first)")
    args = parser.parse_args(argv)
    if args.held_out:
        return held_out(args)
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
