"""One configured episode, the same for ``hsgon episode`` and a benchmark worker.

``make_environment`` builds the world a ``RunConfig`` names and ``run_configured_episode`` runs one episode
under the run's protocol and failure policy, with the agent ``hsgon_local.agent.assembly.make_agent`` builds
(what a robot integrator builds too, without this module). The ``oracle`` ranker (the oracle reference) is filled
here, for the episode run, from the evaluator's truth (``hsgon_local.evaluation.oracle``).
"""

from __future__ import annotations

from typing import Any

from hsgon_local.agent.assembly import Backend, make_agent
from hsgon_local.agent.hsgon_agent import HSGONAgent, PerceptionCache
from hsgon_local.config.run_config import EnvironmentConfig, RunConfig
from hsgon_local.evaluation.oracle import OracleSlot, oracle_for_episode, truth_for_oracle
from hsgon_local.evaluation.runner import EpisodeResult, EpisodeSpec, run_episode
from hsgon_local.ranking.rankers import FallbackRanker
from hsgon_local.types import Intrinsics
from hsgon_local.types.errors import UserError
from hsgon_local.types.interfaces import Closable, Environment
from hsgon_local.types.protocol import setting_for


class ModelRankerFailure(RuntimeError):
    """A model ranker served none of an episode's decisions and the run's policy is ``fail``.

    Not a ``UserError``: the input may be fine and the server down; the CLI exits 1 and names the cause."""


def make_environment(config: EnvironmentConfig, share_frames: bool = True) -> Environment:
    """The world a config names; ``share_frames=False`` renders every frame afresh (the offline world's cache off)."""
    intrinsics = Intrinsics(config.width, config.height, config.fov)
    if config.type == "offline":
        from hsgon_local.envs.offline import FRAME_CACHE_BYTES, OfflineEnvironment
        from hsgon_local.world.scenes import load_scenes

        return OfflineEnvironment(load_scenes(config.scenes), intrinsics, FRAME_CACHE_BYTES if share_frames else 0)
    if config.type == "ai2thor":
        from hsgon_local.envs.ai2thor import Ai2ThorEnvironment, Ai2ThorOptions

        options = Ai2ThorOptions(platform=config.thor_platform, build=config.thor_build, attach=config.thor_attach,
                                 port=config.thor_port, width=config.width, height=config.height, fov=config.fov,
                                 start_timeout=config.thor_timeout)
        return Ai2ThorEnvironment(options)
    raise UserError(f"--env {config.type!r} is not an environment; use --env offline or --env ai2thor")


def close_environment(env: Environment) -> None:
    """Let a live simulator go (AI2-THOR's controller and its socket); the offline world holds nothing."""
    if isinstance(env, Closable):
        env.close()


def perception_is_deterministic(config: RunConfig) -> bool:
    """Oracle perception without noise gives the same local graph for the same frame: cacheable."""
    parts = (config.detector, config.lvlm, config.segmenter)
    noisy = (getattr(config.detector, "miss_rate", 0.0) or getattr(config.detector, "jitter", 0)
             or getattr(config.lvlm, "wrong_rate", 0.0))
    return all(p.type_name.startswith("oracle") for p in parts) and not noisy


def run_configured_episode(env: Environment, backend: Backend, spec: EpisodeSpec,
                           cache: PerceptionCache | None = None, agent: HSGONAgent | None = None) -> EpisodeResult:
    config = backend.config
    agent = agent or make_agent(backend, cache)
    truth = truth_for_oracle(env, spec, config.environment.horizon) if isinstance(agent.ranker, OracleSlot) else None
    # On the agent's own map the oracle ranks workspaces and frontiers by the true geodesic distance (the world's grid)
    true_grid = env.grid if truth is not None and config.protocol.map == "observed" else None
    with oracle_for_episode(agent.ranker, truth, spec.target, true_grid, config.protocol.success_distance):
        result = run_episode(env, agent, spec, setting_for(config.protocol.setting, config.protocol.constrained_rule),
                             max_steps=config.protocol.max_steps,
                             scan_horizon=config.environment.horizon, truth=truth,
                             success_distance=config.protocol.success_distance, map_mode=config.protocol.map)
    check_model_served(backend, result)
    return result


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
