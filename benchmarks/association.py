"""Instance association against the ground truth: graph object nodes vs the true instances seen.

Runs oracle-perception episodes (semantic ranker) of an episode file twice: with the instance
association of a baseline revision of ``hsgon_local/graph.py`` (loaded from git) and with the
working tree's. A tap on the detector records which true instance owns most of each detection's
mask (the ground-truth channel the oracle reads anyway); the agent and the graph never see it.
Per episode it counts graph object nodes and the distinct true instances they were built from:

- duplicate rate: nodes per true instance - 1 (pooled over every instance of every episode), and
  the share of true instances split into more than one node;
- merge rate: the share of nodes built from more than one true instance.

    .venv/bin/python benchmarks/association.py [--scenes FILE] [--every K] [--settings constrained,unconstrained]
        [--baseline-rev REV] [--out benchmarks/reports/association.md]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder
from hsgon_local.adapters.oracle.perception import OracleDetector, OracleSegmenter, OracleWorkspaceLVLM

from hsgon_local.agent.hsgon_agent import HSGONAgent
from hsgon_local.bench.latency import cpu_description
from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import SETTINGS, EpisodeSpec, run_episode
from hsgon_local.graph import scene_graph as current_graph
from hsgon_local.perception.pipeline import Perception
from hsgon_local.ranking.rankers import SemanticRanker
from hsgon_local.types import Detection, GroundTruth, Observation
from hsgon_local.world.scenes import default_scenes_path, load_scenes

BASELINE_REV = "01442ee"  # the last commit before the association fix of issue 12, item 4


def true_instance(truth: GroundTruth, detection: Detection) -> str | None:
    """The simulator id owning most of the detection's mask: what the detection really is."""
    values = truth.instance_mask[detection.mask] if detection.mask is not None else truth.instance_mask.ravel()[:0]
    values = values[values >= 0]
    return truth.object_ids[int(np.bincount(values).argmax())] if len(values) else None


class TruthTap:
    """A Detector that passes the inner one's detections through and remembers their true instances."""

    def __init__(self, inner: OracleDetector) -> None:
        self.inner, self.name = inner, inner.name
        self.last: list[tuple[Detection, str | None]] = []

    def detect(self, observation: Observation) -> list[Detection]:
        detections = self.inner.detect(observation)
        assert observation.ground_truth is not None
        self.last = [(d, true_instance(observation.ground_truth, d)) for d in detections]
        return detections


@dataclass
class Tally:
    node_truth: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    instance_nodes: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    instance_label: dict[str, str] = field(default_factory=dict)


class TracedGraph:
    """A graph wrapper: merges (through ``convert``) and files each local object's true instance under
    the node it became. Everything else is the wrapped graph's."""

    def __init__(self, graph: Any, tap: TruthTap, convert: Callable[[Any], Any]) -> None:
        self.graph, self.tap, self.convert, self.tally = graph, tap, convert, Tally()

    def merge(self, local: Any, association: Any = None) -> Any:
        assert association is None, "oracle perception: the merge associates (a baseline graph can't take one)"
        report = self.graph.merge(self.convert(local))
        for drop, keep in getattr(report, "fused_objects", {}).items():
            self.tally.node_truth[keep] |= self.tally.node_truth.pop(drop, set())
            for nodes in self.tally.instance_nodes.values():
                if drop in nodes:
                    nodes.discard(drop)
                    nodes.add(keep)
        for obj, node_id, instance in zip(local.objects, report.object_ids, self._instances(local), strict=True):
            if instance is not None:
                self.tally.node_truth[node_id].add(instance)
                self.tally.instance_nodes[instance].add(node_id)
                self.tally.instance_label[instance] = obj.name
        return report

    def _instances(self, local: Any) -> list[str | None]:
        """Local objects are the frame's detections in order, less those with no depth: walk both."""
        found, pending = [], iter(self.tap.last)
        for obj in local.objects:
            for detection, instance in pending:
                if detection.label == obj.name and tuple(detection.box) == tuple(obj.box):
                    found.append(instance)
                    break
            else:
                raise AssertionError("a local object matches no detection of its frame")
        return found

    def __getattr__(self, name: str) -> Any:
        return getattr(self.graph, name)


