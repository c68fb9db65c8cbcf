"""``hsgon episode``: one HSG-ON episode, told as a story (or as JSON), with optional pictures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hsgon_local.backends import PERCEPTION, PROFILES, RANKERS, BackendOptions, make_backend
from hsgon_local.cli.common import add_common, camera, emit_json, scenes_from
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation import SCAN_HORIZON, SETTINGS, EpisodeResult, EpisodeSpec, run_episode
from hsgon_local.navigation import AgentConfig, HSGONAgent


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=sorted(PROFILES), default="local", help="model profile (default local)")
    parser.add_argument("--perception", choices=sorted(PERCEPTION), default="oracle",
                        help="oracle: simulator masks; oracle-boxes: simulator boxes + the backend's LVLM")
    parser.add_argument("--llm-model", metavar="GGUF",
                        help="GGUF path or registry name for the local llm/likelihood rankers (default SmolLM2)")
    parser.add_argument("--llm-threads", type=int, default=2)
    parser.add_argument("--vlm-model", metavar="GGUF", help="local vision-language GGUF for --perception oracle-boxes")
    parser.add_argument("--mmproj", metavar="GGUF", help="the VLM's multimodal projector")
    parser.add_argument("--vlm-family", default="llava", help="chat handler family: llava, qwen2vl, ... (default llava)")
    parser.add_argument("--lvlm-mode", choices=("per_object", "batched"), default="per_object",
                        help="one LVLM query per object (the paper) or one per frame")
    parser.add_argument("--openai-model", default="gpt-4o")
    parser.add_argument("--base-url", help="OpenAI-compatible server (default $OPENAI_BASE_URL or api.openai.com)")
    parser.add_argument("--cache-dir", help="on-disk response cache for the openai backend")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=224, help="camera image width (default 224)")
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--horizon", type=float, default=SCAN_HORIZON, help="camera horizon while scanning")


def backend_options(args: argparse.Namespace) -> BackendOptions:
    return BackendOptions(llm_model=args.llm_model, llm_threads=args.llm_threads, openai_model=args.openai_model,
                          base_url=args.base_url, cache_dir=args.cache_dir, seed=args.seed, vlm_model=args.vlm_model,
                          mmproj=args.mmproj, vlm_family=args.vlm_family, lvlm_mode=args.lvlm_mode)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("episode", help="run one HSG-ON episode")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--target", required=True, help="an object type of the scene, e.g. Bread")
    parser.add_argument("--ranker", choices=RANKERS, default="semantic")
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="constrained")
    parser.add_argument("--out", type=Path, help="write the result JSON (no wall times: byte-reproducible)")
    parser.add_argument("--viz", type=Path, metavar="DIR", help="write a top-down map and a graph picture")
    add_backend_options(parser)
    add_common(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    scenes = scenes_from(args)
    scene = scenes[args.scene]
    backend = make_backend(args.backend, args.ranker, args.perception, backend_options(args))
    env = OfflineEnvironment(scenes, camera(args.width, args.height))
    agent = HSGONAgent(backend.perception, backend.ranker, AgentConfig())
    spec = EpisodeSpec(scene.name, args.target, f"{scene.name}/{args.target}", seed=args.seed)
    result = run_episode(env, agent, spec, SETTINGS[args.setting], scan_horizon=args.horizon)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result.to_json(with_timing=False), indent=2, sort_keys=True) + "\n")
    if args.viz:
        write_pictures(args.viz, scene, agent, result, env.trajectory)
    if args.json:
        emit_json({**result.to_json(), "backend": backend.describe()})
    else:
        print(story(result, backend.describe()))
    return 0


def write_pictures(folder: Path, scene, agent: HSGONAgent, result: EpisodeResult, trace) -> None:
    from hsgon_local.viz import graph_picture, scene_map

    folder.mkdir(parents=True, exist_ok=True)
    name = f"{result.spec.scene}_{result.spec.target}_{result.ranker}_{result.setting}"
    scene_map(scene, path=trace, graph=agent.graph, target=result.spec.target).save(folder / f"{name}_map.png")
    title = f"{result.spec.target} in {result.spec.scene}: {'found' if result.success else 'not found'}"
    graph_picture(agent.graph, title).save(folder / f"{name}_graph.png")


def story(result: EpisodeResult, backend: dict[str, str]) -> str:
    spec = result.spec
    lines = [f"Looking for {spec.target} in {spec.scene} ({result.setting}, ranker {result.ranker}, "
             f"backend {backend['profile']}: encoder {backend['text_encoder']}, perception {backend['detector']})."]
    for step in result.steps:
        goal = step["goal"]
        if step["kind"] == "explore":
            choice = "no unvisited workspace left, so it explores the least-observed area"
        else:
            choice = f"it heads for {goal['name']} ({goal['id']}, score {goal['score']:.3f})"
            if step["runner_up"]:
                runner = step["runner_up"]
                choice += f" over {runner['name']} ({runner['id']}, {runner['score']:.3f})"
        walked = f"walks {step['walked']:.2f} m" + (" (stopped by the per-step distance limit)" if step["cut"] else "")
        outcome = "and sees it: success" if step["success"] else f"{step['distance_to_target']:.2f} m from the target"
        lines.append(f"Step {step['step']}: {choice}; {walked}, {outcome}.")
        if step["fallback"]:
            lines.append(f"  (the model ranker failed: {step['fallback']})")
    verdict = "Found" if result.success else "Not found"
    lines.append(f"{verdict} after {len(result.steps)} step(s): walked {result.path_length:.2f} m, shortest "
                 f"{result.shortest_path:.2f} m, SPL {result.spl:.3f}, {result.seconds:.2f} s.")
    queries = result.queries
    line = (f"Queries: {queries.get('frames', 0)} frames, {queries.get('lvlm_objects', 0)} objects named by the LVLM"
            f" ({queries.get('lvlm_requests', 'no')} model requests), {queries.get('rank_decisions', 0)} ranking decisions")
    if queries.get("llm_requests"):
        line += (f" ({queries['llm_requests']} LLM requests, {queries.get('llm_prompt_tokens', 0)} prompt + "
                 f"{queries.get('llm_completion_tokens', 0)} generated tokens)")
    lines.append(line + ".")
    lines.append("Graph: " + json.dumps(result.graph))
    return "\n".join(lines)
