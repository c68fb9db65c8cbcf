"""``hsgon episode``: one HSG-ON episode, told as a story (or as JSON), with optional pictures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from hsgon_local.cli.common import check_output_dir, check_output_file, emit_json
from hsgon_local.cli.run_options import add_run_options, episode_config
from hsgon_local.evaluation.runner import EpisodeResult, EpisodeSpec
from hsgon_local.types.files import write_atomic

if TYPE_CHECKING:
    from hsgon_local.agent.hsgon_agent import HSGONAgent

MAX_TARGET = 100  # characters: AI2-THOR type names are short


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("episode", help="run one HSG-ON episode")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--target", required=True, help="an object type of the scene, e.g. Bread")
    parser.add_argument("--out", type=Path, help="write the result JSON with its provenance (no wall times: reproducible)")
    parser.add_argument("--viz", type=Path, metavar="DIR", help="write a top-down map and a graph picture")
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    add_run_options(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from hsgon_local.agent.assembly import make_agent, make_backend
    from hsgon_local.bench.provenance import provenance
    from hsgon_local.cli import UserError
    from hsgon_local.evaluation.runs import close_environment, make_environment, run_configured_episode

    if len(args.target) > MAX_TARGET or not args.target.strip():
        raise UserError(f"--target must be an object type name of 1..{MAX_TARGET} characters (e.g. Bread)")
    out = check_output_file(args.out, "--out") if args.out else None
    viz = check_output_dir(args.viz, "--viz") if args.viz else None
    config = episode_config(args)
    record = provenance(config)  # resolves and hashes every model file before the episode starts
    env = make_environment(config.environment)
    try:
        scenes = getattr(env, "scenes", None)  # the offline world checks the name (and suggests) before models load
        scene = scenes[args.scene] if scenes is not None else None
        backend = make_backend(config)
        agent = make_agent(backend)
        name = scene.name if scene is not None else args.scene
        spec = EpisodeSpec(name, args.target, f"{name}/{args.target}", seed=config.seed)
        result = run_configured_episode(env, backend, spec, agent=agent)
    finally:
        close_environment(env)
    if out:
        body = {**result.to_json(with_timing=False), "provenance": record}
        write_atomic(out, json.dumps(body, indent=2, sort_keys=True, allow_nan=False) + "\n")
    if viz and scene is not None:
        write_pictures(viz, scene, agent, result, env.trajectory)  # type: ignore[attr-defined]
    if args.json:
        emit_json({**result.to_json(), "backend": backend.describe(), "provenance": record})
    else:
        print(story(result, backend.describe()))
    return 0


def write_pictures(folder: Path, scene, agent: HSGONAgent, result: EpisodeResult, trace) -> None:
    from hsgon_local.bench.viz import graph_picture, scene_map

    folder.mkdir(parents=True, exist_ok=True)
    name = f"{result.spec.scene}_{result.spec.target}_{result.ranker}_{result.setting}"
    scene_map(scene, path=trace, graph=agent.graph, target=result.spec.target, steps=result.steps).save(
        folder / f"{name}_map.png")
    title = f"{result.spec.target} in {result.spec.scene}: {'found' if result.success else 'not found'}"
    graph_picture(agent.graph, title).save(folder / f"{name}_graph.png")


def story(result: EpisodeResult, backend: dict[str, str]) -> str:
    spec = result.spec
    lines = [f"Looking for {spec.target} in {spec.scene} ({result.setting}, ranker {backend['ranker']}, "
             f"backend {backend['profile']}: encoder {backend['text_encoder']}, perception {backend['perception']})."]
    for step in result.steps:
        goal = step["goal"]
        if step["kind"] == "explore":
            where = "a frontier of the map it has seen" if "blocked" in step else "the least-observed area"
            choice = f"no unvisited workspace left, so it explores {where}"
        else:
            choice = f"it heads for {goal['name']} ({goal['id']}, score {goal['score']:.3f})"
            if step["runner_up"]:
                runner = step["runner_up"]
                choice += f" over {runner['name']} ({runner['id']}, {runner['score']:.3f})"
        if step.get("blocked"):  # observed map only: the world refused a step of the agent's own path
            stop = " (a step of its path was not reachable: blocked there)"
        else:
            stop = " (stopped by the per-step distance limit)" if step["cut"] else ""
        walked = f"walks {step['walked']:.2f} m{stop}"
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
