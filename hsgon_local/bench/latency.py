"""``hsgon bench latency``: what each component of a configured pipeline costs, measured one at a time.

Components: ``detect``, ``lvlm``, ``segment`` (the perception adapters), ``encode`` (the text encoder, its
cache off), ``rank`` (the ranker; a model ranker's first decision of an episode and its follow-up decision
apart), ``graph`` (local graph and merge into the hierarchical scene graph), ``plan`` (A* on the reachable
grid) and ``render`` (the offline world's renderer). Each is measured in a fresh Python process so its peak
resident memory (``ru_maxrss``) is its own: load ("cold") time, one first call, then K warm calls on real
inputs: iTHOR frames rendered by the offline world (the built-in scenes, or ``--scenes``), oracle detections
and workspace names of those frames as the LVLM's and segmenter's inputs, and ground-truth receptacle graphs
of the same iTHOR scenes (``hsgon_local.world.receptacles``) for ranking and encoding.

``--cpus N`` pins every measuring process to N cores (``os.sched_setaffinity``), sets the thread count of
numpy's pools (OMP/OpenBLAS/MKL variables), of onnxruntime and llama.cpp (the run configuration's
``threads`` fields) and of torch, so "2 cores" means the same on any machine. The report records the CPU
model and flags, the load average before and after, and the resolved configuration (``provenance``).
What it refuses, before any measuring process starts: an unknown or repeated component, a component the
run does not have, ``--repeat`` outside 1..1000, ``--cpus`` beyond the cores this process may use, an
environment other than the offline world, and an output folder it can't write.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hsgon_local.config.run_config import RunConfig
from hsgon_local.types.errors import UserError
from hsgon_local.types.files import replacing
from hsgon_local.types.interfaces import ModelBacked

COMPONENTS = ("detect", "lvlm", "segment", "encode", "rank", "graph", "plan", "render")
ROLE_OF = {"detect": "detector", "lvlm": "lvlm", "segment": "segmenter", "encode": "text_encoder", "rank": "ranker"}
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")
REPORT_FORMAT = "hsgon_latency/v1"
MAX_REPEAT = 1000
CHILD_TIMEOUT_S = 1800.0  # one component's process; a model that hangs is killed and reported, not waited on
SCAN_YAWS = tuple(range(0, 360, 30))
SCENES_MEASURED = 2  # scenes whose start scans give the frames (2 x 12 views)
FLAGS_OF_INTEREST = ("sse4_2", "avx", "avx2", "fma", "f16c", "bmi2", "avx512f", "avx512_vnni", "avx512_bf16",
                     "amx_tile", "amx_int8", "amx_bf16")
TARGETS = ("Bread", "Apple", "Mug", "Knife", "Tomato", "Book", "CellPhone", "Pillow", "Laptop", "Cup")


class LatencyError(UserError, ValueError):
    """A ``bench latency`` request that can't be measured; names the option."""


@dataclass(frozen=True)
class LatencyRequest:
    config: RunConfig
    components: tuple[str, ...]
    repeat: int = 10
    cpus: int | None = None


# ---------------------------------------------------------------- checks and the process's CPUs


def check_components(text: str | Sequence[str]) -> tuple[str, ...]:
    items = [c.strip() for c in (text.split(",") if isinstance(text, str) else text)]
    if not items or any(not c for c in items):
        raise LatencyError(f"--components needs a comma list without empty items, from {','.join(COMPONENTS)}")
    unknown = [c for c in items if c not in COMPONENTS]
    if unknown:
        raise LatencyError(f"--components: unknown {', '.join(unknown)[:200]}; choose from {','.join(COMPONENTS)}")
    repeated = sorted({c for c in items if items.count(c) > 1})
    if repeated:
        raise LatencyError(f"--components lists {', '.join(repeated)} more than once")
    return tuple(items)


def check_request(request: LatencyRequest) -> LatencyRequest:
    if not 1 <= request.repeat <= MAX_REPEAT:
        raise LatencyError(f"--repeat must be 1..{MAX_REPEAT} warm calls, got {request.repeat}")
    if request.config.environment.type != "offline":
        raise LatencyError("bench latency renders its inputs in the offline world: drop --env "
                           f"{request.config.environment.type}")
    measured = {ROLE_OF[c] for c in request.components if c in ROLE_OF} | ({"text_encoder"} if "rank" in
                                                                           request.components else set())
    remote = [role for role in sorted(measured) if getattr(request.config, role).type_name.startswith("openai")]
    if remote and not os.environ.get("OPENAI_API_KEY", "").strip():
        raise LatencyError(f"the openai {', '.join(remote)} need(s) an API key and OPENAI_API_KEY is not set: export "
                           "OPENAI_API_KEY=<your key> (a local OpenAI-compatible server accepts any value)")
    available = available_cpus()
    if request.cpus is not None and not 1 <= request.cpus <= len(available):
        raise LatencyError(f"--cpus must be 1..{len(available)} (the cores this process may use), got {request.cpus}")
    return request