class TracingAgent(HSGONAgent):
    """The real agent with a traced graph of the chosen implementation."""

    def __init__(self, perception: Perception, ranker: Any, tap: TruthTap, graph_module: ModuleType) -> None:
        super().__init__(perception, ranker)
        self.tap, self.graph_module = tap, graph_module

    def reset(self, *args: Any, **kwargs: Any) -> None:
        super().reset(*args, **kwargs)
        convert = (lambda local: local) if self.graph_module is current_graph else baseline_converter(self.graph_module)
        self.graph = TracedGraph(self.graph_module.HierarchicalSceneGraph(), self.tap, convert)  # type: ignore[assignment]


def baseline_converter(module: ModuleType) -> Callable[[Any], Any]:
    """Today's local graph in the baseline module's types, clouds rebuilt by its own ``PointCloud``
    (from the same bounded points it would have kept), so the baseline matches as it did."""

    def convert(local: Any) -> Any:
        objects = [module.LocalObject(o.name, o.box, module.PointCloud.of(o.points), o.workspace_name, o.embedding)
                   for o in local.objects]
        workspaces = [module.LocalWorkspace(w.name, w.box, module.PointCloud.of(w.points), w.embedding)
                      for w in local.workspaces]
        return module.LocalSceneGraph(objects, workspaces, dict(local.edges))

    return convert


