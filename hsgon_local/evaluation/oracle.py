"""The ``oracle`` ranker (the oracle reference: not an optimum) and its config: only the episode runner may fill it.

It reads the evaluator's ``SceneTruth``. Its adapter config builds an empty ``OracleSlot``; the runner
(``hsgon_local.evaluation.runs.run_configured_episode``) fills the slot with an ``OracleRanker`` for one episode
and empties it afterwards, so no agent-side object holds the truth outside an oracle episode, and a slot used
outside the runner fails with a clear error.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from hsgon_local.config.adapter_registry import AdapterConfig, BuildContext, register_adapter
from hsgon_local.evaluation.runner import EpisodeSpec
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.ranking.rankers import sort_candidates  # best first, ties by id (one order for all rankers)
from hsgon_local.types import Candidate, Pose, Ranking
from hsgon_local.types.errors import UserError
from hsgon_local.types.interfaces import Environment, GroundTruthSource, Ranker
from hsgon_local.world.truth import SceneTruth


class OracleOutsideRunnerError(RuntimeError):
    """The oracle ranker was asked to rank by something other than the episode runner."""


class OracleRanker:
    """The oracle reference: the agent's own unvisited workspaces (the semantic ranker's candidates), ordered by the
    true horizontal distance from each to the nearest instance of the target, closest first.

    Built only by ``run_configured_episode`` from the evaluator's ``SceneTruth``; it sees the agent's graph,
    so it is bounded by what the agent perceived, like every other ranker."""

    name = "oracle"

    def __init__(self, truth: SceneTruth, target: str) -> None:
        self.truth = truth
        self.targets = truth.target_positions(target)  # (N, 2) x, z of the target's instances (box centres)

    def distance(self, x: float, z: float) -> float:
        return float(min(((self.targets[:, 0] - x) ** 2 + (self.targets[:, 1] - z) ** 2) ** 0.5))

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        candidates = [Candidate(w.id, w.name, -self.distance(w.position[0], w.position[2]), w.position)
                      for w in graph.workspaces.values() if w.id not in visited]
        return Ranking(sort_candidates(candidates), ranker=self.name)


class OracleSlot:
    """What the ``oracle`` adapter config builds: an empty place the runner fills with an ``OracleRanker`` for
    one episode. Ranking with it empty (outside ``run_configured_episode``) is an error, never a silent guess."""

    name = "oracle"

    def __init__(self) -> None:
        self.oracle: OracleRanker | None = None

    def rank(self, target: str, graph: HierarchicalSceneGraph, visited: set[str]) -> Ranking:
        if self.oracle is None:
            raise OracleOutsideRunnerError(
                "the oracle ranker is an evaluator-side reference: only "
                "hsgon_local.evaluation.runs.run_configured_episode builds it (from the environment's ground truth) "
                "for the episode it runs; run the episode through it"
            )
        return self.oracle.rank(target, graph, visited)


@register_adapter("oracle", "ranker")
@dataclass(frozen=True)
class OracleRankerConfig(AdapterConfig):
    """The oracle reference (true distance to the target): it reads the evaluator's ground truth, so ``build()`` gives
    only an empty slot that ``hsgon_local.evaluation.runs.run_configured_episode`` fills for each episode it runs;
    ranking with it anywhere else raises ``OracleOutsideRunnerError``."""

    def build(self, context: BuildContext) -> Any:
        return OracleSlot()


def truth_for_oracle(env: Environment, spec: EpisodeSpec, scan_horizon: float) -> SceneTruth:
    """The evaluator's truth of the episode's scene. A world tells it only once the scene is loaded, so the scene
    is loaded here at the pose ``run_episode`` starts from (its frame is the one the episode begins with)."""
    if not isinstance(env, GroundTruthSource):
        raise UserError(f"--ranker oracle needs the ground truth of the world, and {type(env).__name__} gives none; "
                        "it is a reference for simulated or labelled worlds only")
    start = spec.start or env.start_pose(spec.scene)
    env.reset(spec.scene, Pose(start.x, start.y, start.z, start.yaw, scan_horizon))
    return env.truth()


@contextmanager
def oracle_for_episode(ranker: Ranker, truth: SceneTruth | None, target: str) -> Iterator[None]:
    """Fill the agent's oracle slot (its ranker) for one episode and empty it afterwards, whatever happens."""
    slot = ranker if isinstance(ranker, OracleSlot) else None
    if slot is None or truth is None:
        yield
        return
    slot.oracle = OracleRanker(truth, target)
    try:
        yield
    finally:
        slot.oracle = None