def available_cpus() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def pinned_config(config: RunConfig, threads: int) -> RunConfig:
    """Every adapter's ``threads`` field set to the pinned core count."""
    roles = {}
    for role, adapter in config.adapters().items():
        if hasattr(adapter, "threads"):
            roles[role] = adapter.with_field("threads", threads)
    return replace(config, **roles)


def thread_environment(threads: int) -> dict[str, str]:
    return {name: str(threads) for name in THREAD_VARIABLES}


def cpu_description() -> dict[str, Any]:
    model, flags = platform.processor() or platform.machine(), frozenset()
    try:
        from hsgon_local.models.tools.cpu_features import CPUINFO, parse_flags

        text = Path(CPUINFO).read_text(errors="replace")
        flags = parse_flags(text)
        model = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")),
                     model)
    except (OSError, ImportError):
        pass
    return {"model": model, "logical_cpus": os.cpu_count(), "flags": [f for f in FLAGS_OF_INTEREST if f in flags],
            "flag_count": len(flags), "python": platform.python_version()}


# ---------------------------------------------------------------- the parent: one process per component


def measure(request: LatencyRequest, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The whole report as data; every component in its own process."""
    from hsgon_local.bench.provenance import provenance

    request = check_request(request)
    cpus = available_cpus()[: request.cpus] if request.cpus else available_cpus()
    config = pinned_config(request.config, len(cpus)) if request.cpus else request.config
    record = provenance(config)  # resolves and hashes every model file now: a missing one stops us here
    present = {c for c in request.components if c not in ROLE_OF or getattr(config, ROLE_OF[c]) is not None}
    load_before = os.getloadavg()
    started = time.perf_counter()
    components: dict[str, Any] = {}
    for name in request.components:
        if progress:
            progress(name)
        components[name] = run_child(config, name, request.repeat, cpus) if name in present else {"error": "absent"}
    return {
        "format": REPORT_FORMAT,
        "repeat": request.repeat,
        "cpus": {"requested": request.cpus, "pinned": cpus if request.cpus else None, "threads": len(cpus)},
        "machine": cpu_description(),
        "load_average": {"before": [round(x, 2) for x in load_before], "after": [round(x, 2) for x in os.getloadavg()]},
        "seconds": round(time.perf_counter() - started, 3),
        "provenance": record,
        "components": components,
    }


def run_child(config: RunConfig, component: str, repeat: int, cpus: list[int]) -> dict[str, Any]:
    payload = json.dumps({"config": config.to_dict(), "component": component, "repeat": repeat, "cpus": cpus})
    env = {**os.environ, **thread_environment(len(cpus)), "PYTHONHASHSEED": "0"}
    try:
        done = subprocess.run([sys.executable, "-m", "hsgon_local.bench.latency"], input=payload, capture_output=True,
                              text=True, timeout=CHILD_TIMEOUT_S, env=env, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"did not finish within {CHILD_TIMEOUT_S:.0f} s (killed)"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"the measuring process failed (exit {done.returncode}): {tail[:300]}"}
    return json.loads(lines[-1])


# ---------------------------------------------------------------- the child: measure one component


def summarise(samples: Sequence[float]) -> dict[str, Any]:
    ordered = sorted(samples)
    p90 = ordered[min(len(ordered) - 1, math.ceil(0.9 * len(ordered)) - 1)]
    return {"n": len(ordered), "median_s": round(statistics.median(ordered), 6), "p90_s": round(p90, 6),
            "min_s": round(ordered[0], 6), "max_s": round(ordered[-1], 6)}


def peak_rss_mib() -> float:
    import resource

    scale = 1024.0 if sys.platform != "darwin" else 1024.0 * 1024.0  # Linux: KiB; macOS: bytes
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale, 1)


def timed(call: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    value = call()
    return time.perf_counter() - start, value


def model_bytes(adapter: Any) -> int | None:
    from hsgon_local.models.files import resolve_model

    total, found = 0, False
    for name, (value, role) in adapter.model_files().items():
        if not value:
            continue
        path = resolve_model(value, role, name)
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
        total += sum(p.stat().st_size for p in files)
        found = True
    return total if found else None


class Inputs:
    """Real inputs: the start scans of the first scenes, their oracle perception and receptacle graphs."""

    def __init__(self, config: RunConfig) -> None:
        from hsgon_local.evaluation.runs import make_environment
        from hsgon_local.types import Pose

        self.config = config
        self.env = make_environment(config.environment)
        self.scenes = [self.env.scenes[name] for name in sorted(self.env.scenes)[:SCENES_MEASURED]]  # type: ignore[attr-defined]
        self.frames = []
        for scene in self.scenes:
            start = scene.agent_start
            self.env.reset(scene.name, Pose(start.x, start.y, start.z, 0.0, config.environment.horizon))
            for _ in SCAN_YAWS:
                self.frames.append(self.env.observe())
                self.env.rotate(30.0)
        self.depth_range = _depth_range(config)

    def perceived(self) -> list[tuple[Any, list, dict[int, str]]]:
        """(observation, oracle detections, oracle workspace names) per frame."""
        from hsgon_local.adapters.oracle.perception import OracleDetector, OracleWorkspaceLVLM

        detector, lvlm = OracleDetector(), OracleWorkspaceLVLM()
        out = []
        for frame in self.frames:
            detections = detector.detect(frame)
            out.append((frame, detections, lvlm.infer(frame, detections) if detections else {}))
        return out

    def graphs(self) -> list[tuple[str, Any, Any]]:
        """(target name, first-scan graph: half the workspaces, full graph) per scene."""
        from hsgon_local.types.vocabulary import natural_name
        from hsgon_local.world.receptacles import receptacle_graph

        out = []
        for scene in self.scenes:
            present = {o.type for o in scene.objects}
            target = next((t for t in TARGETS if t in present), scene.objects[0].type)
            full = receptacle_graph(scene, exclude_types=[target])
            half = receptacle_graph(scene, max_workspaces=max(1, math.ceil(len(full.workspaces) / 2)),
                                    exclude_types=[target])
            out.append((natural_name(target), half, full))
        return out


def _depth_range(config: RunConfig) -> float | None:
    from hsgon_local.types.protocol import SETTINGS

    return SETTINGS[config.protocol.setting].depth_range


def _build(config: RunConfig, role: str) -> tuple[float, Any]:
    from hsgon_local.config.adapter_registry import BuildContext

    context = BuildContext(seed=config.seed)
    if role in ("ranker",) and _needs_encoder(config.ranker):
        encoder = config.text_encoder.build(context)  # built before the clock: not the ranker's load
        context = BuildContext(text_encoder=encoder, seed=config.seed)
    return timed(lambda: getattr(config, role).build(context))


def _needs_encoder(adapter: Any) -> bool:
    return adapter.type_name in ("semantic", "nonhier") or not isinstance(adapter, ModelBacked)


def _cycle(items: Sequence[Any], count: int) -> list[Any]:
    return [items[i % len(items)] for i in range(count)]


def _calls(first: Callable[[Any], Any], items: Sequence[Any], repeat: int) -> tuple[float, list[float]]:
    """The first call on items[0], then ``repeat`` warm calls cycling through the items."""
    first_s, _ = timed(lambda: first(items[0]))
    warm = [timed(lambda item=item: first(item))[0] for item in _cycle(items[1:] or items, repeat)]
    return first_s, warm


def child_detect(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    cold, detector = _build(config, "detector")
    first, warm = _calls(detector.detect, inputs.frames, repeat)
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "per_call": "one frame",
            "adapter": config.detector.label(), "model_bytes": model_bytes(config.detector)}


def child_lvlm(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    items = [(frame, detections) for frame, detections, _ in inputs.perceived() if detections]
    from hsgon_local.types.interfaces import usage_of

    cold, lvlm = _build(config, "lvlm")
    first, _ = timed(lambda: lvlm.infer(*items[0]))
    usage_of(lvlm)  # the first call's requests are not the warm calls'
    warm_items = _cycle(items[1:] or items, repeat)
    warm = [timed(lambda item=item: lvlm.infer(*item))[0] for item in warm_items]
    requests = usage_of(lvlm).get("requests", 0.0)
    objects = sum(len(d) for _, d in warm_items)
    mode = config.lvlm.to_dict().get("mode", "per_object")
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": config.lvlm.label(),
            "per_call": f"one frame's detections ({objects / len(warm_items):.1f} objects on average, {mode})",
            "model_bytes": model_bytes(config.lvlm), "objects": objects, "requests": requests,
            "per_request_s": round(sum(warm) / requests, 6) if requests else None,
            "per_object_s": round(sum(warm) / objects, 6) if objects else None}


def child_segment(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    items = [(frame, detections, sorted(set(names.values()))) for frame, detections, names in inputs.perceived() if names]
    cold, segmenter = _build(config, "segmenter")

    def segment(item: tuple[Any, list, list[str]]) -> Any:
        frame, detections, names = item
        if hasattr(segmenter, "use_detections"):
            segmenter.use_detections(detections)  # as the agent hands them over (a segmenter refining boxes)
        return segmenter.segment(frame, names)

    first, warm = _calls(segment, items, repeat)
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": config.segmenter.label(),
            "per_call": "one frame's workspace names", "model_bytes": model_bytes(config.segmenter)}


def child_encode(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    texts = []
    for target, _, full in inputs.graphs():
        names = sorted({n.name for n in full.workspaces.values()} | {n.name for n in full.objects.values()})
        texts.append([target, *names])
    cold, encoder = _build(config, "text_encoder")

    def encode(batch: list[str]) -> Any:
        if hasattr(encoder, "clear_cache"):
            encoder.clear_cache()  # the model's cost, not the cache's
        return encoder.encode(batch)

    first, warm = _calls(encode, texts, repeat)
    size = statistics.mean(len(t) for t in texts)
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": config.text_encoder.label(),
            "per_call": f"{size:.0f} texts (a scene's names), cache off", "model_bytes": model_bytes(config.text_encoder)}


def child_rank(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    from hsgon_local.types.interfaces import Resettable

    graphs = inputs.graphs()
    cold, ranker = _build(config, "ranker")
    episodes = _cycle(graphs, repeat + 1)
    fresh, follow = [], []
    for index, (target, half, full) in enumerate(episodes):
        if isinstance(ranker, Resettable):
            ranker.reset(config.seed)  # a new episode: per-episode state (a KV cache) starts empty
        seconds, ranking = timed(lambda t=target, h=half: ranker.rank(t, h, set()))
        visited = {ranking.best.node_id} if ranking.best is not None else set()
        again, _ = timed(lambda t=target, f=full, v=visited: ranker.rank(t, f, v))
        if index == 0:
            first = seconds
            continue
        fresh.append(seconds)
        follow.append(again)
    result = {"cold_s": cold, "first_call_s": first, "warm": summarise(fresh + follow),
              "adapter": config.ranker_label(), "per_call": "one decision on an iTHOR receptacle graph",
              "model_bytes": model_bytes(config.ranker)}
    if isinstance(config.ranker, ModelBacked):
        result["variants"] = {"fresh": summarise(fresh), "follow_up": summarise(follow)}
    return result


def child_graph(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    from hsgon_local.adapters.oracle.perception import OracleSegmenter
    from hsgon_local.graph.local_graph import build_local_graph, detection_clouds
    from hsgon_local.graph.scene_graph import HierarchicalSceneGraph

    segmenter = OracleSegmenter()
    frames = [(f, d, n, segmenter.segment(f, sorted(set(n.values()))) if n else []) for f, d, n in inputs.perceived()]
    state = {"graph": HierarchicalSceneGraph()}

    def integrate(item: tuple[int, Any]) -> Any:
        index, (frame, detections, names, segments) = item
        if index % len(SCAN_YAWS) == 0:
            state["graph"] = HierarchicalSceneGraph()  # a new scan: the graph one 360-degree scan builds
        clouds = detection_clouds(frame, detections, inputs.depth_range)
        local = build_local_graph(frame, detections, names, segments, inputs.depth_range, object_clouds=clouds)
        return state["graph"].merge(local)

    cold, _ = timed(HierarchicalSceneGraph)
    items = list(enumerate(frames))
    first, warm = _calls(integrate, items, repeat)
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": "hsg",
            "per_call": "one frame: local graph + merge", "model_bytes": None}


def child_plan(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    from hsgon_local.mapping.grid import ReachableGrid

    scene = inputs.scenes[0]
    cold, grid = timed(lambda: ReachableGrid(scene.reachable, scene.grid_size))
    start = grid.nearest(scene.agent_start.x, scene.agent_start.z)
    step = max(1, len(grid.points) // max(1, repeat + 1))
    goals = [tuple(grid.points[(i * step) % len(grid.points)]) for i in range(repeat + 1)]
    first, warm = _calls(lambda goal: grid.path(start, goal), goals, repeat)
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": "A*",
            "per_call": f"one path on a {len(grid.points)}-point grid", "model_bytes": None}


def child_render(config: RunConfig, inputs: Inputs, repeat: int) -> dict[str, Any]:
    from hsgon_local.world.render import Renderer

    scene = inputs.scenes[0]
    cold, renderer = timed(lambda: Renderer(scene, inputs.env.intrinsics))  # type: ignore[attr-defined]
    poses = [frame.pose for frame in inputs.frames[: len(SCAN_YAWS)]]
    first, warm = _calls(renderer.render, poses, repeat)
    size = inputs.env.intrinsics  # type: ignore[attr-defined]
    return {"cold_s": cold, "first_call_s": first, "warm": summarise(warm), "adapter": "offline box renderer",
            "per_call": f"one {size.width}x{size.height} frame", "model_bytes": None}


CHILDREN: dict[str, Callable[[RunConfig, Inputs, int], dict[str, Any]]] = {
    "detect": child_detect, "lvlm": child_lvlm, "segment": child_segment, "encode": child_encode,
    "rank": child_rank, "graph": child_graph, "plan": child_plan, "render": child_render,
}


def child_main() -> int:
    """The measuring process: pin, prepare the inputs, note the memory, measure one component."""
    try:
        request = json.loads(sys.stdin.read())
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, set(request["cpus"]))
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(len(request["cpus"]))
        config = RunConfig.from_dict(request["config"], "latency request", recorded=True)
        inputs = Inputs(config)
        baseline = peak_rss_mib()
        result = CHILDREN[request["component"]](config, inputs, int(request["repeat"]))
        result.update({"baseline_rss_mib": baseline, "peak_rss_mib": peak_rss_mib(),
                       "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None})
        result["cold_s"] = round(result["cold_s"], 6)
        result["first_call_s"] = round(result["first_call_s"], 6)
        print(json.dumps(result, sort_keys=True, allow_nan=False))
        return 0
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - reported to the parent as this component's error
        print(f"{type(exc).__name__}: {str(exc)[:400]}", file=sys.stderr)
        return 1


# ---------------------------------------------------------------- the report


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


def served_by(role: dict[str, Any]) -> str:
    """What served a role, where its configuration says it was not the provider its model name suggests: an
    OpenAI-backend role whose ``base_url`` is this machine was answered by a loopback server (our benchmarks' is
    the fake of tests/adapters), not by OpenAI's model; empty otherwise."""
    from urllib.parse import urlsplit

    url = role.get("base_url") if str(role.get("type", "")).startswith("openai") else None
    if not url or urlsplit(str(url)).hostname not in {h.strip("[]") for h in LOOPBACK_HOSTS}:
        return ""
    return f"loopback server, not {role.get('model', 'the named model')}"


def _roles_served(config: dict[str, Any]) -> dict[str, str]:
    return {role: served_by(config.get(role) or {}) for role in ("detector", "lvlm", "segmenter", "ranker")}


COMPONENT_ROLES = {"detect": "detector", "lvlm": "lvlm", "segment": "segmenter", "rank": "ranker"}


def markdown(report: dict[str, Any], command: str) -> str:
    machine, cpus = report["machine"], report["cpus"]
    config = report["provenance"]["config"]
    pinned = f"pinned to CPUs {cpus['pinned']}" if cpus["pinned"] else "not pinned"
    lines = [
        f"# Latency per component: {config['backend']} backend, {config['perception']} perception, "
        f"{config['ranker_choice']} ranker",
        "",
        f"`{command}`",
        "",
        f"Machine: {machine['model']}, {machine['logical_cpus']} logical CPUs ({', '.join(machine['flags'])}), Python "
        f"{machine['python']}; {pinned}, {cpus['threads']} thread(s) per library. Load average (1, 5, 15 min) before "
        f"{', '.join(map(str, report['load_average']['before']))}, after "
        f"{', '.join(map(str, report['load_average']['after']))}. Each component ran in its own process: cold = "
        f"building the adapter (model load), then one first call and {report['repeat']} warm calls; peak RSS is that "
        "process's `ru_maxrss` (inputs included; 'own' subtracts the RSS before the adapter was built).",
        "",
        "| component | adapter | per call | cold s | first call ms | warm median ms | warm p90 ms | peak RSS MiB "
        "(own) | model MB |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    served = _roles_served(config)
    for name, entry in report["components"].items():
        note = served.get(COMPONENT_ROLES.get(name, ""), "")
        lines.extend(_rows(name, {**entry, "adapter": f"{entry['adapter']} ({note})"} if note and "adapter" in entry
                           else entry))
    lines += ["", "The machine may be shared: the load average above says how busy it was. Figures are medians of "
              "warm calls, so they move less than means; rerun the command to refresh them.", ""]
    return "\n".join(lines)


def _rows(name: str, entry: dict[str, Any]) -> list[str]:
    if "error" in entry:
        return [f"| {name} | - | - | - | - | - | - | - | {entry['error']} |"]
    size = f"{entry['model_bytes'] / 1e6:.1f}" if entry.get("model_bytes") else "-"
    own = entry["peak_rss_mib"] - entry["baseline_rss_mib"]
    common = (f"{entry['cold_s']:.3f} | {1000 * entry['first_call_s']:.2f}",
              f"{entry['peak_rss_mib']:.0f} ({own:.0f}) | {size}")
    rows = [_row(name, entry, entry["warm"], common)]
    for variant, stats in entry.get("variants", {}).items():
        rows.append(_row(f"{name}: {variant.replace('_', '-')}", entry, stats, common))
    return rows


def _row(name: str, entry: dict[str, Any], stats: dict[str, Any], common: tuple[str, str]) -> str:
    return (f"| {name} | {entry['adapter']} | {entry['per_call']} | {common[0]} | {1000 * stats['median_s']:.2f} | "
            f"{1000 * stats['p90_s']:.2f} | {common[1]} |")


def bar_chart(report: dict[str, Any], path: Path) -> None:
    """Warm median per component (p90 as a whisker), log scale, as a PNG (Pillow)."""
    from PIL import Image, ImageDraw

    rows = []
    for name, entry in report["components"].items():
        if "error" in entry:
            continue
        rows.append((name, entry["warm"]))
        rows.extend((f"{name}: {v.replace('_', '-')}", s) for v, s in entry.get("variants", {}).items())
    width, left, row_h, top = 820, 190, 30, 40
    image = Image.new("RGB", (width, top + row_h * max(1, len(rows)) + 40), "white")
    draw = ImageDraw.Draw(image)
    config = report["provenance"]["config"]
    draw.text((10, 10), f"warm median ms per call (bar) and p90 (whisker), log scale; {config['backend']}, "
              f"{report['cpus']['threads']} CPU(s)", fill="black")
    low, high = -2.0, max([1.0] + [math.log10(max(1e-5, 1000 * s["p90_s"])) + 0.3 for _, s in rows])

    def x_of(ms: float) -> float:
        return left + (width - left - 20) * (math.log10(max(ms, 10 ** low)) - low) / (high - low)

    for decade in range(int(low), int(math.ceil(high)) + 1):
        x = x_of(10.0 ** decade)
        draw.line([(x, top - 5), (x, top + row_h * len(rows))], fill=(220, 220, 220))
        draw.text((x - 12, top + row_h * len(rows) + 5), f"{10.0 ** decade:g}", fill="gray")
    for i, (name, stats) in enumerate(rows):
        y = top + i * row_h
        median, p90 = 1000 * stats["median_s"], 1000 * stats["p90_s"]
        draw.text((10, y + 8), name, fill="black")
        draw.rectangle([left, y + 5, x_of(median), y + row_h - 5], fill=(70, 120, 190))
        draw.line([(x_of(median), y + row_h / 2), (x_of(p90), y + row_h / 2)], fill="black", width=2)
        draw.text((x_of(p90) + 5, y + 8), f"{median:.2f}", fill="black")
    with replacing(path) as temporary:
        image.save(temporary, format="PNG")


def write_report(report: dict[str, Any], out: Path, command: str, stem: str = "latency") -> dict[str, Path]:
    from hsgon_local.types.files import write_atomic

    paths = {"json": out / f"{stem}.json", "markdown": out / f"{stem}.md", "chart": out / f"{stem}.png"}
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(paths["json"], json.dumps({**report, "command": command}, indent=2, sort_keys=True, allow_nan=False)
                 + "\n")
    write_atomic(paths["markdown"], markdown(report, command))
    bar_chart(report, paths["chart"])
    return paths


if __name__ == "__main__":
    sys.exit(child_main())