def load_baseline(rev: str) -> ModuleType:
    source = subprocess.run(["git", "show", f"{rev}:hsgon_local/graph.py"], capture_output=True, text=True, check=True)
    path = Path("/tmp") / f"hsgon_graph_{rev}.py"
    path.write_text(source.stdout)
    spec = importlib.util.spec_from_file_location(f"hsgon_graph_{rev}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while building the classes
    spec.loader.exec_module(module)
    return module


def run(env: OfflineEnvironment, ranker: SemanticRanker, module: ModuleType, episodes: list[EpisodeSpec],
        settings: list[str], image_encoder: Any = None) -> list[dict[str, Any]]:
    tap = TruthTap(OracleDetector())
    perception = Perception(tap, OracleWorkspaceLVLM(), OracleSegmenter(), image_encoder)
    agent = TracingAgent(perception, ranker, tap, module)
    rows = []
    for spec in episodes:
        for setting in settings:
            run_episode(env, agent, spec, SETTINGS[setting])
            tally = agent.graph.tally  # type: ignore[attr-defined]
            rows.append({"episode": spec.episode_id, "setting": setting, "nodes": len(agent.graph.objects),
                         "instances": len(tally.instance_nodes),
                         "splits": {i: len(n) for i, n in tally.instance_nodes.items()},
                         "labels": dict(tally.instance_label),
                         "merged_nodes": sum(len(t) > 1 for t in tally.node_truth.values()),
                         "merged_labels": [tally.instance_label[next(iter(t))] for t in tally.node_truth.values()
                                           if len(t) > 1]})
    return rows


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    splits = [n for row in rows for n in row["splits"].values()]
    nodes = sum(row["nodes"] for row in rows)
    split_labels: Counter[str] = Counter()
    merged_labels: Counter[str] = Counter()
    for row in rows:
        split_labels.update(row["labels"][i] for i, n in row["splits"].items() if n > 1)
        merged_labels.update(row["merged_labels"])
    return {
        "episodes": len(rows), "instances": len(splits), "nodes": nodes,
        "duplicate_rate": float(np.mean(splits)) - 1.0, "split_share": float(np.mean([n > 1 for n in splits])),
        "merge_rate": sum(row["merged_nodes"] for row in rows) / max(1, nodes),
        "node_per_instance_episode": float(np.mean([row["nodes"] / max(1, row["instances"]) for row in rows])),
        "split_labels": split_labels, "merged_labels": merged_labels,
    }


def markdown(results: dict[str, dict[str, Any]], command: str, seconds: dict[str, float], baseline: str) -> str:
    lines = ["# Instance association: graph object nodes vs true instances (oracle perception)", "",
             f"`{command}`", "",
             f"Machine: {cpu_description()['model']}, {os.cpu_count()} cores shared with other jobs, Python "
             f"{platform.python_version()}; seconds are wall time.", "",
             "Semantic ranker, oracle perception (COCO-80 types), the protocol's scans. A true instance counts as "
             "seen when a detection with depth was mostly its pixels; its nodes are the graph nodes those detections "
             "merged into. Each implementation drives its own episodes (its graph steers the agent).", "",
             "| association | episodes | true instances seen | object nodes | duplicate rate (nodes/instance - 1) "
             "| instances split (>1 node) | merge rate (nodes of >1 instance) | seconds |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s in results.items():
        lines.append(f"| {name} | {s['episodes']} | {s['instances']} | {s['nodes']} | {s['duplicate_rate']:.3f} | "
                     f"{s['split_share']:.1%} | {s['merge_rate']:.1%} | {seconds[name]:.0f} |")
    lines += [""]
    for title, key in (("split instances", "split_labels"), ("nodes holding more than one instance", "merged_labels")):
        lines += [f"Labels of the {title} (count over all episodes):", "",
                  "| label | " + " | ".join(results) + " |", "|---|" + "---:|" * len(results)]
        labels = sorted({label for s in results.values() for label in s[key]},
                        key=lambda label: (-max(s[key][label] for s in results.values()), label))
        lines += [f"| {label} | " + " | ".join(str(s[key][label]) for s in results.values()) + " |" for label in labels]
        lines.append("")
    lines += [f"Baseline: `hsgon_local/graph.py` at `{baseline}` (voxel overlap >= 10 % on the bounded sample, or "
              "centroids within 0.25 m). After: the five rules of the module docstring (overlap and proximity as "
              "before but on full-resolution occupancy, plus contact of compatible parts, containment and stacked "
              "parts, and a grown node fused with any older node it now associates with).", ""]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=default_scenes_path())
    parser.add_argument("--episode-file", type=Path, default=Path("benchmarks/episodes_ithor_v1.json"))
    parser.add_argument("--every", type=int, default=1, help="take every K-th episode of the file")
    parser.add_argument("--settings", default="constrained,unconstrained")
    parser.add_argument("--baseline-rev", default=BASELINE_REV)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/reports/association.md"))
    parser.add_argument("--image-encoder", type=Path, default=None, metavar="OPENCLIP_FOLDER",
                        help="compare today's association with and without this OpenCLIP image encoder (the run role "
                             "--image-encoder openclip-image) instead of against the baseline revision")
    args = parser.parse_args()
    episodes = load_episodes(args.episode_file)[:: args.every]
    settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    env = OfflineEnvironment(load_scenes(args.scenes))
    ranker = SemanticRanker(MiniLMTextEncoder())
    results, seconds = {}, {}
    if args.image_encoder is not None:
        from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder

        encoder = OpenClipImageEncoder(args.image_encoder, threads=1)
        variants: list[tuple[str, ModuleType, Any]] = [
            ("names and geometry", current_graph, None),
            (f"with image embeddings ({args.image_encoder.name})", current_graph, encoder)]
    else:
        variants = [(f"before ({args.baseline_rev})", load_baseline(args.baseline_rev), None),
                    ("after", current_graph, None)]
    for name, module, image_encoder in variants:
        started = time.perf_counter()
        results[name] = summary(run(env, ranker, module, episodes, settings, image_encoder))
        seconds[name] = time.perf_counter() - started
        print(name, {k: v for k, v in results[name].items() if not k.endswith("labels")}, file=sys.stderr)
    command = " ".join(["benchmarks/association.py", *sys.argv[1:]])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(results, command, seconds, args.baseline_rev))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
