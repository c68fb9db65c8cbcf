"""One configured episode, the same for ``hsgon episode``, a benchmark worker and a robot integrator.

``make_environment`` builds the world a ``RunConfig`` names, ``make_agent`` the agent over a built
backend, and ``run_configured_episode`` runs one episode under the run's protocol and failure policy.

The ``oracle`` ranker (the upper bound) lives here because only the runner may build it: it reads the
evaluator's ``SceneTruth``. Its adapter config builds an empty ``OracleSlot``; the runner fills the slot
with an ``OracleRanker`` for one episode and empties it afterwards, so no agent-side object holds the
truth outside an oracle episode, and a slot used outside the runner fails with a clear error.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from hsgon_local.agent.hsgon_agent import AgentConfig, HSGONAgent, PerceptionCache
from hsgon_local.config.backends import Backend
from hsgon_local.config.run_config import EnvironmentConfig, RunConfig
from hsgon_local.evaluation.runner import EpisodeResult, EpisodeSpec, run_episode
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.ranking.rankers import FallbackRanker
from hsgon_local.ranking.rankers import _sorted as sort_candidates  # best first, ties by id (one order for all rankers)
from hsgon_local.types import Candidate, Intrinsics, Pose, Ranking
from hsgon_local.types.errors import UserError
from hsgon_local.types.interfaces import Environment, GroundTruthSource
from hsgon_local.types.protocol import SETTINGS
from hsgon_local.world.truth import SceneTruth


class ModelRankerFailure(RuntimeError):
    """A model ranker served none of an episode's decisions and the run's policy is ``fail``.

    Not a ``UserError``: the input may be fine and the server down; the CLI exits 1 and names the cause."""


def make_environment(config: EnvironmentConfig) -> Environment:
    intrinsics = Intrinsics(config.width, config.height, config.fov)
    if config.type == "offline":
        from hsgon_local.envs.offline import OfflineEnvironment
        from hsgon_local.world.scenes import load_scenes

        return OfflineEnvironment(load_scenes(config.scenes), intrinsics)
    if config.type == "ai2thor":
        from hsgon_local.envs.ai2thor import Ai2ThorEnvironment, Ai2ThorOptions

        options = Ai2ThorOptions(platform=config.thor_platform, build=config.thor_build, attach=config.thor_attach,
                                 port=config.thor_port, width=config.width, height=config.height, fov=config.fov,
                                 start_timeout=config.thor_timeout)
        return Ai2ThorEnvironment(options)
    raise UserError(f"--env {config.type!r} is not an environment; use --env offline or --env ai2thor")


def close_environment(env: Environment) -> None:
    """Let a live simulator go (AI2-THOR's controller and its socket); the offline world holds nothing."""
    close = getattr(env, "close", None)
    if callable(close):
        close()


def perception_is_deterministic(config: RunConfig) -> bool:
    """Oracle perception without noise gives the same local graph for the same frame: cacheable."""
    parts = (config.detector, config.lvlm, config.segmenter)
    noisy = (getattr(config.detector, "miss_rate", 0.0) or getattr(config.detector, "jitter", 0)
             or getattr(config.lvlm, "wrong_rate", 0.0))
    return all(p.type_name.startswith("oracle") for p in parts) and not noisy


def make_agent(backend: Backend, cache: PerceptionCache | None = None) -> HSGONAgent:
    protocol = backend.config.protocol
    agent_config = AgentConfig(scan_step_deg=protocol.scan_step_deg, arrive_tolerance=protocol.arrive_tolerance)
    return HSGONAgent(backend.perception, backend.ranker, agent_config, cache=cache)


def run_configured_episode(env: Environment, backend: Backend, spec: EpisodeSpec,
                           cache: PerceptionCache | None = None, agent: HSGONAgent | None = None) -> EpisodeResult:
    config = backend.config
    agent = agent or make_agent(backend, cache)
    truth = _truth_for_oracle(env, spec, config.environment.horizon) if isinstance(agent.ranker, OracleSlot) else None
    with _oracle_for_episode(agent, truth, spec.target):
        result = run_episode(env, agent, spec, SETTINGS[config.protocol.setting], max_steps=config.protocol.max_steps,
                             scan_horizon=config.environment.horizon, truth=truth,
                             success_distance=config.protocol.success_distance)
    check_model_served(backend, result)
    return result


# ---------------------------------------------------------------- the oracle ranker (upper bound)


class OracleOutsideRunnerError(RuntimeError):
    """The oracle ranker was asked to rank by something other than the episode runner."""


class OracleRanker:
    """The upper bound: the agent's own unvisited workspaces (the semantic ranker's candidates), ordered by the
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
                "the oracle ranker is an evaluator-side upper bound: only "
                "hsgon_local.evaluation.runs.run_configured_episode "
                "builds it (from the environment's ground truth) for the episode it runs; run the episode through it"
            )
        return self.oracle.rank(target, graph, visited)


def _truth_for_oracle(env: Environment, spec: EpisodeSpec, scan_horizon: float) -> SceneTruth:
    """The evaluator's truth of the episode's scene. A world tells it only once the scene is loaded, so the scene
    is loaded here at the pose ``run_episode`` starts from (its frame is the one the episode begins with)."""
    if not isinstance(env, GroundTruthSource):
        raise UserError(f"--ranker oracle needs the ground truth of the world, and {type(env).__name__} gives none; "
                        "it is an upper bound for simulated or labelled worlds only")
    start = spec.start or env.start_pose(spec.scene)
    env.reset(spec.scene, Pose(start.x, start.y, start.z, start.yaw, scan_horizon))
    return env.truth()


@contextmanager
def _oracle_for_episode(agent: HSGONAgent, truth: SceneTruth | None, target: str) -> Iterator[None]:
    """Fill the agent's oracle slot for one episode and empty it afterwards, whatever happens."""
    slot = agent.ranker if isinstance(agent.ranker, OracleSlot) else None
    if slot is None or truth is None:
        yield
        return
    slot.oracle = OracleRanker(truth, target)
    try:
        yield
    finally:
        slot.oracle = None


def check_model_served(backend: Backend, result: EpisodeResult) -> None:
    ranker: Any = backend.ranker
    if not isinstance(ranker, FallbackRanker) or backend.config.on_model_failure != "fail":
        return
    if ranker.served == 0 and ranker.fell_back > 0:
        raise ModelRankerFailure(
            f"the {backend.config.ranker_label()} ranker answered none of the {ranker.fell_back} decision(s) of episode "
            f"{result.spec.episode_id or result.spec.scene}: {ranker.last_failure}. Fix the model or server, or pass "
            "--on-model-failure fallback to let the semantic score stand in (counted and labelled in the results)"
        )
